"""Encoding archive frames: one scan per task, in input order, on a local process pool or a Dask cluster."""

from __future__ import annotations

import os
import threading
from collections import deque
from dataclasses import dataclass, field, replace
from itertools import islice
from typing import Iterable, Iterator

from .. import container
from ..container import FLAG_ARCHIVE_MEMBER, entry_for
from ..errors import RecError, one_line
from ..threads import limit_process_threads
from .inputs import Item

__all__ = ["EncodeConfig", "SensorTrack", "encode_item", "cores", "local_stream", "dask_stream"]


@dataclass
class EncodeConfig:
    """What every worker needs to encode a frame (picklable)."""

    codec: str = "range"
    sensor: "str | dict" = "auto"
    latent: bool = True
    options: dict = field(default_factory=dict)  # codec options (None values are dropped)
    fmt: str | None = None  # input format override
    # the stream's sensor was fitted (sensor auto) on a frame with this ring_share: later frames
    # are checked against it and refitted where it fails (None: the sensor is used as given)
    fitted_share: float | None = None

    @classmethod
    def from_options(cls, opts, fmt: str | None = None) -> "EncodeConfig":
        """The config of a :class:`~reccodec.api.CompressOptions` (sensor as given, or its dict)."""
        sensor = opts.sensor.to_dict() if hasattr(opts.sensor, "to_dict") else opts.sensor
        return cls(codec=opts.codec, sensor=sensor, latent=opts.latent, options=opts.codec_options(), fmt=fmt)

    def compress_options(self):
        """This config as :class:`~reccodec.api.CompressOptions`."""
        from ..api.options import CompressOptions

        return CompressOptions.build(CompressOptions(codec=self.codec, sensor=self.sensor, latent=self.latent),
                                     **{k: v for k, v in self.options.items() if v is not None})


def without_table(options: dict) -> dict:
    """Codec options less a laser table fitted on the stream's first scan (the sensor changed)."""
    return {k: v for k, v in options.items() if k != "table"}


_WORKER_LOCK = threading.Lock()
_WORKER_READY: set = set()


def _prepare_worker(cfg: EncodeConfig) -> None:
    """Once per process: single-threaded math, and the models loaded (cached by reccodec.codecs.recnet.engine)."""
    key = (cfg.codec, cfg.latent)
    if key in _WORKER_READY:
        return
    with _WORKER_LOCK:
        if key in _WORKER_READY:
            return
        limit_process_threads(1)  # before the models load: read by the libraries they bring
        if cfg.codec == "recnet" or cfg.latent:
            from ..codecs.recnet.engine import available_models, load_model

            for mid, _, _ in available_models():
                try:
                    load_model(mid)
                except RecError:
                    pass  # reported by the frame that needs it
        limit_process_threads(1)  # torch, now that it may be loaded
        _WORKER_READY.add(key)


def encode_item(item, cfg: EncodeConfig) -> tuple[bytes, dict, list[str]]:
    """Load and encode one scan (an :class:`Item`, a bag message: anything with ``load(fmt)``
    giving (cloud, source, meta)): (archive-member frame bytes, index entry, warnings)."""
    return _encode_checked(item, cfg)[:3]


def _encode_checked(item, cfg: EncodeConfig) -> tuple[bytes, dict, list[str], tuple | None]:
    """encode_item, with the stream's sensor check (``cfg.fitted_share``): a frame that fails it
    is encoded with its own fit, returned last as (sensor dict, its ring_share), else None."""
    from ..api.encode import encode_frame

    _prepare_worker(cfg)
    cloud, source, meta = item.load(cfg.fmt)
    refit = None
    if cfg.fitted_share is not None and isinstance(cfg.sensor, dict) and len(cloud):
        from ..numeric import finite_rows
        from ..sensor import Sensor, get_sensor, needs_refit, ring_share

        if needs_refit(ring_share(Sensor.from_dict(cfg.sensor), cloud.xyz), cfg.fitted_share):
            ok = finite_rows(cloud.xyz)
            if ok.any():
                ring = cloud.attrs.get("ring")
                own = get_sensor("auto", points=cloud.xyz[ok], ring=None if ring is None else ring[ok])
                d = own.to_dict()
                refit = (d, ring_share(own, cloud.xyz))
                if d != cfg.sensor:
                    cfg = replace(cfg, sensor=d, options=without_table(cfg.options))
    single, info = encode_frame(cloud, cfg.compress_options(), source=source, meta=meta)
    frame, _ = container.unpack_frame(single)
    data = container.pack_frame(frame.header, frame.payload, FLAG_ARCHIVE_MEMBER)
    hlen = int.from_bytes(data[8:12], "little")
    notes = []
    if info.stats.nonfinite:
        notes.append(f"dropped {info.stats.nonfinite:,} non-finite (NaN/inf) points")
    if len(cloud) == 0 or info.stats.input == info.stats.nonfinite:
        notes.append("empty cloud; writing an empty frame")
    return data, entry_for(frame.header, hlen, len(data)), notes, refit


class SensorTrack:
    """The stream's sensor across an archive, decided in input order whatever the workers: each
    frame is encoded with the config current when it was sent; a result sent with an older one
    (a refit came in between) is encoded again with the current one, here, so every ``-T``
    writes the same bytes as ``-T 1``. ``refits``: ``{"frame": i, "sensor": name}`` per frame
    that changed the sensor; ``frame``: the frames accepted so far."""

    def __init__(self, cfg: EncodeConfig, frame: int = 0, report=None):
        self.cfg = cfg
        self.frame = frame
        self.refits: list[dict] = []
        self.report = report

    def accept(self, item, res, sent: EncodeConfig):
        """The result of ``item`` (sent with config ``sent``) as (data, entry, notes) or an error line."""
        if sent is not self.cfg and sent != self.cfg:
            res = _encode_safe(item, self.cfg)
        if isinstance(res, str):
            return res
        data, entry, notes, refit = res
        if refit is not None:
            changed = refit[0] != self.cfg.sensor
            self.cfg = replace(self.cfg, sensor=refit[0], fitted_share=refit[1],
                               options=without_table(self.cfg.options) if changed else self.cfg.options)
            if changed:
                self.refits.append({"frame": self.frame, "sensor": refit[0].get("name")})
                if self.report is not None:
                    from ..sensor import Sensor

                    self.report.info(f"{getattr(item, 'path', item)}: frame {self.frame}: the rings no longer fit the "
                                     f"stream's sensor; sensor auto -> {Sensor.from_dict(refit[0]).summary()}")
        self.frame += 1
        return data, entry, notes


def _encode_safe(item: Item, cfg: EncodeConfig):
    """_encode_checked, with project errors returned (as one line) instead of raised."""
    try:
        return _encode_checked(item, cfg)
    except RecError as exc:
        return one_line(exc)
    except MemoryError:
        return "out of memory"
    except OSError as exc:
        return exc.strerror or one_line(exc)


def _encode_batch(items: list[Item], cfg: EncodeConfig) -> list:
    """A batch of frames sent with one config: the first refit's config goes on to the next
    frames (the parent keeps the same order)."""
    out = []
    for it in items:
        r = _encode_safe(it, cfg)
        out.append((r, cfg))
        if not isinstance(r, str) and r[3] is not None:
            opts = without_table(cfg.options) if r[3][0] != cfg.sensor else cfg.options
            cfg = replace(cfg, sensor=r[3][0], fitted_share=r[3][1], options=opts)
    return out


def cores() -> int:
    """CPUs this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover
        return max(1, os.cpu_count() or 1)


def local_stream(items: Iterable, cfg: "EncodeConfig | SensorTrack", threads: int) -> Iterator[tuple]:
    """(item, result) in input order; at most ``2·T + 2`` items in flight, so ``items`` may be
    a stream (a bag's messages) that is never held whole. ``cfg`` may be a :class:`SensorTrack`
    (the config of each frame as the track decides it)."""
    track = cfg if isinstance(cfg, SensorTrack) else SensorTrack(cfg)
    cfg = track.cfg
    if threads <= 1:
        for it in items:
            sent = track.cfg
            yield it, track.accept(it, _encode_safe(it, sent), sent)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    # Workers fork from a fresh server process (never from this one, which may hold torch or
    # open3d threads) that imports the heavy modules once; spawn where there is no forkserver.
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        mods = ["reccodec.api.encode", "reccodec.formats", "reccodec.codecs.range"]
        if cfg.codec == "recnet" or cfg.latent:
            mods += ["reccodec.codecs.recnet.engine", "reccodec.codecs.recnet"]
        ctx.set_forkserver_preload(mods)
    else:  # pragma: no cover
        ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(threads, mp_context=ctx, initializer=_prepare_worker, initargs=(cfg,)) as ex:
        pending: deque = deque()
        it = iter(items)
        window = 2 * threads + 2
        try:
            for x in it:
                pending.append((x, track.cfg, ex.submit(_encode_safe, x, track.cfg)))
                if len(pending) >= window:
                    break
            while pending:
                x, sent, fut = pending.popleft()
                try:
                    res = fut.result()
                except BrokenProcessPool:
                    raise RecError("a worker process died (out of memory, or killed)") from None
                res = track.accept(x, res, sent)
                nxt = next(it, None)
                if nxt is not None:
                    pending.append((nxt, track.cfg, ex.submit(_encode_safe, nxt, track.cfg)))
                yield x, res
        finally:
            for *_, f in pending:
                f.cancel()


def _chunks(items: Iterable, n: int) -> Iterator[list]:
    it = iter(items)
    while True:
        b = list(islice(it, n))
        if not b:
            return
        yield b


def dask_stream(items: Iterable, cfg: "EncodeConfig | SensorTrack", workers: int, scheduler: str | None,
                batch: int = 4) -> Iterator[tuple]:
    """(item, result) in input order from a Dask cluster (a LocalCluster without ``scheduler``);
    batches of ``batch`` frames, two batches per worker in flight; ``cfg`` as :func:`local_stream`."""
    track = cfg if isinstance(cfg, SensorTrack) else SensorTrack(cfg)
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise RecError("--engine dask needs Dask distributed: pip install 'reccodec[dask]'") from None
    import logging

    cluster = None
    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise RecError(f"cannot reach the Dask scheduler at {scheduler} ({one_line(exc)})") from None
    else:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
    try:
        nworkers = max(1, len(client.scheduler_info().get("workers", {})) or workers)
        window = 2 * nworkers
        pending: deque = deque()
        it = _chunks(items, batch)
        for b in it:
            pending.append((b, track.cfg, client.submit(_encode_batch, b, track.cfg, pure=False)))
            if len(pending) >= window:
                break
        while pending:
            b, _, fut = pending.popleft()
            res = fut.result()
            fut.release()
            nxt = next(it, None)
            out = [(x, track.accept(x, r, used)) for x, (r, used) in zip(b, res)]
            if nxt is not None:
                pending.append((nxt, track.cfg, client.submit(_encode_batch, nxt, track.cfg, pure=False)))
            yield from out
    finally:
        client.close()
        if cluster is not None:
            cluster.close()

"""Encoding archive frames: one scan per task, in input order, on a local process pool or a Dask cluster."""

from __future__ import annotations

import os
import threading
from collections import deque
from dataclasses import dataclass, field
from itertools import islice
from typing import Iterable, Iterator

from .. import container
from ..container import FLAG_ARCHIVE_MEMBER, entry_for
from ..errors import RecError, one_line
from ..threads import limit_process_threads
from .inputs import Item

__all__ = ["EncodeConfig", "encode_item", "cores", "local_stream", "dask_stream"]


@dataclass
class EncodeConfig:
    """What every worker needs to encode a frame (picklable)."""

    codec: str = "range"
    sensor: "str | dict" = "auto"
    latent: bool = True
    options: dict = field(default_factory=dict)  # codec options (None values are dropped)
    fmt: str | None = None  # input format override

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
    from ..api.encode import encode_frame

    _prepare_worker(cfg)
    cloud, source, meta = item.load(cfg.fmt)
    single, info = encode_frame(cloud, cfg.compress_options(), source=source, meta=meta)
    frame, _ = container.unpack_frame(single)
    data = container.pack_frame(frame.header, frame.payload, FLAG_ARCHIVE_MEMBER)
    hlen = int.from_bytes(data[8:12], "little")
    notes = []
    if info.stats.nonfinite:
        notes.append(f"dropped {info.stats.nonfinite:,} non-finite (NaN/inf) points")
    if len(cloud) == 0 or info.stats.input == info.stats.nonfinite:
        notes.append("empty cloud; writing an empty frame")
    return data, entry_for(frame.header, hlen, len(data)), notes


def _encode_safe(item: Item, cfg: EncodeConfig):
    """encode_item, with project errors returned (as one line) instead of raised."""
    try:
        return encode_item(item, cfg)
    except RecError as exc:
        return one_line(exc)
    except MemoryError:
        return "out of memory"
    except OSError as exc:
        return exc.strerror or one_line(exc)


def _encode_batch(items: list[Item], cfg: EncodeConfig) -> list:
    return [_encode_safe(it, cfg) for it in items]


def cores() -> int:
    """CPUs this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover
        return max(1, os.cpu_count() or 1)


def local_stream(items: Iterable, cfg: EncodeConfig, threads: int) -> Iterator[tuple]:
    """(item, result) in input order; at most ``2·T + 2`` items in flight, so ``items`` may be
    a stream (a bag's messages) that is never held whole."""
    if threads <= 1:
        for it in items:
            yield it, _encode_safe(it, cfg)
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
                pending.append((x, ex.submit(_encode_safe, x, cfg)))
                if len(pending) >= window:
                    break
            while pending:
                x, fut = pending.popleft()
                try:
                    res = fut.result()
                except BrokenProcessPool:
                    raise RecError("a worker process died (out of memory, or killed)") from None
                nxt = next(it, None)
                if nxt is not None:
                    pending.append((nxt, ex.submit(_encode_safe, nxt, cfg)))
                yield x, res
        finally:
            for _, f in pending:
                f.cancel()


def _chunks(items: Iterable, n: int) -> Iterator[list]:
    it = iter(items)
    while True:
        b = list(islice(it, n))
        if not b:
            return
        yield b


def dask_stream(items: Iterable, cfg: EncodeConfig, workers: int, scheduler: str | None,
                batch: int = 4) -> Iterator[tuple]:
    """(item, result) in input order from a Dask cluster (a LocalCluster without ``scheduler``);
    batches of ``batch`` frames, two batches per worker in flight."""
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
            pending.append((b, client.submit(_encode_batch, b, cfg, pure=False)))
            if len(pending) >= window:
                break
        while pending:
            b, fut = pending.popleft()
            res = fut.result()
            fut.release()
            nxt = next(it, None)
            if nxt is not None:
                pending.append((nxt, client.submit(_encode_batch, nxt, cfg, pure=False)))
            yield from zip(b, res)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()

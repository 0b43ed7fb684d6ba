"""Writing an archive: stream encoded frames to ``OUT.part``, index + footer, rename; ``--resume``
continues a cut-short ``.part`` after its last valid frame."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from itertools import chain
from typing import Callable, Iterable, Iterator

import numpy as np

from .. import container
from ..container import entry_for, walk_frames
from ..errors import FormatError, RecError
from ..numeric import finite_rows
from .engine import EncodeConfig, SensorTrack, cores, dask_stream, encode_item, local_stream

PART_SUFFIX = ".part"

__all__ = ['create_archive', 'CreateResult', 'resolve_sensor', 'peek_sensor', 'PART_SUFFIX']


@dataclass
class CreateResult:
    path: str
    frames: int
    bytes: int
    resumed: int = 0
    failed: list = field(default_factory=list)  # (input path, message)
    seconds: float = 0.0


class Quiet:
    """A report that drops every message (the default when a caller passes none)."""

    def info(self, msg):
        pass

    def warn(self, msg):
        pass

    def error(self, msg):
        pass


def resolve_sensor(items: Iterable, cfg: EncodeConfig) -> dict:
    """The stream's sensor: ``auto`` is estimated once, from the first readable scan (of a list;
    give a stream through :func:`peek_sensor`), and ``cfg.fitted_share`` set to its
    :func:`~reccodec.sensor.ring_share` there, so that the later frames are checked against it
    (and refitted where the check fails)."""
    from ..sensor import get_sensor, ring_share

    if not (isinstance(cfg.sensor, str) and cfg.sensor.strip().lower() == "auto"):
        return get_sensor(cfg.sensor).to_dict()
    for it in items:
        try:
            cloud = it.load(cfg.fmt)[0]
        except RecError:
            continue
        ok = finite_rows(cloud.xyz)
        ring = cloud.attrs.get("ring")
        if ok.any():
            s = get_sensor("auto", points=cloud.xyz[ok], ring=None if ring is None else ring[ok])
            cfg.fitted_share = ring_share(s, cloud.xyz[ok])
            _fixed_table(cfg, cloud.xyz[ok], s, None if ring is None else ring[ok])
            return s.to_dict()
    return get_sensor("kitti-hdl64").to_dict()


def _fixed_table(cfg: EncodeConfig, xyz, sensor, ring) -> None:
    """At the ``points`` levels that code against a fixed table, the table refitted on the first
    scan goes into ``cfg.options`` for every frame (workers and ``-T`` alike)."""
    from ..codecs.points import DEFAULT_LEVEL, FIXED_TABLE_MAX, fit_table, table_for

    opts = cfg.options
    level = opts.get("level") or DEFAULT_LEVEL
    if cfg.codec not in ("points", "auto") or opts.get("table") is not None or not isinstance(level, int) \
            or level > FIXED_TABLE_MAX or any(opts.get(k) is not None for k in ("rate", "latent_bits", "model")):
        return
    t = fit_table(xyz, table_for(xyz, sensor), ring)
    if t is not None:
        cfg.options = dict(opts, table=t)


def peek_sensor(items: Iterator, cfg: EncodeConfig) -> tuple[dict, Iterator]:
    """resolve_sensor over a stream: the scans looked at are put back in front of it."""
    seen: list = []

    def looked():
        for it in items:
            seen.append(it)
            yield it

    sensor = resolve_sensor(looked(), cfg)
    return sensor, chain(seen, items)


def _recover(part: str, items: Iterator, cfg: EncodeConfig,
             refits: list | None = None) -> tuple[list[dict], int, int, Iterator]:
    """Keep a partial archive's valid prefix: (entries, byte end, inputs done, the inputs left);
    truncates the rest. With a checked sensor (``cfg.fitted_share``) the frames may change
    sensor: those that did go to ``refits``, and ``cfg.sensor`` becomes the last frame's."""
    entries: list[dict] = []
    checked = cfg.fitted_share is not None
    current = cfg.sensor
    end = 0
    pos = 0
    first: tuple[object, dict] | None = None
    with open(part, "r+b") as f:
        size = os.fstat(f.fileno()).st_size
        for off, frame, hlen in walk_frames(f, size):
            h = frame.header
            src = h.get("source") if isinstance(h.get("source"), dict) else {}
            fno = (h.get("meta") or {}).get("frame") if isinstance(h.get("meta"), dict) else None
            while True:
                cand = next(items, None)
                if cand is None:
                    raise RecError(f"{part}: frame {len(entries)} ({src.get('name')}) is not among these inputs; "
                                   "remove the partial archive or resume with the same inputs")
                pos += 1
                if cand.name == src.get("name") and cand.frame == fno:
                    break
            if checked and h["sensor"] != current:
                if entries and refits is not None:
                    refits.append({"frame": len(entries), "sensor": h["sensor"].get("name")})
                current = h["sensor"]
            elif h["codec"] != cfg.codec or (isinstance(cfg.sensor, dict) and h["sensor"] != cfg.sensor):
                raise RecError(f"{part}: was written with another codec or sensor ({h['codec']}, {h['sensor'].get('name')})")
            if first is None:
                first = (cand, h)
            length = 28 + hlen + len(frame.payload)
            e = entry_for(h, hlen, length)
            e["offset"] = off
            entries.append(e)
            end = off + length
        if first is not None and _settings(first[1]) != _settings(_probe_header(first[0], cfg)):
            raise RecError(f"{part}: was written with other codec options (e.g. --max-error, --no-latent); "
                           "resume with the same options, or -f to start over")
        f.truncate(end)
    if checked:
        cfg.sensor = current
    return entries, end, pos, items


def _probe_header(item, cfg: EncodeConfig) -> dict:
    data, _, _ = encode_item(item, cfg)
    return container.unpack_frame(data)[0].header


def _settings(h: dict) -> tuple:
    """What the encoder options decide in a header (data-dependent binary values left out)."""
    params = h.get("codec_params") if isinstance(h.get("codec_params"), dict) else {}
    plain = sorted((k, repr(v)) for k, v in params.items() if not isinstance(v, (bytes, bytearray)))
    return h["codec"], plain, "latent" in h, repr(h.get("model")), repr(h.get("sensor"))


def create_archive(
    items: Iterable,
    output: str,
    cfg: EncodeConfig,
    *,
    threads: int = 1,
    engine: str = "local",
    scheduler: str | None = None,
    resume: bool = False,
    force: bool = False,
    meta: dict | None = None,
    progress: bool = False,
    report=None,
    on_frame: Callable[[int, dict], None] | None = None,
    total: int | None = None,
) -> CreateResult:
    """Encode ``items`` into one archive at ``output``, in order, streaming.

    Frames go to ``output + ".part"`` as they arrive and the file is renamed once index and
    footer are written, so ``output`` is either absent or complete. ``resume`` continues an
    existing ``.part``. Inputs that fail are reported and left out. ``on_frame(i, entry)``
    is called after frame i is written. ``items`` (:class:`Item` s, bag messages: anything with
    ``load``, ``name``, ``frame`` and ``path``) may be a stream; ``total`` sizes the progress bar.
    A stream that fails as a whole (a corrupt bag: :class:`FormatError`) leaves no ``.part``.
    """
    import time

    report = report or Quiet()
    t0 = time.perf_counter()
    if os.path.lexists(output) and not force:
        raise RecError(f"{output}: already exists; use -f to overwrite")
    if engine not in ("local", "dask"):
        raise RecError(f"unknown engine {engine!r} (local or dask)")
    threads = cores() if threads <= 0 else int(threads)
    part = output + PART_SUFFIX
    if total is None and hasattr(items, "__len__"):
        total = len(items)
    items = iter(items)
    cfg.sensor, items = peek_sensor(items, cfg)
    entries, offset, done = [], 0, 0
    refits: list[dict] = []
    first_sensor = cfg.sensor
    if os.path.exists(part):
        if resume:
            entries, offset, done, items = _recover(part, items, cfg, refits)
            report.info(f"{part}: resuming after {len(entries)} valid frames ({offset:,} bytes)")
        elif not force:
            raise RecError(f"{part}: a partial archive exists; --resume continues it, -f starts over")
    elif resume:
        report.info(f"{output}: no partial archive to resume; starting")
    meta = dict(meta or {}, codec=cfg.codec, sensor=(first_sensor if entries else cfg.sensor).get("name"))
    track = SensorTrack(cfg, len(entries), report)
    track.refits = refits
    failed: list = []
    from tqdm import tqdm

    broken = False
    mode = "r+b" if entries else "wb"
    with open(part, mode) as f:
        f.seek(offset)
        if not entries:
            f.truncate(0)
        w = container.ArchiveWriter(f, meta, entries, offset)
        stream = (dask_stream(items, track, threads, scheduler) if engine == "dask"
                  else local_stream(items, track, threads))
        bar = tqdm(total=total, initial=done, unit="scan", disable=not progress, file=sys.stderr,
                   dynamic_ncols=True, leave=False)
        try:
            for it, res in stream:
                if isinstance(res, str):
                    failed.append((it.path, res))
                    report.error(f"{it.path}: {res}" if it.path not in res else res)
                else:
                    data, entry, notes = res
                    k = w.add_packed(data, entry)
                    f.flush()  # a killed run leaves whole frames for --resume
                    if on_frame is not None:
                        on_frame(k, entry)
                    for n in notes:
                        report.warn(f"{it.path}: {n}")
                bar.update(1)
        except FormatError:
            broken = True  # the input stream itself failed: resuming would fail the same way
            raise
        finally:
            stream.close()
            bar.close()
            if broken:
                f.close()
                os.unlink(part)
        empty = not len(w)
        if track.refits:
            meta["refits"] = [dict(r) for r in track.refits]  # the index's: frames refitted to another sensor
        if not empty:
            w.close()
            f.truncate()
            f.flush()
            os.fsync(f.fileno())
    if empty:
        os.unlink(part)
        raise RecError(f"{output}: no frame could be encoded; nothing written")
    os.replace(part, output)
    return CreateResult(output, len(w), os.path.getsize(output), len(entries), failed, time.perf_counter() - t0)

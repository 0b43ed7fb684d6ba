"""Multi-frame `.rec` archives of scan sequences (layout in docs/FORMAT.md, *Archive*).

build:    inputs (KITTI sequence or point files) → frames, encoded in input order by a local
          process pool or a Dask cluster → streamed to ``OUT.part`` → index + footer → rename
read:     :class:`Archive` reads only the footer and the index on open; frame i is then one
          seek and one read (its header alone for the latent descriptor)
resume:   a cut-short ``OUT.part`` is walked from byte 0, its valid prefix kept, the rest redone
extract:  a python slice of frames back to point files; ``merge``: every frame moved by its
          pose into one world map, optionally voxel-downsampled while streaming
"""

from __future__ import annotations

import os
import re
import sys
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import BinaryIO, Callable, Iterable, Iterator

import numpy as np

from . import container
from .container import _CRC, _FOOTER, _INDEX_PREFIX, FOOTER_MAGIC, INDEX_MAGIC, MAJOR, FLAG_ARCHIVE_MEMBER
from .errors import ChecksumError, ContainerError, RecError

__all__ = [
    "Item", "collect_inputs", "kitti_sequence_dir", "load_poses", "EncodeConfig", "encode_item",
    "create_archive", "CreateResult", "Archive", "walk_frames", "parse_frames", "extract",
    "merge", "VoxelMap", "entry_for", "is_archive", "PART_SUFFIX",
]

PART_SUFFIX = ".part"
_NUM = re.compile(r"^(\d+)$")


# ----------------------------------------------------------------------------- inputs
@dataclass
class Item:
    """One input scan: where it is and what the index records about it."""

    path: str
    name: str
    frame: int
    pose: list[float] | None = None  # T_world_sensor, 16 floats row-major
    timestamp: float | None = None


def _pose_list(m) -> list[float] | None:
    if m is None:
        return None
    return [float(v) for v in np.asarray(m, dtype=np.float64).reshape(16)]


def kitti_sequence_dir(path: str) -> tuple[str, str] | None:
    """(root, sequence) when ``path`` is ``…/sequences/XX`` (or its ``velodyne/``) or a root
    holding exactly one ``sequences/XX``; None when it is not KITTI-shaped."""
    p = os.path.abspath(path)
    if os.path.basename(p) == "velodyne":
        p = os.path.dirname(p)
    if os.path.isdir(os.path.join(p, "velodyne")) and os.path.basename(os.path.dirname(p)) == "sequences":
        return os.path.dirname(os.path.dirname(p)), os.path.basename(p)
    seqs = os.path.join(p, "sequences")
    if os.path.isdir(seqs):
        found = sorted(d for d in os.listdir(seqs) if os.path.isdir(os.path.join(seqs, d, "velodyne")))
        if len(found) == 1:
            return p, found[0]
        if found:
            raise RecError(f"{path}: holds sequences {', '.join(found)}; name one, e.g. {os.path.join(path, 'sequences', found[0])}")
    return None


def load_poses(poses: str, calib: str | None = None, fallback_calib: str | None = None) -> np.ndarray:
    """KITTI camera poses → T_world_velo (n, 4, 4) with ``Tr`` from ``calib`` (a calib.txt,
    or ``identity`` for poses that already are sensor poses), else a calib.txt next to the poses
    file, else ``fallback_calib``."""
    from .datasets import read_calib, read_poses

    if not os.path.exists(poses):
        raise RecError(f"{poses}: no such file")
    P = read_poses(poses)
    if calib is not None and calib.strip().lower() == "identity":
        return P
    if calib and not os.path.exists(calib):
        raise RecError(f"{calib}: no such file")
    cands = [calib] if calib else [os.path.join(os.path.dirname(os.path.abspath(poses)), "calib.txt"), fallback_calib]
    for c in cands:
        if c and os.path.exists(c):
            cal = read_calib(c)
            tr = cal.get("Tr", cal.get("Tr_velo_to_cam"))
            if tr is None or np.shape(tr) != (4, 4):
                raise RecError(f"{c}: no Tr entry, cannot turn camera poses into sensor poses")
            return P @ np.asarray(tr, dtype=np.float64)
    raise RecError(f"{poses}: camera poses need calib.txt (Tr) next to them, or --calib FILE "
                   "(--calib identity: they already are sensor poses)")


def collect_inputs(paths: Iterable[str], want: Callable[[str], bool] | None = None, poses: str | None = None,
                   calib: str | None = None) -> tuple[list[Item], dict]:
    """Scans to archive, in order, with poses and timestamps where known, and index meta.

    A KITTI-layout directory gives its frames with ``T_world_velo`` (calib applied) and
    ``times.txt``; other directories give their point files sorted by path; files keep the
    order given. ``poses`` (a KITTI poses file) overrides, line n for frame number n.
    """
    from .datasets import KittiSequence

    paths = list(paths)
    items: list[Item] = []
    meta: dict = {}
    seq_calib = None
    for p in paths:
        kitti = kitti_sequence_dir(p) if os.path.isdir(p) else None
        if kitti is not None:
            root, seq = kitti
            ks = KittiSequence(root, seq) if poses is None else _kitti_without_poses(root, seq)
            seq_calib = os.path.join(ks.seq_dir, "calib.txt")
            meta.setdefault("sequence", seq)
            times = ks.scan_times
            for j, f in enumerate(ks.frames):
                f = int(f)
                pose = None if ks.all_poses is None else _pose_list(ks.all_poses[f])
                t = None if times is None else float(times[j])
                items.append(Item(ks.path(f), os.path.basename(ks.path(f)), f, pose, t))
        elif os.path.isdir(p):
            from pathlib import Path

            found = sorted(str(q) for q in Path(p).rglob("*") if q.is_file() and (want is None or want(str(q))))
            items.extend(Item(q, os.path.basename(q), -1) for q in found)
        else:
            items.append(Item(p, os.path.basename(p), -1))
    stems = [os.path.splitext(it.name)[0] for it in items]
    numeric = all(_NUM.match(s) for s in stems) and len(set(stems)) == len(stems)
    for i, it in enumerate(items):
        if it.frame < 0:
            it.frame = int(stems[i]) if numeric else i
    if poses is not None:
        P = load_poses(poses, calib, seq_calib)
        for it in items:
            if it.frame >= len(P):
                raise RecError(f"{poses}: {len(P)} poses, but frame {it.frame} exists")
            it.pose = _pose_list(P[it.frame])
    if any(it.pose is not None for it in items):
        meta["pose"] = "T_world_sensor"
    return items, meta


def _kitti_without_poses(root: str, seq: str):
    """The KITTI loader, ignoring the poses file that --poses replaces."""
    from .datasets import KittiSequence

    class _NoPoses(KittiSequence):
        def _find_poses(self):
            return None

    return _NoPoses(root, seq)


# ----------------------------------------------------------------------------- encoding
@dataclass
class EncodeConfig:
    """What every worker needs to encode a frame (picklable)."""

    codec: str = "range"
    sensor: "str | dict" = "auto"
    latent: bool = True
    options: dict = field(default_factory=dict)  # codec options (None values are dropped)
    fmt: str | None = None  # input format override


_WORKER_LOCK = threading.Lock()
_WORKER_READY: set = set()


def _prepare_worker(cfg: EncodeConfig) -> None:
    """Once per process: single-threaded math, and the models loaded (cached by reccodec.encode)."""
    key = (cfg.codec, cfg.latent)
    if key in _WORKER_READY:
        return
    with _WORKER_LOCK:
        if key in _WORKER_READY:
            return
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        if cfg.codec == "recnet" or cfg.latent:
            from .encode import available_models, load_model

            for mid, _, _ in available_models():
                try:
                    load_model(mid)
                except RecError:
                    pass  # reported by the frame that needs it
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
        _WORKER_READY.add(key)


def entry_for(header: dict, header_length: int, length: int) -> dict:
    """The index entry of a frame (without ``offset``), from its header."""
    e = {"length": int(length), "header_length": int(header_length), "codec": header["codec"],
         "points": int(header["points"])}
    kept = (header.get("stats") or {}).get("kept") if isinstance(header.get("stats"), dict) else None
    if isinstance(kept, int):
        e["kept"] = kept
    lat = header.get("latent")
    if isinstance(lat, dict):
        e["latent_in"] = "payload" if lat.get("in_payload") else "header"
    meta = header.get("meta") if isinstance(header.get("meta"), dict) else {}
    for k in ("frame", "timestamp", "pose"):
        if meta.get(k) is not None:
            e[k] = meta[k]
    src = header.get("source") if isinstance(header.get("source"), dict) else {}
    if isinstance(src.get("name"), str):
        e["name"] = src["name"]
    return e


def encode_item(item: Item, cfg: EncodeConfig) -> tuple[bytes, dict, list[str]]:
    """Read and encode one scan: (archive-member frame bytes, index entry, warnings)."""
    from . import api
    from .formats import format_for_path, read_points

    _prepare_worker(cfg)
    fmt_name = format_for_path(item.path, cfg.fmt)
    cloud = read_points(item.path, cfg.fmt)
    source = {"format": fmt_name, "name": item.name, "suffix": os.path.splitext(item.path)[1].lower(),
              "bytes": int(os.path.getsize(item.path)), "intensity": cloud.intensity is not None}
    meta = {"frame": int(item.frame)}
    if item.pose is not None:
        meta["pose"] = list(item.pose)
    if item.timestamp is not None:
        meta["timestamp"] = float(item.timestamp)
    opts = {k: v for k, v in cfg.options.items() if v is not None}
    res = api.compress(cloud.xyz, codec=cfg.codec, sensor=cfg.sensor, source=source, meta=meta,
                       latent=cfg.latent, **opts)
    frame, _ = container.unpack_frame(res.data)
    data = container.pack_frame(frame.header, frame.payload, FLAG_ARCHIVE_MEMBER)
    hlen = int.from_bytes(data[8:12], "little")
    notes = []
    if res.stats.nonfinite:
        notes.append(f"dropped {res.stats.nonfinite:,} non-finite (NaN/inf) points")
    if len(cloud) == 0 or res.stats.input == res.stats.nonfinite:
        notes.append("empty cloud; writing an empty frame")
    return data, entry_for(frame.header, hlen, len(data)), notes


def _encode_safe(item: Item, cfg: EncodeConfig):
    """encode_item, with project errors returned (as one line) instead of raised."""
    try:
        return encode_item(item, cfg)
    except RecError as exc:
        return _one_line(exc)
    except MemoryError:
        return "out of memory"
    except OSError as exc:
        return exc.strerror or _one_line(exc)


def _encode_batch(items: list[Item], cfg: EncodeConfig) -> list:
    return [_encode_safe(it, cfg) for it in items]


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover
        return max(1, os.cpu_count() or 1)


def _local_stream(items: list[Item], cfg: EncodeConfig, threads: int) -> Iterator:
    """Results in input order; at most ``2·T + 2`` frames in flight."""
    if threads <= 1:
        for it in items:
            yield _encode_safe(it, cfg)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    # Workers fork from a fresh server process (never from this one, which may hold torch or
    # open3d threads) that imports the heavy modules once; spawn where there is no forkserver.
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        mods = ["reccodec.api", "reccodec.formats", "reccodec.codecs.range"]
        if cfg.codec == "recnet" or cfg.latent:
            mods += ["reccodec.encode", "reccodec.codecs.recnet"]
        ctx.set_forkserver_preload(mods)
    else:  # pragma: no cover
        ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(threads, mp_context=ctx, initializer=_prepare_worker, initargs=(cfg,)) as ex:
        pending: deque = deque()
        it = iter(items)
        window = 2 * threads + 2
        try:
            for x in it:
                pending.append(ex.submit(_encode_safe, x, cfg))
                if len(pending) >= window:
                    break
            while pending:
                try:
                    res = pending.popleft().result()
                except BrokenProcessPool:
                    raise RecError("a worker process died (out of memory, or killed)") from None
                nxt = next(it, None)
                if nxt is not None:
                    pending.append(ex.submit(_encode_safe, nxt, cfg))
                yield res
        finally:
            for f in pending:
                f.cancel()


def _dask_stream(items: list[Item], cfg: EncodeConfig, workers: int, scheduler: str | None,
                 batch: int = 4) -> Iterator:
    """Results in input order from a Dask cluster (a LocalCluster without ``scheduler``);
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
            raise RecError(f"cannot reach the Dask scheduler at {scheduler} ({_one_line(exc)})") from None
    else:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
    try:
        nworkers = max(1, len(client.scheduler_info().get("workers", {})) or workers)
        batches = [items[i : i + batch] for i in range(0, len(items), batch)]
        window = 2 * nworkers
        pending: deque = deque()
        it = iter(batches)
        for b in it:
            pending.append(client.submit(_encode_batch, b, cfg, pure=False))
            if len(pending) >= window:
                break
        while pending:
            fut = pending.popleft()
            res = fut.result()
            fut.release()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(client.submit(_encode_batch, nxt, cfg, pure=False))
            yield from res
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# ----------------------------------------------------------------------------- writing
class _Writer(container.ArchiveWriter):
    """ArchiveWriter that appends already packed frames and can continue a recovered prefix."""

    def __init__(self, f: BinaryIO, meta: dict | None = None, entries: list[dict] | None = None, offset: int = 0):
        super().__init__(f, meta)
        self._entries = list(entries or [])
        self._offset = int(offset)

    def add_packed(self, data: bytes, entry: dict) -> int:
        self._f.write(data)
        e = dict(entry, offset=self._offset, length=len(data))
        self._entries.append(e)
        self._offset += len(data)
        return len(self._entries) - 1

    def __len__(self) -> int:
        return len(self._entries)


def walk_frames(f: BinaryIO, size: int, start: int = 0) -> Iterator[tuple[int, container.Frame, int]]:
    """Fully verified frames from ``start`` on, as (offset, frame, header length); stops at the
    first byte that does not begin a valid frame (an index block, a torn tail, garbage)."""
    off = start
    while off + 28 <= size:
        try:
            info = container.read_frame_header(f, off, size)
            f.seek(off)
            data = f.read(info.length)
            frame, end = container.unpack_frame(data, 0)
        except ContainerError:
            return
        yield off, frame, info.header_length
        off += end


@dataclass
class CreateResult:
    path: str
    frames: int
    bytes: int
    resumed: int = 0
    failed: list = field(default_factory=list)  # (input path, message)
    seconds: float = 0.0


class _Quiet:
    def info(self, msg):
        pass

    def warn(self, msg):
        pass

    def error(self, msg):
        pass


def resolve_sensor(items: list[Item], cfg: EncodeConfig) -> dict:
    """The sensor every frame uses: ``auto`` is estimated once, from the first readable scan."""
    from .formats import read_points
    from .sensor import get_sensor

    if not (isinstance(cfg.sensor, str) and cfg.sensor.strip().lower() == "auto"):
        return get_sensor(cfg.sensor).to_dict()
    for it in items:
        try:
            pts = read_points(it.path, cfg.fmt).xyz
        except RecError:
            continue
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts):
            return get_sensor("auto", points=pts).to_dict()
    return get_sensor("kitti-hdl64").to_dict()


def _recover(part: str, items: list[Item], cfg: EncodeConfig) -> tuple[list[dict], int, int]:
    """Keep a partial archive's valid prefix: (entries, byte end, inputs done); truncates the rest."""
    entries: list[dict] = []
    end = 0
    pos = 0
    first: tuple[int, dict] | None = None
    with open(part, "r+b") as f:
        size = os.fstat(f.fileno()).st_size
        for off, frame, hlen in walk_frames(f, size):
            h = frame.header
            src = h.get("source") if isinstance(h.get("source"), dict) else {}
            fno = (h.get("meta") or {}).get("frame") if isinstance(h.get("meta"), dict) else None
            while pos < len(items) and not (items[pos].name == src.get("name") and items[pos].frame == fno):
                pos += 1
            if pos >= len(items):
                raise RecError(f"{part}: frame {len(entries)} ({src.get('name')}) is not among these inputs; "
                               "remove the partial archive or resume with the same inputs")
            if h["codec"] != cfg.codec or (isinstance(cfg.sensor, dict) and h["sensor"] != cfg.sensor):
                raise RecError(f"{part}: was written with another codec or sensor ({h['codec']}, {h['sensor'].get('name')})")
            if first is None:
                first = (pos, h)
            length = 28 + hlen + len(frame.payload)
            e = entry_for(h, hlen, length)
            e["offset"] = off
            entries.append(e)
            end = off + length
            pos += 1
        if first is not None and _settings(first[1]) != _settings(_probe_header(items[first[0]], cfg)):
            raise RecError(f"{part}: was written with other codec options (e.g. --max-error, --no-latent); "
                           "resume with the same options, or -f to start over")
        f.truncate(end)
    return entries, end, pos


def _probe_header(item: Item, cfg: EncodeConfig) -> dict:
    data, _, _ = encode_item(item, cfg)
    return container.unpack_frame(data)[0].header


def _settings(h: dict) -> tuple:
    """What the encoder options decide in a header (data-dependent binary values left out)."""
    params = h.get("codec_params") if isinstance(h.get("codec_params"), dict) else {}
    plain = sorted((k, repr(v)) for k, v in params.items() if not isinstance(v, (bytes, bytearray)))
    return h["codec"], plain, "latent" in h, repr(h.get("model")), repr(h.get("sensor"))


def create_archive(
    items: list[Item],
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
) -> CreateResult:
    """Encode ``items`` into one archive at ``output``, in order, streaming.

    Frames go to ``output + ".part"`` as they arrive and the file is renamed once index and
    footer are written, so ``output`` is either absent or complete. ``resume`` continues an
    existing ``.part``. Inputs that fail are reported and left out. ``on_frame(i, entry)``
    is called after frame i is written.
    """
    import time

    report = report or _Quiet()
    t0 = time.perf_counter()
    if os.path.lexists(output) and not force:
        raise RecError(f"{output}: already exists; use -f to overwrite")
    if engine not in ("local", "dask"):
        raise RecError(f"unknown engine {engine!r} (local or dask)")
    threads = _cores() if threads <= 0 else int(threads)
    part = output + PART_SUFFIX
    cfg.sensor = resolve_sensor(items, cfg)
    entries, offset, done = [], 0, 0
    if os.path.exists(part):
        if resume:
            entries, offset, done = _recover(part, items, cfg)
            report.info(f"{part}: resuming after {len(entries)} valid frames ({offset:,} bytes)")
        elif not force:
            raise RecError(f"{part}: a partial archive exists; --resume continues it, -f starts over")
    elif resume:
        report.info(f"{output}: no partial archive to resume; starting")
    todo = items[done:]
    meta = dict(meta or {}, codec=cfg.codec, sensor=cfg.sensor.get("name"))
    failed: list = []
    from tqdm import tqdm

    mode = "r+b" if entries else "wb"
    with open(part, mode) as f:
        f.seek(offset)
        if not entries:
            f.truncate(0)
        w = _Writer(f, meta, entries, offset)
        stream = (_dask_stream(todo, cfg, threads, scheduler) if engine == "dask"
                  else _local_stream(todo, cfg, threads))
        bar = tqdm(total=len(items), initial=done, unit="scan", disable=not progress, file=sys.stderr,
                   dynamic_ncols=True, leave=False)
        try:
            for it, res in zip(todo, stream):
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
        finally:
            stream.close()
            bar.close()
        empty = not len(w)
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


# ----------------------------------------------------------------------------- reading
class Archive:
    """A `.rec` archive opened from its footer and index only; frame i costs one read.

    A single-frame `.rec` opens as a one-frame archive. With ``recover=True`` a file whose
    index is unreadable (or missing: a partial archive) is opened by walking its frames.
    """

    def __init__(self, path: str, f: BinaryIO, size: int, entries: list[dict], meta: dict,
                 indexed: bool, problem: str | None = None):
        self.path, self._f, self.size = path, f, size
        self.entries, self.meta, self.indexed, self.problem = entries, meta, indexed, problem

    @classmethod
    def open(cls, path: str, recover: bool = False) -> "Archive":
        path = os.fspath(path)
        f = container.open_binary(path)
        try:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise ContainerError("empty file (not a .rec)")
            try:
                entries, meta = _read_index_only(f, size)
                return cls(path, f, size, entries, meta, True)
            except ContainerError as exc:
                single = _single_frame(f, size)
                if single is not None:
                    return cls(path, f, size, [single], {}, False)
                if not recover:
                    raise
                found = []
                for off, frame, hlen in walk_frames(f, size):
                    e = entry_for(frame.header, hlen, 28 + hlen + len(frame.payload))
                    e["offset"] = off
                    found.append(e)
                if not found:
                    raise
                return cls(path, f, size, found, {}, False, problem=_one_line(exc))
        except BaseException:
            f.close()
            raise

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> "Archive":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self.entries)

    def read_frame(self, i: int) -> container.Frame:
        """Frame i, fully verified; nothing else is read."""
        e = self.entries[i]
        self._f.seek(e["offset"])
        data = self._f.read(e["length"])
        if len(data) != e["length"]:
            raise ContainerError(f"frame {i}: truncated")
        try:
            frame, end = container.unpack_frame(data, 0)
        except ContainerError as exc:
            msg = _one_line(exc).replace(" in frame at byte 0", "").replace(" at byte 0", "")
            raise type(exc)(f"frame {i} (byte {e['offset']}): {msg}") from None
        if end != len(data):
            raise ContainerError(f"frame {i}: length disagrees with the index")
        return frame

    def read_header(self, i: int) -> dict:
        """Frame i's header (latent descriptor included), checked by the header CRC only."""
        return container.read_frame_header(self._f, self.entries[i]["offset"], self.size).header

    def decode(self, i: int) -> np.ndarray:
        """Frame i's decoded points; errors name the frame."""
        from .api import decode_frame

        frame = self.read_frame(i)
        try:
            return decode_frame(frame)
        except RecError as exc:
            raise type(exc)(f"frame {i}: {_one_line(exc)}") from None

    def pose(self, i: int) -> np.ndarray | None:
        p = self.entries[i].get("pose")
        return None if p is None else np.asarray(p, dtype=np.float64).reshape(4, 4)

    def check(self, i: int) -> str:
        """``ok`` or why frame i fails its checks (CRCs and structure)."""
        try:
            self.read_frame(i)
            return "ok"
        except ContainerError as exc:
            return _one_line(exc)


def is_archive(path: str) -> bool:
    """True for a multi-frame `.rec` (footer present, or frames running past the first)."""
    if path == "-" or not os.path.isfile(path):
        return False
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            if size >= _FOOTER.size + 28:
                f.seek(size - 4)
                if f.read(4) == FOOTER_MAGIC:
                    return True
            return container.read_frame_header(f, 0, size).end < size
    except (OSError, ContainerError):
        return False


def _read_index_only(f: BinaryIO, size: int) -> tuple[list[dict], dict]:
    import msgpack

    if size < _FOOTER.size + 28:
        raise ContainerError("not an archive (too short)")
    f.seek(size - _FOOTER.size)
    idx_off, idx_len, major, _minor, fflags, magic = _FOOTER.unpack(f.read(_FOOTER.size))
    if magic != FOOTER_MAGIC:
        raise ContainerError("not an archive (no footer)")
    if major != MAJOR:
        raise container.VersionError(f"unsupported .rec archive major version {major}")
    if fflags or idx_off + idx_len != size - _FOOTER.size or idx_len < _INDEX_PREFIX.size + 4:
        raise ContainerError("corrupt archive footer")
    f.seek(idx_off)
    block = f.read(idx_len)
    imagic, mlen = _INDEX_PREFIX.unpack(block[: _INDEX_PREFIX.size])
    if imagic != INDEX_MAGIC or _INDEX_PREFIX.size + mlen + 4 != idx_len:
        raise ContainerError("corrupt archive index block")
    if _CRC.unpack(block[-4:])[0] != container._crc(block[:-4]):
        raise ChecksumError("archive index checksum mismatch")
    try:
        index = msgpack.unpackb(block[_INDEX_PREFIX.size : -4], raw=False, strict_map_key=True)
        entries = [dict(e, offset=int(e["offset"]), length=int(e["length"])) for e in index["frames"]]
        meta = index.get("meta") or {}
    except Exception as exc:
        raise ContainerError(f"corrupt archive index ({type(exc).__name__})") from None
    expect = 0
    for i, e in enumerate(entries):
        if e["offset"] != expect or e["length"] < 28:
            raise ContainerError(f"archive index entry {i} does not follow frame {i - 1}")
        expect += e["length"]
    if expect != idx_off or not entries:
        raise ContainerError("archive index does not cover the frames")
    return entries, meta


def _single_frame(f: BinaryIO, size: int) -> dict | None:
    try:
        info = container.read_frame_header(f, 0, size)
    except ContainerError:
        return None
    if info.end != size:
        return None
    e = entry_for(info.header, info.header_length, info.length)
    e["offset"] = 0
    return e


# ----------------------------------------------------------------------------- selection
def parse_frames(spec: str | None, n: int) -> list[int]:
    """Frame indices from python-slice syntax: ``100:200``, ``::10``, ``-5:``, ``7``, and
    comma-separated unions of those (``0,10:20``); duplicates removed, order kept."""
    if spec is None or not str(spec).strip():
        return list(range(n))
    out: list[int] = []
    seen = set()
    for part in str(spec).split(","):
        part = part.strip()
        try:
            if ":" in part:
                bits = part.split(":")
                if len(bits) > 3:
                    raise ValueError
                vals = [int(b) if b.strip() else None for b in bits] + [None] * (3 - len(bits))
                if vals[2] == 0:
                    raise ValueError
                idx = range(n)[slice(*vals)]
            else:
                k = int(part)
                if not -n <= k < n:
                    raise RecError(f"--frames {spec}: frame {k} out of range (archive has {n} frames)")
                idx = [k % n]
        except ValueError:
            raise RecError(f"--frames {spec!r}: use python slice syntax, e.g. 100:200, ::10, -5:, 7") from None
        for k in idx:
            if k not in seen:
                seen.add(k)
                out.append(k)
    return out


def _out_name(entry: dict, i: int, fmt: str | None, src_suffix: str | None) -> str:
    from .formats import FORMATS

    name = entry.get("name")
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        name = f"{i:06d}{src_suffix or '.bin'}"
    stem, suffix = os.path.splitext(name)
    if fmt is not None:
        suffix = FORMATS[fmt].suffixes[0]
    elif isinstance(src_suffix, str) and src_suffix.startswith(".") and "/" not in src_suffix:
        suffix = src_suffix
    return stem + (suffix or ".bin")


def extract(path: str, outdir: str, frames: str | None = None, fmt: str | None = None, force: bool = False,
            progress: bool = False, report=None) -> tuple[int, list[int]]:
    """Write the selected frames as point files in ``outdir``; (written, bad frame indices)."""
    from tqdm import tqdm

    from .api import decode_frame
    from .formats import PointCloud, format_for_path, write_points

    report = report or _Quiet()
    if fmt is not None:
        fmt = format_for_path("x", fmt)
    with Archive.open(path, recover=True) as ar:
        if ar.problem:
            report.error(f"{path}: {ar.problem}; {len(ar)} frames recovered by walking the file")
        sel = parse_frames(frames, len(ar))
        os.makedirs(outdir, exist_ok=True)
        used: set = set()
        bad: list[int] = []
        written = 0
        for i in tqdm(sel, unit="scan", disable=not progress, file=sys.stderr, dynamic_ncols=True, leave=False):
            try:
                frame = ar.read_frame(i)
                src = frame.header.get("source") if isinstance(frame.header.get("source"), dict) else {}
                name = _out_name(ar.entries[i], i, fmt, src.get("suffix"))
                if name in used:
                    stem, suf = os.path.splitext(name)
                    name = f"{stem}.{i:06d}{suf}"
                used.add(name)
                target = os.path.join(outdir, name)
                if os.path.lexists(target) and not force:
                    raise RecError(f"{target}: already exists; use -f to overwrite")
                try:
                    pts = decode_frame(frame)
                except RecError as exc:
                    raise type(exc)(f"frame {i}: {_one_line(exc)}") from None
                write_points(target, PointCloud(pts, None), fmt)
                written += 1
            except RecError as exc:
                bad.append(i)
                report.error(f"{path}: {_one_line(exc)}")
        return written, bad


# ----------------------------------------------------------------------------- merging
class VoxelMap:
    """Streaming voxel downsampling: one centroid per occupied voxel of a grid anchored at the
    world origin, so adding clouds in pieces gives the same map as adding them at once."""

    _BITS = 21
    _OFF = 1 << 20

    def __init__(self, voxel: float, flush_points: int = 2_000_000):
        if not voxel > 0:
            raise RecError("--voxel must be > 0")
        self.voxel = float(voxel)
        self.flush_points = flush_points
        self.keys = np.zeros(0, dtype=np.int64)
        self.sums = np.zeros((0, 3), dtype=np.float64)
        self.counts = np.zeros(0, dtype=np.int64)
        self._pending: list[np.ndarray] = []
        self._n = 0

    def add(self, pts: np.ndarray) -> None:
        if len(pts):
            self._pending.append(np.asarray(pts, dtype=np.float64))
            self._n += len(pts)
            if self._n >= self.flush_points:
                self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        p = np.concatenate(self._pending)
        self._pending, self._n = [], 0
        ijk = np.floor(p / self.voxel).astype(np.int64) + self._OFF
        if ijk.min() < 0 or ijk.max() >= (1 << self._BITS):
            raise RecError(f"map too large for --voxel {self.voxel:g} (over {self._OFF * self.voxel:g} m from the origin)")
        key = (ijk[:, 0] << (2 * self._BITS)) | (ijk[:, 1] << self._BITS) | ijk[:, 2]
        allk = np.concatenate([self.keys, key])
        uk, inv = np.unique(allk, return_inverse=True)
        m = len(self.keys)
        sums = np.zeros((len(uk), 3))
        for j in range(3):
            sums[:, j] = np.bincount(inv[m:], weights=p[:, j], minlength=len(uk))
        counts = np.bincount(inv[m:], minlength=len(uk)).astype(np.int64)
        if m:
            sums[inv[:m]] += self.sums
            counts[inv[:m]] += self.counts
        self.keys, self.sums, self.counts = uk, sums, counts

    def points(self) -> np.ndarray:
        self._flush()
        return (self.sums / self.counts[:, None]).astype(np.float32) if len(self.keys) else np.zeros((0, 3), np.float32)


class _PointList:
    """All points, kept as float32 chunks (the map without downsampling)."""

    def __init__(self):
        self._chunks: list[np.ndarray] = []

    def add(self, pts: np.ndarray) -> None:
        if len(pts):
            self._chunks.append(np.asarray(pts, dtype=np.float32))

    def points(self) -> np.ndarray:
        return np.concatenate(self._chunks) if self._chunks else np.zeros((0, 3), np.float32)


def transform(pts: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (N×3) moved by a 4×4 pose, in float64."""
    p = np.asarray(pts, dtype=np.float64)
    return p @ pose[:3, :3].T + pose[:3, 3]


def map_accumulator(voxel: float | None):
    return VoxelMap(voxel) if voxel else _PointList()


def merge(path: str, output: str | None, voxel: float | None = None, frames: str | None = None,
          poses: str | None = None, calib: str | None = None, fmt: str | None = None, force: bool = False,
          progress: bool = False, report=None) -> tuple[np.ndarray, list[int]]:
    """Every selected frame, decoded and moved by its pose, into one world map written to
    ``output`` (when given); returns (map points, bad frame indices). Only the map is held."""
    from tqdm import tqdm

    from .formats import PointCloud, write_points

    report = report or _Quiet()
    if output is not None and os.path.lexists(output) and not force:
        raise RecError(f"{output}: already exists; use -f to overwrite")
    P = load_poses(poses, calib) if poses else None
    acc = map_accumulator(voxel)
    bad: list[int] = []
    with Archive.open(path, recover=True) as ar:
        if ar.problem:
            report.error(f"{path}: {ar.problem}; {len(ar)} frames recovered by walking the file")
        sel = parse_frames(frames, len(ar))
        for i in tqdm(sel, unit="scan", disable=not progress, file=sys.stderr, dynamic_ncols=True, leave=False):
            e = ar.entries[i]
            if P is not None:
                k = int(e.get("frame", i))
                if not 0 <= k < len(P):
                    raise RecError(f"{poses}: no pose for frame {k}")
                pose = P[k]
            else:
                pose = ar.pose(i)
                if pose is None:
                    raise RecError(f"{path}: frame {i} has no pose; give --poses")
            try:
                pts = ar.decode(i)
            except RecError as exc:
                bad.append(i)
                report.error(f"{path}: {_one_line(exc)}")
                continue
            acc.add(transform(pts, pose))
    pts = acc.points()
    if output is not None:
        write_points(output, PointCloud(pts, None), fmt)
    return pts, bad

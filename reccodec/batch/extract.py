"""Reading archives back: a slice of frames to point files (``extract``), or every frame moved by
its pose into one world map (``merge``), optionally voxel-downsampled while streaming."""

from __future__ import annotations

import os
import sys

import numpy as np

from ..container import RecFile
from ..errors import RecError, one_line
from .create import Quiet
from .inputs import load_poses

__all__ = ['parse_frames', 'extract', 'merge', 'VoxelMap', 'transform', 'map_accumulator']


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
    if not out and n:
        raise RecError(f"--frames {spec}: selects no frames (archive has {n} frames)")
    return out


def safe_name(name) -> str | None:
    """An archive member's name as a relative ``/``-separated path that stays inside the output
    folder, or None (absolute, ``..``, ``.`` or empty parts, backslashes, drive letters)."""
    if not isinstance(name, str) or not name or "\\" in name or "\0" in name or name.startswith("/"):
        return None
    parts = name.split("/")
    if any(q in ("", ".", "..") for q in parts) or os.path.splitdrive(name)[0] or os.path.isabs(name):
        return None
    return "/".join(parts)


def _out_name(entry: dict, i: int, fmt: str | None, src_suffix: str | None) -> str:
    from ..formats import FORMATS

    name = safe_name(entry.get("name"))
    if name is None:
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

    from ..api.decode import decompress
    from ..formats import PointCloud, format_for_path, write_points

    report = report or Quiet()
    if fmt is not None:
        fmt = format_for_path("x", fmt)
    with RecFile.open(path, recover=True) as ar:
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
                given = ar.entries[i].get("name")
                name = _out_name(ar.entries[i], i, fmt, src.get("suffix"))
                if isinstance(given, str) and given and safe_name(given) is None:
                    report.warn(f"{path}: frame {i} has the unsafe name {given!r} (it would leave {outdir}); "
                                f"written as {name}")
                if name in used:
                    stem, suf = os.path.splitext(name)
                    name = f"{stem}.{i:06d}{suf}"
                used.add(name)
                target = _inside(outdir, name)
                if os.path.lexists(target) and not force:
                    raise RecError(f"{target}: already exists; use -f to overwrite")
                try:
                    cloud = decompress(frame)
                except RecError as exc:
                    raise type(exc)(f"frame {i}: {one_line(exc)}") from None
                write_points(target, PointCloud(cloud.xyz, cloud.intensity), fmt)
                written += 1
            except RecError as exc:
                bad.append(i)
                report.error(f"{path}: {one_line(exc)}")
        return written, bad



def _inside(outdir: str, name: str) -> str:
    """``outdir/name`` with its folders made, refused when it resolves (through links already
    there) outside ``outdir``."""
    target = os.path.join(outdir, *name.split("/"))
    sub = os.path.dirname(target)
    root = os.path.realpath(outdir)
    if os.path.commonpath([root, os.path.realpath(target)]) != root:
        raise RecError(f"{target}: resolves outside {outdir}; not written")
    if not os.path.isdir(sub):
        try:
            os.makedirs(sub, exist_ok=True)
        except OSError as exc:
            raise RecError(f"{sub}: cannot create folder ({exc.strerror or exc})") from None
    return target


class VoxelMap:
    """Streaming voxel downsampling: one centroid per occupied voxel of a grid anchored at the
    world origin, so adding clouds in pieces gives the same map as adding them at once. The
    intensity of a voxel is the mean of its points' (kept only while every cloud has one)."""

    _BITS = 21
    _OFF = 1 << 20

    def __init__(self, voxel: float, flush_points: int = 2_000_000):
        if not voxel > 0:
            raise RecError("--voxel must be > 0")
        self.voxel = float(voxel)
        self.flush_points = flush_points
        self.keys = np.zeros(0, dtype=np.int64)
        self.sums = np.zeros((0, 4), dtype=np.float64)
        self.counts = np.zeros(0, dtype=np.int64)
        self.has_intensity = True
        self._pending: list[np.ndarray] = []
        self._n = 0

    def add(self, pts: np.ndarray, intensity: np.ndarray | None = None) -> None:
        if intensity is None:
            self.has_intensity = False
        if len(pts):
            q = np.empty((len(pts), 4))
            q[:, :3] = pts
            q[:, 3] = 0.0 if intensity is None else intensity
            self._pending.append(q)
            self._n += len(pts)
            if self._n >= self.flush_points:
                self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        p = np.concatenate(self._pending)
        self._pending, self._n = [], 0
        ijk = np.floor(p[:, :3] / self.voxel).astype(np.int64) + self._OFF
        if ijk.min() < 0 or ijk.max() >= (1 << self._BITS):
            raise RecError(f"map too large for --voxel {self.voxel:g} (over {self._OFF * self.voxel:g} m from the origin)")
        key = (ijk[:, 0] << (2 * self._BITS)) | (ijk[:, 1] << self._BITS) | ijk[:, 2]
        allk = np.concatenate([self.keys, key])
        uk, inv = np.unique(allk, return_inverse=True)
        m = len(self.keys)
        sums = np.zeros((len(uk), 4))
        for j in range(4):
            sums[:, j] = np.bincount(inv[m:], weights=p[:, j], minlength=len(uk))
        counts = np.bincount(inv[m:], minlength=len(uk)).astype(np.int64)
        if m:
            sums[inv[:m]] += self.sums
            counts[inv[:m]] += self.counts
        self.keys, self.sums, self.counts = uk, sums, counts

    def points(self) -> np.ndarray:
        self._flush()
        return (self.sums[:, :3] / self.counts[:, None]).astype(np.float32) if len(self.keys) else np.zeros((0, 3), np.float32)

    def intensity(self) -> np.ndarray | None:
        if not self.has_intensity:
            return None
        self._flush()
        return (self.sums[:, 3] / self.counts).astype(np.float32) if len(self.keys) else np.zeros(0, np.float32)


class _PointList:
    """All points, kept as float32 chunks (the map without downsampling)."""

    def __init__(self):
        self._chunks: list[np.ndarray] = []
        self._inten: list[np.ndarray] = []
        self.has_intensity = True

    def add(self, pts: np.ndarray, intensity: np.ndarray | None = None) -> None:
        if intensity is None:
            self.has_intensity, self._inten = False, []
        if len(pts):
            self._chunks.append(np.asarray(pts, dtype=np.float32))
            if self.has_intensity:
                self._inten.append(np.asarray(intensity, dtype=np.float32))

    def points(self) -> np.ndarray:
        return np.concatenate(self._chunks) if self._chunks else np.zeros((0, 3), np.float32)

    def intensity(self) -> np.ndarray | None:
        if not self.has_intensity:
            return None
        return np.concatenate(self._inten) if self._inten else np.zeros(0, np.float32)


def transform(pts: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (N×3) moved by a 4×4 pose, in float64."""
    p = np.asarray(pts, dtype=np.float64)
    return p @ pose[:3, :3].T + pose[:3, 3]


def map_accumulator(voxel: float | None):
    return VoxelMap(voxel) if voxel else _PointList()


def merge_map(rec: RecFile, voxel: float | None = None, frames: str | None = None, P: np.ndarray | None = None,
              progress: bool = False, report=None) -> tuple[np.ndarray, np.ndarray | None, list[int]]:
    """Every selected frame of an open RecFile decoded and moved by its pose (``P[frame]`` when
    given, else the frame's own) into one world map: (points, intensity or None, bad frames)."""
    from tqdm import tqdm

    from ..api.decode import decompress

    report = report or Quiet()
    acc = map_accumulator(voxel)
    bad: list[int] = []
    sel = parse_frames(frames, len(rec))
    for i in tqdm(sel, unit="scan", disable=not progress, file=sys.stderr, dynamic_ncols=True, leave=False):
        e = rec.entries[i]
        if P is not None:
            k = int(e.get("frame", i))
            if not 0 <= k < len(P):
                raise RecError(f"no pose for frame {k} in the poses given")
            pose = P[k]
        else:
            pose = rec.pose(i)
            if pose is None:
                raise RecError(f"{rec.path}: frame {i} has no pose; give --poses")
        try:
            cloud = decompress(rec.read_frame(i))
        except RecError as exc:
            bad.append(i)
            report.error(f"{rec.path}: frame {i}: {one_line(exc)}")
            continue
        acc.add(transform(cloud.xyz, pose), cloud.intensity)
    return acc.points(), acc.intensity(), bad


def merge(path: str, output: str | None, voxel: float | None = None, frames: str | None = None,
          poses: str | None = None, calib: str | None = None, fmt: str | None = None, force: bool = False,
          progress: bool = False, report=None) -> tuple[np.ndarray, list[int]]:
    """Every selected frame, decoded and moved by its pose, into one world map written to
    ``output`` (when given); returns (map points, bad frame indices). Only the map is held."""
    from ..formats import PointCloud, write_points

    report = report or Quiet()
    if output is not None and os.path.lexists(output) and not force:
        raise RecError(f"{output}: already exists; use -f to overwrite")
    P = load_poses(poses, calib) if poses else None
    with RecFile.open(path, recover=True) as ar:
        if ar.problem:
            report.error(f"{path}: {ar.problem}; {len(ar)} frames recovered by walking the file")
        try:
            pts, inten, bad = merge_map(ar, voxel, frames, P, progress, report)
        except RecError as exc:
            raise RecError(str(exc).replace("the poses given", str(poses))) from None
    if output is not None:
        write_points(output, PointCloud(pts, inten), fmt)
    return pts, bad

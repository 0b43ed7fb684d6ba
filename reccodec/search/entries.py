"""Database entries: where a searchable frame came from (file, frame, pose, timestamp, place code),
read from frame headers and archive indexes only."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .place import header_place

__all__ = ["Entry", "Match", "frame_entry", "expand_paths", "pose_distance"]


@dataclass(slots=True)
class Entry:
    """Where a database latent came from."""

    path: str
    frame: int = 0
    pose: np.ndarray | None = None  # 4×4 T_world_sensor
    timestamp: float | None = None
    codec: str = ""
    archive: bool = False
    place: np.ndarray | None = field(default=None, repr=False, compare=False)  # R×S heights (m)

    @property
    def label(self) -> str:
        return f"{self.path}#{self.frame}" if self.archive else self.path

    def without_place(self) -> "Entry":
        """This entry without its float place heights (a database keeps its own int8 copy)."""
        return self if self.place is None else replace(self, place=None)


@dataclass
class Match:
    index: int
    score: float
    yaw_deg: float
    entry: Entry
    prefilter: float = float("nan")
    roll_px: int = 0
    shift_cols: int = 0
    distance_m: float | None = None

    def to_dict(self) -> dict:
        e = self.entry
        return {
            "path": e.path, "frame": e.frame, "score": round(float(self.score), 6),
            "yaw_deg": round(float(self.yaw_deg), 2), "prefilter": None if math.isnan(self.prefilter) else round(float(self.prefilter), 6),
            "distance_m": None if self.distance_m is None else round(float(self.distance_m), 3),
            "timestamp": e.timestamp, "codec": e.codec,
        }


def _as_pose(v) -> np.ndarray | None:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        return None
    return a if np.isfinite(a).all() else None


def _as_time(v) -> float | None:
    try:
        t = float(v)
    except (TypeError, ValueError):
        return None
    return t if math.isfinite(t) else None


def pose_distance(entry: Entry, query_pose: np.ndarray | None) -> float | None:
    """Metres between an entry's and a query's positions, when both poses are known."""
    if query_pose is None or entry.pose is None:
        return None
    return float(np.linalg.norm(entry.pose[:3, 3] - query_pose[:3, 3]))


def frame_entry(rf, i: int) -> Entry:
    """The :class:`Entry` of frame ``i`` of an open RecFile: pose and timestamp from the header's
    meta, else from the archive index; the place code from the header."""
    h = rf.frames[i].header
    meta = h.get("meta") if isinstance(h.get("meta"), dict) else {}
    idx = (rf.index or {}).get("frames", []) if rf.archive else []
    ie = idx[i] if i < len(idx) and isinstance(idx[i], dict) else {}
    pose = _as_pose(meta["pose"]) if "pose" in meta else None
    if pose is None and "pose" in ie:
        pose = _as_pose(ie["pose"])
    ts = _as_time(meta["timestamp"]) if "timestamp" in meta else None
    if ts is None and "timestamp" in ie:
        ts = _as_time(ie["timestamp"])
    return Entry(os.path.abspath(rf.path), i, pose, ts, str(h.get("codec", "")), rf.archive, header_place(h))


def expand_paths(paths) -> list[str]:
    """`.rec` files of ``paths``: files as given, directories searched recursively."""
    out = []
    for p in paths:
        p = os.fspath(p)
        if os.path.isdir(p):
            found = sorted(str(f) for f in Path(p).rglob("*.rec") if f.is_file())
            out.extend(found)
        else:
            out.append(p)
    return out

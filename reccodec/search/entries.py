"""Database entries: where a searchable frame came from (file, frame, pose, timestamp, place code),
read from frame headers and archive indexes only."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .place import header_place
from .types import Entry

__all__ = ["frame_entry", "expand_paths"]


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

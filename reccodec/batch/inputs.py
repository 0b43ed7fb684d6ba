"""Archive inputs: point files, folders and KITTI layouts, with poses and timestamps."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from ..errors import RecError

__all__ = ['Item', 'collect_inputs', 'kitti_sequence_dir', 'load_poses']


_NUM = re.compile(r"^(\d+)$")


@dataclass
class Item:
    """One input scan: where it is and what the index records about it."""

    path: str
    name: str
    frame: int
    pose: list[float] | None = None  # T_world_sensor, 16 floats row-major
    timestamp: float | None = None

    def load(self, fmt: str | None = None):
        """(cloud, header source, header meta) of this scan, read from its file."""
        from ..formats import format_for_path, read_points

        fmt_name = format_for_path(self.path, fmt)
        cloud = read_points(self.path, fmt)
        source = {"format": fmt_name, "name": self.name, "suffix": os.path.splitext(self.path)[1].lower(),
                  "bytes": int(os.path.getsize(self.path)), "intensity": cloud.intensity is not None}
        meta = {"frame": int(self.frame)}
        if self.pose is not None:
            meta["pose"] = list(self.pose)
        if self.timestamp is not None:
            meta["timestamp"] = float(self.timestamp)
        return cloud, source, meta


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
    from ..learn.datasets import read_calib, read_poses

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
    from ..learn.datasets import KittiSequence

    paths = list(paths)
    items: list[Item] = []
    bases: list[str] = []  # the folder each item's name is taken relative to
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
                bases.append(os.path.dirname(ks.path(f)))
        elif os.path.isdir(p):
            from pathlib import Path

            found = sorted(str(q) for q in Path(p).rglob("*") if q.is_file() and (want is None or want(str(q))))
            items.extend(Item(q, os.path.basename(q), -1) for q in found)
            bases.extend([p] * len(found))
        else:
            items.append(Item(p, os.path.basename(p), -1))
            bases.append(os.path.dirname(p))
    _relative_names(items, bases)
    stems = [os.path.splitext(os.path.basename(it.name))[0] for it in items]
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


def _relative_names(items: list[Item], bases: list[str]) -> None:
    """Name every item by its path relative to the folder common to all inputs (``/``-separated):
    the files of one ``-r`` folder keep their subfolders (``a/000.bin``, ``b/000.bin``), several
    folders are told apart by their own names, and files from one folder keep their base names."""
    if not items:
        return
    try:
        root = os.path.commonpath([os.path.abspath(b or os.curdir) for b in set(bases)])
    except ValueError:  # different drives
        return
    for it in items:
        rel = os.path.relpath(os.path.abspath(it.path), root)
        if not rel.startswith(os.pardir):
            it.name = rel.replace(os.sep, "/")


def _kitti_without_poses(root: str, seq: str):
    """The KITTI loader, ignoring the poses file that --poses replaces."""
    from ..learn.datasets import KittiSequence

    class _NoPoses(KittiSequence):
        def _find_poses(self):
            return None

    return _NoPoses(root, seq)

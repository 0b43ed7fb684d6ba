"""Dataset loaders, keyed by name in a registry (in the style of kiss-icp's dataloaders).

Every loader yields :class:`Scan` tuples ``(points, pose, sequence, index)``: ``points`` is
(N, 4) float32 x, y, z, reflectance in the sensor frame, ``pose`` the 4x4 float64
``T_world_velo`` and ``index`` the frame number. The paper's place-recognition loss (eq. 5)
needs the distance between two scans' poses; these are the poses it uses.

``kitti`` reads the KITTI odometry layout (real and simulated alike, see :mod:`reccodec.sim`):
``sequences/XX/velodyne/NNNNNN.bin``, ``poses/XX.txt`` (left-camera poses, one 3x4 row-major
line per frame), ``sequences/XX/calib.txt`` (``Tr`` velodyne -> camera) and
``sequences/XX/times.txt``. Velodyne poses are ``T_world_velo = T_world_cam · Tr``. Frames may
be missing: the loader iterates over the ``.bin`` files present and takes pose and time line
*n* for frame *n*.
"""

from __future__ import annotations

import os
import re
from typing import Callable, Iterator, NamedTuple

import numpy as np

from ..errors import RecError

__all__ = [
    "Scan",
    "register_dataset",
    "get_dataset",
    "available_datasets",
    "KittiSequence",
    "read_calib",
    "read_poses",
    "read_times",
    "read_bin",
    "scan_times",
]

_REGISTRY: dict[str, type] = {}


def register_dataset(name: str) -> Callable[[type], type]:
    """Class decorator: make a loader available as ``get_dataset(name, ...)``."""
    key = name.strip().lower()

    def deco(cls: type) -> type:
        if key in _REGISTRY and _REGISTRY[key] is not cls:
            raise RecError(f"dataset {name!r} is already registered")
        _REGISTRY[key] = cls
        return cls

    return deco


def available_datasets() -> list[str]:
    return sorted(_REGISTRY)


def get_dataset(name: str, *args, **kwargs):
    """Construct the loader registered as ``name``."""
    cls = _REGISTRY.get(str(name).strip().lower())
    if cls is None:
        raise RecError(f"unknown dataset {name!r}; choose one of: {', '.join(available_datasets())}")
    return cls(*args, **kwargs)


class Scan(NamedTuple):
    points: np.ndarray
    pose: np.ndarray | None
    sequence: str
    index: int


def read_bin(path: str) -> np.ndarray:
    """A KITTI ``.bin`` as (N, 4) float32."""
    size = os.path.getsize(path)
    if size % 16:
        raise RecError(f"{path}: size {size} is not a multiple of 16 bytes (float32 x4)")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4).astype(np.float32, copy=False)


def read_calib(path: str) -> dict[str, np.ndarray]:
    """KITTI ``calib.txt``: ``KEY: numbers`` lines. ``Tr`` (and any 12-number entry) comes back
    as a 4x4 matrix."""
    out: dict[str, np.ndarray] = {}
    with open(path) as f:
        for line in f:
            if ":" not in line:
                continue
            key, vals = line.split(":", 1)
            try:
                v = np.array(vals.split(), dtype=np.float64)
            except ValueError:
                raise RecError(f"{path}: bad calibration line {key!r}") from None
            if v.size == 12:
                m = np.eye(4)
                m[:3, :4] = v.reshape(3, 4)
                v = m
            out[key.strip()] = v
    return out


def read_poses(path: str) -> np.ndarray:
    """A KITTI poses file as (n, 4, 4) float64."""
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise RecError(f"{path}: bad poses file ({exc})") from None
    if a.size == 0:
        return np.zeros((0, 4, 4))
    if a.shape[1] != 12:
        raise RecError(f"{path}: pose lines must hold 12 numbers, found {a.shape[1]}")
    P = np.tile(np.eye(4), (len(a), 1, 1))
    P[:, :3, :4] = a.reshape(-1, 3, 4)
    return P


def read_times(path: str) -> np.ndarray:
    try:
        return np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as exc:
        raise RecError(f"{path}: bad times file ({exc})") from None


_BIN = re.compile(r"^(\d+)\.bin$")


@register_dataset("kitti")
class KittiSequence:
    """One sequence of a KITTI-odometry-layout dataset (real or simulated).

    ``root`` holds ``sequences/`` and ``poses/``. Without a poses file (KITTI's test
    sequences) poses are ``None``. ``relative=True`` re-expresses poses relative to frame 0's
    velodyne pose (so z is up for KITTI too, whose world frame is camera 0).
    """

    def __init__(self, root: str, sequence: str = "00", *, relative: bool = False):
        self.root = str(root)
        self.sequence = str(sequence)
        self.seq_dir = os.path.join(self.root, "sequences", self.sequence)
        self.velodyne_dir = os.path.join(self.seq_dir, "velodyne")
        if not os.path.isdir(self.velodyne_dir):
            raise RecError(f"{self.velodyne_dir}: no such directory (expected the KITTI odometry layout)")
        frames = []
        for name in os.listdir(self.velodyne_dir):
            m = _BIN.match(name)
            if m:
                frames.append(int(m.group(1)))
        self.frames = np.array(sorted(frames), dtype=np.int64)
        self._names = {int(m): f"{int(m):06d}.bin" for m in self.frames}
        for name in os.listdir(self.velodyne_dir):  # keep unusual zero padding readable
            m = _BIN.match(name)
            if m:
                self._names[int(m.group(1))] = name
        calib_path = os.path.join(self.seq_dir, "calib.txt")
        pose_path = self._find_poses()
        self.Tr = np.eye(4)
        if os.path.exists(calib_path):
            calib = read_calib(calib_path)
            if "Tr" in calib:
                self.Tr = np.asarray(calib["Tr"], dtype=np.float64)
            elif "Tr_velo_to_cam" in calib:
                self.Tr = np.asarray(calib["Tr_velo_to_cam"], dtype=np.float64)
            elif pose_path:
                raise RecError(f"{calib_path}: no Tr entry, cannot turn camera poses into velodyne poses")
        elif pose_path:
            raise RecError(f"{calib_path}: missing; camera poses need Tr to become velodyne poses")
        self.all_poses: np.ndarray | None = None  # T_world_velo for every pose line
        if pose_path:
            cam = read_poses(pose_path)
            self.all_poses = cam @ self.Tr
            if relative and len(self.all_poses):
                self.all_poses = np.linalg.inv(self.all_poses[0]) @ self.all_poses
            if len(self.frames) and self.frames[-1] >= len(self.all_poses):
                raise RecError(f"{pose_path}: {len(self.all_poses)} poses, but frame {int(self.frames[-1])} exists")
        times_path = os.path.join(self.seq_dir, "times.txt")
        self.all_times = read_times(times_path) if os.path.exists(times_path) else None
        if self.all_times is not None and len(self.frames) and self.frames[-1] >= len(self.all_times):
            raise RecError(f"{times_path}: {len(self.all_times)} times, but frame {int(self.frames[-1])} exists")

    def _find_poses(self) -> str | None:
        for p in (os.path.join(self.root, "poses", f"{self.sequence}.txt"), os.path.join(self.seq_dir, "poses.txt")):
            if os.path.exists(p):
                return p
        return None

    def __len__(self) -> int:
        return int(len(self.frames))

    @property
    def poses(self) -> np.ndarray | None:
        """``T_world_velo`` of the frames present, (len, 4, 4)."""
        return None if self.all_poses is None else self.all_poses[self.frames]

    @property
    def scan_times(self) -> np.ndarray | None:
        """Timestamps (s) of the frames present."""
        return None if self.all_times is None else self.all_times[self.frames]

    def pose(self, frame: int) -> np.ndarray | None:
        return None if self.all_poses is None else self.all_poses[int(frame)].copy()

    def path(self, frame: int) -> str:
        frame = int(frame)
        if frame not in self._names:
            raise RecError(f"sequence {self.sequence}: no frame {frame}")
        return os.path.join(self.velodyne_dir, self._names[frame])

    def read(self, frame: int) -> Scan:
        """The scan with frame number ``frame``."""
        return Scan(read_bin(self.path(frame)), self.pose(frame), self.sequence, int(frame))

    def __getitem__(self, i: int) -> Scan:
        """The ``i``-th frame present (not frame number ``i`` when frames are missing)."""
        return self.read(int(self.frames[i]))

    def __iter__(self) -> Iterator[Scan]:
        for f in self.frames:
            yield self.read(int(f))

    def __repr__(self) -> str:
        return f"KittiSequence({self.root!r}, {self.sequence!r}, {len(self)} frames)"


def scan_times(root: str, sequence: str = "00") -> np.ndarray | None:
    """Timestamps of the frames present in a KITTI-layout sequence."""
    return KittiSequence(root, sequence).scan_times

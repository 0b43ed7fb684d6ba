"""Writing a simulated drive in the KITTI odometry layout (:func:`write_sequence`)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import RecError
from .beams import BeamModel, Simulator, beam_model
from .kitti import KITTI00_CALIB, KITTI00_TR
from .scene import Scene, build_scene
from .trajectory import Trajectory, loop_summary, plan_trajectory


# Writing a sequence


@dataclass
class SimResult:
    out: str
    sequence: str
    trajectory: Trajectory
    summary: dict
    points: list[int]
    build_seconds: float
    scan_seconds: float
    triangles: int


def _fmt_rows(M: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in M)


def _atomic_write(path: str, data: bytes) -> None:
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def check_target(out: str, sequence: str, force: bool) -> bool:
    """Whether ``out`` already holds ``sequence``; raises unless ``force``."""
    seq_dir = os.path.join(out, "sequences", sequence)
    velo = os.path.join(seq_dir, "velodyne")
    taken = os.path.exists(os.path.join(out, "poses", f"{sequence}.txt")) or (
        os.path.isdir(velo) and any(f.endswith(".bin") for f in os.listdir(velo)))
    if taken and not force:
        raise RecError(f"{seq_dir} already holds a sequence (use -f to overwrite)")
    return taken


def write_sequence(out: str, n_scans: int = 200, seed: int = 0, sensor: "str | Sensor | BeamModel" = "kitti-hdl64",
                   sequence: str = "00", force: bool = False, nthreads: int = 0, min_gap: float = 30.0,
                   progress: Callable[[int], None] | None = None, scene: Scene | None = None) -> SimResult:
    """Simulate ``n_scans`` scans of seed ``seed``'s city and write them in the KITTI layout.

    ``scene`` may pass an already built ``build_scene(seed)`` to skip rebuilding it.
    """
    import time

    if n_scans < 1:
        raise RecError("need at least one scan")
    beams = beam_model(sensor)
    seq_dir = os.path.join(out, "sequences", sequence)
    velo = os.path.join(seq_dir, "velodyne")
    pose_path = os.path.join(out, "poses", f"{sequence}.txt")
    if check_target(out, sequence, force):
        for f in os.listdir(velo) if os.path.isdir(velo) else []:
            if f.endswith(".bin"):
                os.remove(os.path.join(velo, f))
    os.makedirs(velo, exist_ok=True)
    os.makedirs(os.path.dirname(pose_path), exist_ok=True)
    if scene is None:
        scene = build_scene(seed)
    elif scene.layout.seed != int(seed):
        raise RecError(f"scene was built for seed {scene.layout.seed}, not {seed}")
    traj = plan_trajectory(scene.layout, n_scans, seed)
    sim = Simulator(scene, beams, nthreads=nthreads)
    counts = []
    t0 = time.perf_counter()
    P = traj.poses
    for i, T in enumerate(P):
        before = P[i - 1] if i > 0 else None
        after = P[i + 1] if i + 1 < len(P) else None
        if before is None and after is None:
            after = T  # a single frame: standing still
        pts = sim.scan(T, np.random.default_rng([int(seed), 3, i]), before, after)
        _atomic_write(os.path.join(velo, f"{i:06d}.bin"), pts.astype("<f4").tobytes())
        counts.append(len(pts))
        if progress is not None:
            progress(1)
    scan_s = time.perf_counter() - t0
    inv_tr = np.linalg.inv(KITTI00_TR)
    cam = np.einsum("nij,jk->nik", traj.poses, inv_tr)[:, :3, :].reshape(-1, 12)
    _atomic_write(pose_path, _fmt_rows(cam).encode())
    _atomic_write(os.path.join(seq_dir, "calib.txt"), KITTI00_CALIB.encode())
    _atomic_write(os.path.join(seq_dir, "times.txt"), "".join(f"{t:.6e}\n" for t in traj.times).encode())
    summ = loop_summary(traj.positions, traj.headings, traj.times, min_gap=min_gap)
    return SimResult(out, sequence, traj, summ, counts, scene.build_seconds, scan_s, scene.n_triangles)

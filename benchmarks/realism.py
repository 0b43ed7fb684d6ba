"""Compare simulated scans with real KITTI scans, side by side.

    python benchmarks/realism.py [--real DIR] [--sim DIR] [--scans N] [--seeds 1,2,3] [--json FILE]

Statistics (averaged over up to N scans per side): points per scan, range histogram,
reflectance, the no-return fraction and per-ring occupancy of the 64x900 range image (eq. 1,
the paper's input), and local geometry from PCA over 10 nearest neighbours: planarity
(λ2−λ3)/λ1, linearity (λ1−λ2)/λ1, and the share of near-vertical normals (|n_z| > 0.9,
ground-like) and near-horizontal normals (|n_z| < 0.2, wall-like). Without ``--sim`` the
scans are simulated in memory along long drives of the ``--seeds``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from reccodec.projection import project  # noqa: E402
from reccodec.sensor import get_sensor  # noqa: E402

RANGE_BINS = [0, 3, 5, 7.5, 10, 15, 20, 30, 40, 60, 80, 120]
PLAN_BINS = [0, 0.2, 0.4, 0.6, 0.8, 1.0001]


def scan_stats(points: np.ndarray, rng: np.random.Generator, n_sample: int = 4000) -> dict:
    """Statistics of one scan (sensor frame)."""
    from scipy.spatial import cKDTree

    p = points[np.isfinite(points[:, :3]).all(1)]
    xyz = p[:, :3].astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    ri = project(xyz, get_sensor("kitti-hdl64"))
    occ = (ri.range > 0).mean(axis=1)
    tree = cKDTree(xyz)
    sub = rng.choice(len(xyz), size=min(n_sample, len(xyz)), replace=False)
    _, nn = tree.query(xyz[sub], k=10)
    q = xyz[nn]
    q = q - q.mean(axis=1, keepdims=True)
    C = np.einsum("nki,nkj->nij", q, q) / 10.0
    w, v = np.linalg.eigh(C)  # ascending
    l3, l2, l1 = w[:, 0], w[:, 1], w[:, 2]
    l1 = np.maximum(l1, 1e-12)
    plan = (l2 - l3) / l1
    lin = (l1 - l2) / l1
    nz = np.abs(v[:, 2, 0])
    return {
        "points": float(len(p)),
        "range_hist": np.histogram(r, bins=RANGE_BINS)[0] / max(len(r), 1),
        "range_q": np.percentile(r, [10, 50, 90, 99]),
        "intensity_mean": float(p[:, 3].mean()),
        "intensity_zero": float((p[:, 3] <= 0.0).mean()),
        "no_return": float(1.0 - (ri.range > 0).mean()),
        "ring_occ": occ,
        "planarity_hist": np.histogram(plan, bins=PLAN_BINS)[0] / len(plan),
        "planarity_mean": float(plan.mean()),
        "linearity_mean": float(lin.mean()),
        "normal_vertical": float((nz > 0.9).mean()),
        "normal_horizontal": float((nz < 0.2).mean()),
    }


def mean_stats(scans) -> dict:
    rng = np.random.default_rng(0)
    acc: dict = {}
    n = 0
    for pts in scans:
        s = scan_stats(pts, rng)
        for k, v in s.items():
            acc[k] = acc.get(k, 0) + np.asarray(v, dtype=np.float64)
        n += 1
    if n == 0:
        raise SystemExit("no scans to compare")
    out = {k: v / n for k, v in acc.items()}
    out["scans"] = n
    return out


def load_kitti(root: str, max_scans: int):
    from reccodec.learn.datasets import KittiSequence

    ds = KittiSequence(root, "00")
    idx = np.unique(np.linspace(0, len(ds) - 1, min(max_scans, len(ds))).round().astype(int))
    return [ds[int(i)].points for i in idx]


def simulate(seeds, n: int, frames: int = 1500):
    """``n`` scans spread over the drives of ``seeds`` (rolling shutter, de-skewed)."""
    from reccodec import sim

    t0 = time.perf_counter()
    scans = []
    per = [n // len(seeds) + (k < n % len(seeds)) for k in range(len(seeds))]
    for seed, m in zip(seeds, per):
        if m == 0:
            continue
        scene = sim.build_scene(seed)
        traj = sim.plan_trajectory(scene.layout, frames, seed)
        s = sim.Simulator(scene, "kitti-hdl64")
        P = traj.poses
        for i in np.linspace(1, frames - 2, m).round().astype(int):
            scans.append(s.scan(P[i], np.random.default_rng([seed, 3, int(i)]), P[i - 1], P[i + 1]))
    print(f"simulated {len(scans)} scans of seeds {seeds} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return scans


def report(real: dict, simd: dict) -> str:
    L = []
    row = lambda name, a, b, fmt="{:.3f}": L.append(f"{name:<34s}{fmt.format(a):>12s}{fmt.format(b):>12s}")  # noqa: E731
    L.append(f"{'statistic':<34s}{'real':>12s}{'sim':>12s}")
    row("scans compared", real["scans"], simd["scans"], "{:.0f}")
    row("points per scan", real["points"], simd["points"], "{:.0f}")
    for k, (a, b) in enumerate(zip(RANGE_BINS[:-1], RANGE_BINS[1:])):
        row(f"range {a:g}-{b:g} m (fraction)", real["range_hist"][k], simd["range_hist"][k])
    for q, a, b in zip((10, 50, 90, 99), real["range_q"], simd["range_q"]):
        row(f"range p{q} (m)", a, b, "{:.2f}")
    row("reflectance mean", real["intensity_mean"], simd["intensity_mean"])
    row("reflectance = 0 (fraction)", real["intensity_zero"], simd["intensity_zero"])
    row("no-return fraction 64x900", real["no_return"], simd["no_return"])
    occ_r, occ_s = real["ring_occ"], simd["ring_occ"]
    row("ring occupancy mean |diff|", float(np.abs(occ_r - occ_s).mean()), float("nan"))
    for k, (a, b) in enumerate(zip(PLAN_BINS[:-1], PLAN_BINS[1:])):
        row(f"planarity {a:.1f}-{min(b, 1):.1f} (fraction)", real["planarity_hist"][k], simd["planarity_hist"][k])
    row("planarity mean (10-NN PCA)", real["planarity_mean"], simd["planarity_mean"])
    row("linearity mean", real["linearity_mean"], simd["linearity_mean"])
    row("normals |n_z|>0.9 (ground-like)", real["normal_vertical"], simd["normal_vertical"])
    row("normals |n_z|<0.2 (wall-like)", real["normal_horizontal"], simd["normal_horizontal"])
    L.append("")
    L.append("per-ring occupancy of the 64x900 image (row: real / sim)")
    for r0 in range(0, 64, 8):
        a = " ".join(f"{v:.2f}" for v in occ_r[r0:r0 + 8])
        b = " ".join(f"{v:.2f}" for v in occ_s[r0:r0 + 8])
        L.append(f"  rows {r0:2d}-{r0 + 7:2d}  {a}  /  {b}")
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", default="/work/shared/data/kitti", help="KITTI-layout root with real scans")
    ap.add_argument("--sim", default=None, help="KITTI-layout root with simulated scans (default: simulate)")
    ap.add_argument("--scans", type=int, default=20, help="scans per side (evenly spaced)")
    ap.add_argument("--seeds", default="1,2,3", help="simulation seeds (comma separated)")
    ap.add_argument("--json", default=None, help="also write the figures here")
    a = ap.parse_args(argv)
    if not os.path.isdir(a.real):
        print(f"real data not found at {a.real}", file=sys.stderr)
        return 1
    real = mean_stats(load_kitti(a.real, a.scans))
    simd = mean_stats(load_kitti(a.sim, a.scans) if a.sim else simulate([int(x) for x in a.seeds.split(",")], a.scans))
    print(report(real, simd))
    if a.json:
        conv = lambda d: {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}  # noqa: E731
        with open(a.json, "w") as f:
            json.dump({"real": conv(real), "sim": conv(simd)}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

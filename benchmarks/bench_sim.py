"""Simulator speed: scene build time, then HDL-64E scans per second on one core.

    python benchmarks/bench_sim.py [--scans N] [--seed S] [--sensor NAME] [--threads T]

Scans are raycast with ``nthreads=1`` (one core) by default and include the whole per-scan
pipeline (rolling-shutter rays, noise, dropouts, de-skew); a second figure adds writing the
``.bin`` files. Scene building (mesh generation and the BVH) is timed separately.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def main(argv=None) -> int:
    from reccodec import sim

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sensor", default="kitti-hdl64")
    ap.add_argument("--threads", type=int, default=1, help="raycasting threads (1 = one core)")
    a = ap.parse_args(argv)

    t0 = time.perf_counter()
    scene = sim.build_scene(a.seed)
    build = time.perf_counter() - t0
    beams = sim.beam_model(a.sensor)
    traj = sim.plan_trajectory(scene.layout, a.scans + 2, a.seed)
    s = sim.Simulator(scene, beams, nthreads=a.threads)
    P = traj.poses
    print(f"scene: {scene.n_triangles} triangles, built in {build:.2f} s (seed {a.seed})")
    print(f"sensor: {beams.name}, {beams.beams} beams x {beams.azimuth_steps} azimuth steps "
          f"({len(s._d)} rays after the ego-car mask), threads={a.threads}")
    s.scan(P[1], np.random.default_rng(0), P[0], P[2])  # warm-up
    n_pts = 0
    t0 = time.perf_counter()
    for i in range(1, a.scans + 1):
        n_pts += len(s.scan(P[i], np.random.default_rng([a.seed, 3, i]), P[i - 1], P[i + 1]))
    dt = time.perf_counter() - t0
    print(f"simulate: {a.scans / dt:.1f} scans/s ({1000 * dt / a.scans:.1f} ms/scan, {n_pts / a.scans:.0f} points/scan)")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        for i in range(1, a.scans + 1):
            pts = s.scan(P[i], np.random.default_rng([a.seed, 3, i]), P[i - 1], P[i + 1])
            with open(os.path.join(tmp, f"{i:06d}.bin"), "wb") as f:
                f.write(pts.astype("<f4").tobytes())
        dt = time.perf_counter() - t0
    print(f"simulate + write: {a.scans / dt:.1f} scans/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

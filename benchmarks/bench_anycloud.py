"""Benchmark the ``points`` codec on clouds that are not one scan of a spinning LiDAR in its own
frame, against Draco at the same error bound.

    python benchmarks/bench_anycloud.py [--kitti DIR] [--poses FILE] [--calib FILE] [--merge 20] [--repeat 3]
        [--only SUBSTRING]

Clouds: two KITTI scans merged (the second shifted 3 m), ``--merge`` KITTI scans merged in the
world frame by their poses (``T_world_velo = T_world_cam · Tr``), a scan tilted by 10 deg, a
scan rounded to a 5 mm grid, a simulated Livox-like (rosette) frame, a shuffled scan, uniform
random points, a plane, a single point, all points equal, and a cloud 1e7 m across.

Per cloud: reccodec ``points`` bytes (``max_error=0.01``, no latent), Draco bytes at the matched
1 cm bound (the fewest quantisation bits whose cell diagonal/2 is within 1 cm over the cloud's
largest extent) plus zstd-19 of the float32 intensity, their ratio (reccodec / Draco+zstd, below
1 is better), the encode time of each and the part of reccodec's inside the octree coder (``oct
ms``: octree.estimate_bits and octree.encode), the largest nearest-neighbour distance from an
input point to Draco's decoded cloud (a lower bound of its error), and reccodec's peak traced
memory (tracemalloc) while encoding, from a separate run: in MB, as a multiple of the raw cloud
(N × 16 bytes: float32 x, y, z, intensity) and the part above what the caller held when the octree
coder was entered (``oct MB``). Times are single-threaded wall clock, the minimum of ``--repeat``
runs of each codec, alternating in one process, after one warm-up call of each (imports and
first-call costs left out).
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import glob  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402

import numpy as np  # noqa: E402
import zstandard  # noqa: E402

import reccodec  # noqa: E402

KITTI = "/work/shared/data/kitti/sequences/00/velodyne"
POSES = "/work/shared/data/kitti/poses/00.txt"
CALIB = "/work/shared/data/kitti/sequences/00/calib.txt"
MAX_ERROR = 0.01


def load(path):
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def kitti_tr(calib):
    for line in open(calib):
        if line.startswith("Tr:"):
            T = np.eye(4)
            T[:3, :4] = np.array([float(v) for v in line.split()[1:13]]).reshape(3, 4)
            return T
    raise SystemExit(f"no Tr in {calib}")


def merged_by_poses(files, poses, calib, n):
    Tr = kitti_tr(calib)
    P = np.loadtxt(poses).reshape(-1, 3, 4)
    parts = []
    for i, f in enumerate(files[:n]):
        T = np.eye(4)
        T[:3, :4] = P[i]
        T = T @ Tr  # T_world_velo
        q = load(f)
        w = q[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        parts.append(np.concatenate([w.astype(np.float32), q[:, 3:4]], 1))
    return np.concatenate(parts)


def rotated(q, deg):
    a = math.radians(deg)
    R = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    b = math.radians(0.6 * deg)
    R = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]]) @ R
    out = q.copy()
    out[:, :3] = (q[:, :3].astype(np.float64) @ R.T).astype(np.float32)
    return out


def livox_frame():
    from reccodec import sim

    scene = sim.build_scene(0)
    traj = sim.plan_trajectory(scene.layout, 3, 0)
    s = sim.Simulator(scene, "livox-avia", nthreads=1)
    return s.scan(traj.poses[1], np.random.default_rng(1), traj.poses[0], traj.poses[2])


def clouds(a):
    files = sorted(glob.glob(os.path.join(a.kitti, "*.bin")))
    k0, k1 = load(files[0]), load(files[1])
    rng = np.random.default_rng(0)
    shifted = k1.copy()
    shifted[:, 0] += 3.0
    n = 100_000
    yield "2 KITTI scans merged (+3 m)", np.concatenate([k0, shifted])
    yield f"{a.merge} KITTI scans by poses", merged_by_poses(files, a.poses, a.calib, a.merge)
    yield "KITTI tilted 10 deg", rotated(k0, 10.0)
    q5 = k0.copy()
    q5[:, :3] = (np.round(k0[:, :3].astype(np.float64) / 0.005) * 0.005).astype(np.float32)
    yield "KITTI on a 5 mm grid", q5
    yield "simulated livox-avia", livox_frame()
    yield "KITTI shuffled", k0[rng.permutation(len(k0))]
    u = np.concatenate([rng.uniform(-50, 50, (n, 3)), rng.uniform(0, 1, (n, 1))], 1).astype(np.float32)
    yield "uniform random 100 m cube", u
    pl = np.concatenate([rng.uniform(-50, 50, (n, 2)), np.zeros((n, 1)), rng.uniform(0, 1, (n, 1))], 1)
    yield "plane z=0", pl.astype(np.float32)
    yield "single point", np.array([[1.5, -2.25, 0.75, 0.5]], np.float32)
    yield "all points equal (10k)", np.tile(np.array([[3.0, 4.0, -1.0, 0.25]], np.float32), (10_000, 1))
    big = np.concatenate([rng.uniform(-5e6, 5e6, (n, 3)), rng.uniform(0, 1, (n, 1))], 1)
    yield "1e7 m extent (float64)", big


def draco_bits(extent):
    """The fewest quantisation bits whose cell (extent / (2^b - 1)) has half-diagonal <= MAX_ERROR."""
    for b in range(1, 31):
        if math.sqrt(3) / 2 * extent / (2**b - 1) <= MAX_ERROR:
            return b
    return 30


def draco(cloud):
    import DracoPy

    xyz = np.ascontiguousarray(cloud[:, :3], dtype=np.float64)
    ext = float(np.ptp(xyz, axis=0).max()) if len(xyz) else 0.0
    bits = draco_bits(max(ext, 1e-9))
    t0 = time.perf_counter()
    data = DracoPy.encode(xyz.astype(np.float32), quantization_bits=bits, compression_level=10)
    zi = zstandard.ZstdCompressor(level=19).compress(np.ascontiguousarray(cloud[:, 3], dtype="<f4").tobytes())
    ms = 1e3 * (time.perf_counter() - t0)
    err = float("nan")
    try:
        from scipy.spatial import cKDTree

        back = np.asarray(DracoPy.decode(data).points, dtype=np.float64)
        if len(back) and len(xyz) <= 3_000_000:
            err = float(cKDTree(back).query(xyz, k=1)[0].max())
    except Exception:  # noqa: BLE001 - a failed check leaves nan
        pass
    return len(data) + len(zi), ms, bits, err


class _OctreeMeter:
    """Time in octree.estimate_bits and octree.encode, and (traced) the peak above the memory held
    on entering octree.encode."""

    def __init__(self):
        from reccodec.codecs.points import octree

        self.mod, self.orig = octree, (octree.estimate_bits, octree.encode)
        self.ms = self.extra = self.peak = 0.0

    def __enter__(self):
        est, enc = self.orig

        def timed(f, traced=False):
            def call(*a, **k):
                if traced and tracemalloc.is_tracing():
                    cur, peak = tracemalloc.get_traced_memory()
                    tracemalloc.reset_peak()
                t0 = time.perf_counter()
                try:
                    return f(*a, **k)
                finally:
                    self.ms += 1e3 * (time.perf_counter() - t0)
                    if traced and tracemalloc.is_tracing():
                        inner = tracemalloc.get_traced_memory()[1]
                        self.extra = max(self.extra, inner - cur)
                        self.peak = max(self.peak, peak, inner)  # the peaks before and inside
            return call

        self.mod.estimate_bits, self.mod.encode = timed(est), timed(enc, True)
        return self

    def __exit__(self, *exc):
        self.mod.estimate_bits, self.mod.encode = self.orig


def ours(cloud):
    """(bytes, encode ms, octree ms, peak traced bytes, octree's part of it): the time from a run
    without tracemalloc (which slows every allocation), the peak from a second, traced run."""
    with _OctreeMeter() as m:
        t0 = time.perf_counter()
        data = reccodec.compress(cloud, codec="points", max_error=MAX_ERROR, latent=False)
        ms = 1e3 * (time.perf_counter() - t0)
    return len(data), ms, m.ms


def ours_peak(cloud):
    with _OctreeMeter() as m:
        tracemalloc.start()
        reccodec.compress(cloud, codec="points", max_error=MAX_ERROR, latent=False)
        peak = max(tracemalloc.get_traced_memory()[1], m.peak)
        tracemalloc.stop()
    return peak, m.extra


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", default=KITTI)
    ap.add_argument("--poses", default=POSES)
    ap.add_argument("--calib", default=CALIB)
    ap.add_argument("--merge", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", default="", help="only the clouds whose name holds this")
    a = ap.parse_args()
    warm = load(sorted(glob.glob(os.path.join(a.kitti, "*.bin")))[0])[::50]
    ours(warm), draco(warm)  # imports and first calls outside the timings
    print(f"{'cloud':<30} {'points':>9} {'reccodec B':>11} {'draco+zstd B':>12} {'ratio':>6} {'rec ms':>8} "
          f"{'oct ms':>7} {'draco ms':>8} {'bits':>4} {'draco err':>9} {'rec peak MB':>11} {'x raw':>6} {'oct MB':>7}")
    for name, c in clouds(a):
        if a.only not in name:
            continue
        ms = oms = dms = float("inf")
        for _ in range(max(a.repeat, 1)):
            b, t, ot = ours(c)
            if t < ms:
                ms, oms = t, ot
            db, dt, bits, derr = draco(c)
            dms = min(dms, dt)
        peak, extra = ours_peak(c)
        print(f"{name:<30} {len(c):>9,} {b:>11,} {db:>12,} {b / db:>6.2f} {ms:>8.0f} {oms:>7.0f} {dms:>8.0f} {bits:>4} "
              f"{derr:>9.4f} {peak / 2**20:>11.1f} {peak / (16 * max(len(c), 1)):>6.1f} {extra / 2**20:>7.1f}", flush=True)


if __name__ == "__main__":
    main()

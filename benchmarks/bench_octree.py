"""Benchmark the octree coder (reccodec.codecs.points.octree) against Draco and zstd at a 1 cm bound.

    python benchmarks/bench_octree.py [--data DIR] [--repeat 3] [--bound 0.01] [--scans 20]

Clouds: one KITTI scan; two scans merged with the second shifted by 3 m; ``--scans`` scans spread
over the sequence, transformed by the ground-truth poses into one map; a uniform random cloud.
Each is quantized to a grid of step 2·bound/√3, so every voxel centre lies within the bound.

Rows: octree geometry bytes (and with the intensity on a 1/100 grid as attributes), the
:func:`octree.estimate_bits` guess, Draco (level 7) at the smallest quantization bits whose
measured max nearest-neighbour error is within the bound, zstd-19 of the int32 cells, and the
traced peak (tracemalloc) of the octree encoder with the attributes, above its inputs. Times are
process CPU milliseconds (single-threaded, robust to other load on the machine), the minimum of
``--repeat`` runs; the octree times include the Morton sort and the reordering.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zstandard  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from reccodec.codecs.points import octree  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "kitti"


def load(path):
    return np.fromfile(path, np.float32).reshape(-1, 4)


def poses(data):
    """Velodyne-to-world 4×4 transforms of sequence 00 (camera poses composed with Tr)."""
    calib = {}
    for line in (data / "sequences" / "00" / "calib.txt").read_text().splitlines():
        k, _, v = line.partition(":")
        calib[k.strip()] = np.array(v.split(), np.float64)
    tr = np.eye(4)
    tr[:3] = calib["Tr"].reshape(3, 4)
    out = []
    for line in (data / "poses" / "00.txt").read_text().splitlines():
        p = np.eye(4)
        p[:3] = np.array(line.split(), np.float64).reshape(3, 4)
        out.append(p @ tr)
    return out


def clouds(data, nscans):
    files = sorted((data / "sequences" / "00" / "velodyne").glob("*.bin"))
    a, b = load(files[0]), load(files[1])
    yield "kitti scan", a[:, :3].astype(np.float64), a[:, 3]
    b2 = b[:, :3].astype(np.float64) + [3.0, 0, 0]
    yield "2 scans, +3 m", np.vstack([a[:, :3], b2]), np.r_[a[:, 3], b[:, 3]]
    T = poses(data)
    pick = np.linspace(0, len(files) - 1, nscans).round().astype(int)
    pts, its = [], []
    for i in pick:
        s = load(files[i])
        h = np.c_[s[:, :3].astype(np.float64), np.ones(len(s))]
        pts.append((h @ T[i].T)[:, :3])
        its.append(s[:, 3])
    yield f"{nscans} scans, posed", np.vstack(pts), np.concatenate(its)
    rng = np.random.default_rng(0)
    yield "uniform random", rng.uniform([0, 0, 0], [50, 50, 5], (120000, 3)), rng.uniform(0, 1, 120000)


def timed(f, repeat):
    best, out = None, None
    for _ in range(repeat):
        t = time.process_time()
        out = f()
        dt = (time.process_time() - t) * 1e3
        best = dt if best is None else min(best, dt)
    return out, best


def max_err(a, b):
    """Symmetric max nearest-neighbour distance between two clouds."""
    return max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max())


def draco(p, bound, repeat):
    import DracoPy

    ext = float((p.max(0) - p.min(0)).max())
    q = int(np.ceil(np.log2(ext / (2 * bound / np.sqrt(3)) + 1)))
    best = None
    for bits in (q - 1, q):
        if bits > 30:
            continue
        buf, te = timed(lambda: DracoPy.encode(p.astype(np.float32), quantization_bits=bits, compression_level=7), repeat)
        dec, td = timed(lambda: DracoPy.decode(buf), repeat)
        err = max_err(p, np.asarray(dec.points, np.float64))
        if err <= bound * 1.0001:
            best = (len(buf), te, td, bits, err)
            break
        best = (len(buf), te, td, bits, err)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--bound", type=float, default=0.01)
    ap.add_argument("--scans", type=int, default=20)
    ap.add_argument("--no-draco", action="store_true")
    a = ap.parse_args()
    step = 2 * a.bound / np.sqrt(3)
    print(f"octree compiled: {octree.compiled()}; grid step {step * 1000:.3f} mm (bound {a.bound * 1000:.0f} mm)")
    hdr = (f"{'cloud':18s} {'points':>8s} {'octree B':>9s} {'bpp':>5s} {'est B':>9s} {'enc ms':>7s} {'dec ms':>7s} "
           f"{'+K B':>9s} {'Draco B':>9s} {'q':>3s} {'Draco enc':>9s} {'dec':>6s} {'oct/Dr':>6s} {'zstd B':>9s} {'enc MB':>7s}")
    print(hdr)
    for name, p, inten in clouds(a.data, a.scans):
        lo = p.min(0)
        cells = np.floor((p - lo) / step).astype(np.int64)
        centre = (cells + 0.5) * step + lo
        assert np.sqrt(((centre - p) ** 2).sum(1)).max() <= a.bound + 1e-9
        K = np.round(inten.astype(np.float64) * 100).astype(np.int64)
        (buf, order), te = timed(lambda: octree.encode(cells), a.repeat)
        (dc, _), td = timed(lambda: octree.decode(buf, len(cells), False), a.repeat)
        assert np.array_equal(dc, cells[order])
        tracemalloc.start()
        bk, _ = octree.encode(cells, K)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        dk = octree.decode(bk, len(cells), True)[1]
        assert np.array_equal(dk, K[order])
        est = octree.estimate_bits(cells) / 8
        z = len(zstandard.ZstdCompressor(level=19).compress(cells.astype(np.int32).tobytes()))
        n = len(cells)
        if a.no_draco:
            dr = (0, 0.0, 0.0, 0, 0.0)
        else:
            dr = draco(p, a.bound, a.repeat)
        ratio = len(buf) / dr[0] if dr[0] else float("nan")
        print(f"{name:18s} {n:8d} {len(buf):9d} {8 * len(buf) / n:5.2f} {est:9.0f} {te:7.1f} {td:7.1f} {len(bk):9d} "
              f"{dr[0]:9d} {dr[3]:3d} {dr[1]:9.1f} {dr[2]:6.1f} {ratio:6.3f} {z:9d} {peak / 2**20:7.1f}", flush=True)


if __name__ == "__main__":
    main()

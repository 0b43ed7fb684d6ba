"""Benchmark the lossless range-image coder (reccodec.codecs.range.predictive) against PNG-16, JPEG-XL and zstd.

    python benchmarks/bench_range.py [scan.bin] [--step 0.02] [--repeat 30] [--level 3]

One KITTI-layout scan (float32 x, y, z, reflectance) is projected to the kitti-hdl64 range
image and quantized as the range codec does (q = round(r/step) + 1, 0 = no return). Every
coder gets the same integer image and must reproduce it exactly. Times are single-threaded
(BLAS/OpenMP pools pinned to one thread, JPEG-XL with numthreads=1); each is the median
wall-clock time of --repeat runs, with the minimum and the median CPU time of the thread
alongside, since a shared machine inflates wall-clock times.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zstandard  # noqa: E402

from reccodec.codecs.range import predictive  # noqa: E402
from reccodec.projection import project  # noqa: E402
from reccodec.sensor import get_sensor  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _timed(fn, repeat: int):
    """(last result, median wall ms, min wall ms, median thread-CPU ms)."""
    wall, cpu = [], []
    out = None
    for _ in range(repeat):
        c0, w0 = time.thread_time(), time.perf_counter()
        out = fn()
        w1, c1 = time.perf_counter(), time.thread_time()
        wall.append(w1 - w0)
        cpu.append(c1 - c0)
    return out, 1e3 * float(np.median(wall)), 1e3 * float(np.min(wall)), 1e3 * float(np.median(cpu))


def _row(name, nbytes, enc, dec, note=""):
    e = f"{enc[0]:7.2f} {enc[1]:7.2f} {enc[2]:7.2f}"
    d = f"{dec[0]:7.2f} {dec[1]:7.2f} {dec[2]:7.2f}" if dec else " " * 23
    print(f"{name:<22} {nbytes:>8} {e}   {d}  {note}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scan", nargs="?", default=str(ROOT / "fixtures" / "kitti00_000000.bin"))
    ap.add_argument("--step", type=float, default=0.02, help="quantization step in metres (default 0.02)")
    ap.add_argument("--repeat", type=int, default=30, help="timed runs per measurement (default 30)")
    ap.add_argument("--level", type=int, default=3, help="predictive coder level (default 3)")
    args = ap.parse_args()
    repeat = max(int(args.repeat), 20)

    pts = np.fromfile(args.scan, dtype=np.float32).reshape(-1, 4)[:, :3].copy()
    sensor = get_sensor("kitti-hdl64")
    img, pw, pmin, pc = _timed(lambda: project(pts, sensor), repeat)
    r = img.range
    q = np.where(r > 0, np.rint(r / args.step) + 1, 0).astype(np.int32)
    valid = int((q > 0).sum())
    print(f"scan {args.scan}: {len(pts)} points -> {q.shape[0]}x{q.shape[1]} image, {valid} valid pixels, "
          f"step {args.step:g} m, max q {int(q.max())}")
    print(f"projection (reccodec.projection.project): median {pw:.2f} ms, min {pmin:.2f} ms, cpu {pc:.2f} ms "
          f"({repeat} runs)")
    print("single-threaded; times in ms: median wall / min wall / median thread-CPU")
    print(f"{'coder':<22} {'bytes':>8} {'enc med':>7} {'min':>7} {'cpu':>7}   {'dec med':>7} {'min':>7} {'cpu':>7}")

    data, *enc = _timed(lambda: predictive.encode_image(q, level=args.level), repeat)
    out, *dec = _timed(lambda: predictive.decode_image(data, q.shape), repeat)
    assert np.array_equal(out, q), "predictive coder is not lossless"
    _row(f"predictive (level {args.level})", len(data), enc, dec)
    ours = (len(data), enc, dec)

    a = np.diff(q.astype("<u2"), axis=1, prepend=np.zeros((q.shape[0], 1), dtype="<u2"))
    for lvl in (3, 19):
        cz = zstandard.ZstdCompressor(level=lvl)
        zd, *ze = _timed(lambda: cz.compress(a.tobytes()), repeat)
        dz = zstandard.ZstdDecompressor()
        back, *zdec = _timed(
            lambda: np.cumsum(np.frombuffer(dz.decompress(zd), dtype="<u2").reshape(q.shape), axis=1, dtype=np.uint16),
            repeat,
        )
        assert np.array_equal(back.astype(np.int32), q)
        _row(f"column-delta+zstd-{lvl}", len(zd), ze, zdec)

    try:
        import imagecodecs
    except ImportError:
        print("PNG-16 and JPEG-XL skipped: imagecodecs is not installed")
        return
    img16 = q.astype(np.uint16)
    if getattr(getattr(imagecodecs, "PNG", None), "available", True):
        pd, *pe = _timed(lambda: imagecodecs.png_encode(img16, level=9), repeat)
        back, *pdd = _timed(lambda: imagecodecs.png_decode(pd), repeat)
        assert np.array_equal(back, img16)
        _row("PNG-16 (level 9)", len(pd), pe, pdd)
    else:
        print("PNG-16 skipped: imagecodecs built without PNG")
    if getattr(getattr(imagecodecs, "JPEGXL", None), "available", True):
        jrep = max(repeat // 2, 10)
        jd, *je = _timed(lambda: imagecodecs.jpegxl_encode(img16, lossless=True, effort=7, numthreads=1), jrep)
        back, *jdd = _timed(lambda: imagecodecs.jpegxl_decode(jd, numthreads=1), jrep)
        assert np.array_equal(back, img16)
        _row("JPEG-XL (lossless e7)", len(jd), je, jdd, "numthreads=1")
        n, enc, dec = ours
        print(f"predictive vs JPEG-XL: {100.0 * (n / len(jd) - 1):+.1f} % bytes; "
              f"encode {je[0] / enc[0]:.1f}x faster (cpu {je[2] / enc[2]:.1f}x), "
              f"decode {jdd[0] / dec[0]:.1f}x faster (cpu {jdd[2] / dec[2]:.1f}x)")
    else:
        print("JPEG-XL skipped: imagecodecs built without JPEGXL")


if __name__ == "__main__":
    main()

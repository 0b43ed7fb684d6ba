"""Time each metric of :mod:`reccodec.eval.metrics` on one real KITTI scan pair, single-threaded.

    python benchmarks/bench_metrics.py [--scan fixtures/kitti00_000000.bin] [--noise 0.02]

The pair is the scan and a copy with Gaussian noise (σ = ``--noise`` m), or with
``--subset N`` a random N-point subset of it.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from reccodec.eval import metrics  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _time(fn, *args, **kw):
    t = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scan", default=str(ROOT / "fixtures" / "kitti00_000000.bin"))
    ap.add_argument("--noise", type=float, default=0.02)
    ap.add_argument("--subset", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()

    ref = np.fromfile(args.scan, dtype=np.float32).reshape(-1, 4)[:, :3]
    rng = np.random.default_rng(0)
    if args.subset:
        test = ref[np.sort(rng.choice(len(ref), size=min(args.subset, len(ref)), replace=False))]
    else:
        test = (ref + rng.normal(0.0, args.noise, ref.shape)).astype(np.float32)
    print(f"reference {len(ref)} points, test {len(test)} points")

    rows = [
        ("nn_distances", metrics.nn_distances, ()),
        ("correspondence", metrics.correspondence, ()),
        ("chamfer", metrics.chamfer, ()),
        ("d1_psnr", metrics.d1_psnr, ()),
        ("hausdorff", metrics.hausdorff, ()),
        ("pointssim", metrics.pointssim, ()),
    ]
    for name, fn, extra in rows:
        out, dt = _time(fn, ref, test, *extra)
        if isinstance(out, np.ndarray):
            out = f"array{out.shape}"
        elif isinstance(out, dict):
            out = {k: round(v, 4) for k, v in out.items()}
        else:
            out = round(out, 4)
        print(f"{name:16s} {dt:7.3f} s   {out}")
    best = np.inf
    for _ in range(max(1, args.repeat)):
        res, dt = _time(metrics.evaluate, ref, test)
        best = min(best, dt)
    print(f"{'evaluate (total)':16s} {best:7.3f} s")
    for key, v in res.items():
        print(f"  {key:18s} {v}")


if __name__ == "__main__":
    main()

"""Benchmark the levels of the ``points`` coding core on the arrays the points payload gives it.

    python benchmarks/bench_core_levels.py [SCAN.bin ...] [--repeat 5] [--levels 1,5,9] [--save FILE.npz]

Each scan (float32 x, y, z, reflectance, as KITTI's velodyne files; default KITTI 00 frame 0) goes
through ``reccodec.compress(..., codec="points")`` once with ``core.encode`` wrapped, which gives
the ring arrays (columns, ranges, offsets, intensities) in coding order; the payload's calls are
joined into one. Then, per level: the coded bytes (all five streams), the geometry-only bytes, the
intensity bits per point (the difference over all intensity values), and the encode and decode
thread-CPU times of the compiled core (minimum of ``--repeat`` runs), with the size against
level 5.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import reccodec
from reccodec.codecs.points import core

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT.parent / "shared" / "data" / "kitti" / "sequences" / "00" / "velodyne" / "000000.bin"


def ring_arrays(scan: np.ndarray) -> tuple:
    """(counts, dtyp, treset, c, R, X, Y, K, Krest) the points payload codes for ``scan``."""
    got = []
    real = core.encode

    def capture(counts, dtyp, treset, *arrays, **kw):
        got.append((np.array(counts), dtyp, treset) + tuple(None if a is None else np.array(a) for a in arrays))
        return real(counts, dtyp, treset, *arrays, **kw)

    core.encode = capture
    try:
        reccodec.compress(scan, codec="points")
    finally:
        core.encode = real
    if not got:
        raise SystemExit("the points codec did not use the ring core for this scan")
    cat = [np.concatenate([g[k] for g in got]) for k in (0, 3, 4, 5, 6)]
    K = np.concatenate([g[7] for g in got]) if got[0][7] is not None else None
    Kr = np.concatenate([g[8] for g in got if g[8] is not None] or [np.zeros(0, np.int64)]) if K is not None else None
    return (cat[0], int(got[0][1]), int(got[0][2]), *cat[1:], K, Kr)


def best(fn, repeat: int) -> tuple[float, object]:
    out, t = None, float("inf")
    for _ in range(repeat):
        t0 = time.thread_time()
        out = fn()
        t = min(t, time.thread_time() - t0)
    return t * 1e3, out


def bench(args: tuple, levels, repeat: int) -> list[dict]:
    counts, dtyp, treset, c, R, X, Y, K, Kr = args
    nk = 0 if K is None else len(K) + len(Kr)
    rows = []
    for lv in levels:
        enc_ms, blob = best(lambda: core.encode(*args, level=lv), repeat)
        dec_ms, out = best(lambda: core.decode(blob, counts, dtyp, treset, K is not None,
                                               0 if Kr is None else len(Kr), level=lv), repeat)
        for got, want in zip(out, args[3:]):
            assert (got is None and want is None) or np.array_equal(got, want), f"level {lv} does not round-trip"
        geo = len(core.encode(counts, dtyp, treset, c, R, X, Y, level=lv))
        rows.append(dict(level=lv, bytes=len(blob), geo=geo, ibpp=(len(blob) - geo) * 8 / nk if nk else 0.0,
                         enc=enc_ms, dec=dec_ms))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scans", nargs="*", type=Path, help=f"float32 x y z i scans (default {DEFAULT})")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--levels", default=",".join(map(str, core.LEVELS)))
    ap.add_argument("--save", type=Path, help="also save the first scan's ring arrays here (npz)")
    a = ap.parse_args(argv)
    levels = [int(v) for v in a.levels.split(",")]
    if not core.compiled():
        raise SystemExit("the compiled core is not built: these timings would be the pure-Python reference")
    for k, path in enumerate(a.scans or [DEFAULT]):
        scan = np.fromfile(path, np.float32).reshape(-1, 4)
        args = ring_arrays(scan)
        if a.save and k == 0:
            names = ("counts", "dtyp", "treset", "c", "R", "X", "Y", "K", "Kr")
            np.savez(a.save, **{n: v for n, v in zip(names, args) if v is not None})
        n = len(args[3])
        rows = bench(args, levels, a.repeat)
        ref = next((r["bytes"] for r in rows if r["level"] == core.DEFAULT_LEVEL), None)
        print(f"{path.name}: {len(scan)} points, {n} ring coded, {len(args[0])} rings")
        print(f"{'level':>5} {'bytes':>9} {'vs 5':>6} {'geometry':>9} {'I bits/pt':>9} {'enc ms':>8} {'dec ms':>8}")
        for r in rows:
            rel = f"{r['bytes'] / ref:6.3f}" if ref else "     -"
            print(f"{r['level']:>5} {r['bytes']:>9} {rel} {r['geo']:>9} {r['ibpp']:>9.3f} "
                  f"{r['enc']:>8.2f} {r['dec']:>8.2f}")


if __name__ == "__main__":
    main()

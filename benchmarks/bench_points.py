"""Benchmark the ``points`` codec against Draco at the matched measured max error, on real KITTI scans.

    python benchmarks/bench_points.py [--data DIR] [--limit 60] [--repeat 3] [--no-draco]

For every scan (float32 x, y, z, reflectance) and every bound e (2 mm, 5 mm, 1 cm, 2 cm):

- ``points`` geometry only and with lossless intensity: payload bytes, bits per point, D1 PSNR
  (MPEG pc_error point-to-point, peak 59.70), the measured max error both ways, the share of
  points coded ring by ring, single-threaded encode and decode times;
- Draco at the matched measured max error: the smallest quantization bits (level 7) whose max
  nearest-neighbour error over the points, both ways, is <= e; its intensity anchor is zstd-19
  of the intensity beside it (the smaller of the float32 bytes and the integer grid values);
- raw float32 xyz (+ intensity) with zstd-19.

Times are the minimum thread-CPU time of ``--repeat`` runs per scan (BLAS/OpenMP pinned to one
thread), then the median over scans; Draco is timed in the same process, which keeps freed
memory as the ``reccodec`` command does. The closing block prints the targets with the measured
figures, and the published G-PCC and RENO anchors.

``--cli N`` also times whole commands on N scans against one: ``reccodec compress --codec points``
(which embeds the latent descriptor on KITTI) and the same loop over DracoPy (read, encode at the
matched bits, write; intensity written raw beside it), each as one single-threaded process; the
marginal wall time per scan is (t_N − t_1)/(N − 1).
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import zstandard  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from reccodec.cloud import Cloud  # noqa: E402
from reccodec.codecs.points import PointsCodec, core  # noqa: E402
from reccodec.runtime import keep_freed_memory  # noqa: E402
from reccodec.eval.metrics import KITTI_PEAK  # noqa: E402
from reccodec.sensor import get_sensor  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = Path("/work/shared/data/kitti/sequences/00/velodyne")
ERRORS = (0.002, 0.005, 0.01, 0.02)
D1_SWEEP = (0.012, 0.014, 0.0145, 0.015, 0.016, 0.018)  # extra bounds for the geometry-at-D1 target
DRACO_BITS = range(9, 21)
# Published means on KITTI (RENO's per-frame CSVs; G-PCC v23 octree, angular off): (G-PCC bpp, D1, RENO bpp)
PUBLISHED = [("16-bit", 14.71, 93.8, 12.67), ("15-bit", 11.74, 88.1, None), ("14-bit", 8.73, 82.2, 7.31),
             ("12-bit", 3.38, 70.2, None), ("10-bit", 0.76, 58.1, 0.68)]


def cpu_min(fn, repeat):
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.thread_time()
        out = fn()
        best = min(best, time.thread_time() - t0)
    return out, 1e3 * best


def nn_both(a, b):
    """(max error a->b, max b->a, mse a->b, mse b->a)."""
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(da.max()), float(db.max()), float(np.mean(da * da)), float(np.mean(db * db))


def d1(mse_ab, mse_ba):
    m = max(mse_ab, mse_ba)
    return float("inf") if m == 0 else 10 * np.log10(3 * KITTI_PEAK**2 / m)


def intensity_anchor(inten: np.ndarray) -> int:
    z = zstandard.ZstdCompressor(level=19)
    best = len(z.compress(inten.astype("<f4").tobytes()))
    for scale in (1.0, 0.01, 1 / 255):
        k = np.round(inten.astype(np.float64) / scale)
        if np.array_equal((k * scale).astype(np.float32), inten.astype(np.float32)) and k.min() >= 0:
            dt = "<u1" if k.max() < 256 else "<u2"
            best = min(best, len(z.compress(k.astype(dt).tobytes())))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA), help="directory of KITTI .bin scans")
    ap.add_argument("--limit", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per scan (minimum kept)")
    ap.add_argument("--no-draco", action="store_true")
    ap.add_argument("--cli", type=int, default=0, metavar="N", help="also time whole commands on N scans")
    ap.add_argument("--breakdown", action="store_true", help="only print where the bits go at e=1cm, then stop")
    args = ap.parse_args()
    if args.breakdown:
        return breakdown(sorted(Path(args.data).glob("*.bin"))[: args.limit])
    keep_freed_memory()
    files = sorted(Path(args.data).glob("*.bin"))[: args.limit]
    if not files:
        sys.exit(f"no .bin scans in {args.data}")
    draco = None
    if not args.no_draco:
        try:
            import DracoPy as draco
        except ImportError:
            print("DracoPy missing: Draco rows skipped")
    sensor = get_sensor("kitti-hdl64")
    rows: dict = {}

    def add(key, **kv):
        d = rows.setdefault(key, {})
        for k, v in kv.items():
            d.setdefault(k, []).append(v)

    for fi, f in enumerate(files):
        a = np.fromfile(f, np.float32).reshape(-1, 4)
        xyz, inten = np.ascontiguousarray(a[:, :3]), np.ascontiguousarray(a[:, 3])
        n = len(xyz)
        x64 = xyz.astype(np.float64)
        for e in ERRORS + D1_SWEEP:
            for with_i in (False, True):
                if with_i and e in D1_SWEEP:
                    continue
                codec = PointsCodec(max_error=e, no_intensity=not with_i)
                cloud = Cloud(xyz, inten, {}, sensor)
                (params, payload), t_enc = cpu_min(lambda: codec.encode(cloud), args.repeat)
                back, t_dec = cpu_min(lambda: codec.decode(params, payload, sensor), args.repeat)
                assert len(back) == n
                mab, mba, sab, sba = nn_both(x64, back.xyz.astype(np.float64))
                assert max(mab, mba) <= e, (f, e, mab, mba)
                if with_i:
                    assert np.array_equal(np.sort(back.intensity), np.sort(inten))
                add(("points", e, with_i), bytes=len(payload), bpp=8 * len(payload) / n, d1=d1(sab, sba),
                    maxerr=max(mab, mba), enc=t_enc, dec=t_dec, ring=params["ring_coded"] / n)
        ia = intensity_anchor(inten)
        z19 = zstandard.ZstdCompressor(level=19)
        add(("raw-zstd",), geo=len(z19.compress(xyz.tobytes())), full=len(z19.compress(a.tobytes())))
        if draco is not None:
            sweep = {}
            for b in DRACO_BITS:
                blob = bytes(draco.encode(xyz, quantization_bits=b, compression_level=7))
                pts = np.asarray(draco.decode(blob).points, dtype=np.float64).reshape(-1, 3)
                mab, mba, sab, sba = nn_both(x64, pts)
                sweep[b] = (len(blob), max(mab, mba), d1(sab, sba))
            for e in ERRORS:
                ok = [b for b in DRACO_BITS if sweep[b][1] <= e]
                if not ok:
                    continue
                b = ok[0]
                _, t_enc = cpu_min(lambda: draco.encode(xyz, quantization_bits=b, compression_level=7), args.repeat)
                blob = bytes(draco.encode(xyz, quantization_bits=b, compression_level=7))
                _, t_dec = cpu_min(lambda: draco.decode(blob), args.repeat)
                add(("draco", e), bits=b, bytes=sweep[b][0], bpp=8 * sweep[b][0] / n, d1=sweep[b][2],
                    maxerr=sweep[b][1], intensity=ia, enc=t_enc, dec=t_dec)
        add(("n",), n=n)
        print(f"[{fi + 1}/{len(files)}] {f.name}: {n} points", file=sys.stderr, flush=True)

    N = np.mean(rows[("n",)]["n"])
    mean = lambda key, k: float(np.mean(rows[key][k]))  # noqa: E731
    med = lambda key, k: float(np.median(rows[key][k]))  # noqa: E731
    print(f"\n{len(files)} KITTI scans from {args.data}, mean {N:.0f} points; one thread; "
          f"times: median over scans of the per-scan min thread-CPU ms; compiled core: {core.compiled()}")
    print(f"{'codec':<30} {'bytes':>9} {'bpp':>6} {'D1 dB':>6} {'max err':>8} {'enc ms':>7} {'dec ms':>7}  note")
    for e in ERRORS:
        for with_i in (False, True):
            k = ("points", e, with_i)
            lab = f"points e={e * 1000:g}mm " + ("geom+intensity" if with_i else "geometry")
            print(f"{lab:<30} {mean(k, 'bytes'):>9.0f} {mean(k, 'bpp'):>6.2f} {mean(k, 'd1'):>6.1f} "
                  f"{max(rows[k]['maxerr']) * 1000:>6.2f}mm {med(k, 'enc'):>7.1f} {med(k, 'dec'):>7.1f}  "
                  f"ring-coded {100 * min(rows[k]['ring']):.2f}% (min)")
        if ("draco", e) in rows:
            k = ("draco", e)
            bits = sorted(set(rows[k]["bits"]))
            print(f"{'draco matched e=' + format(e * 1000, 'g') + 'mm':<30} {mean(k, 'bytes'):>9.0f} {mean(k, 'bpp'):>6.2f} "
                  f"{mean(k, 'd1'):>6.1f} {max(rows[k]['maxerr']) * 1000:>6.2f}mm {med(k, 'enc'):>7.1f} "
                  f"{med(k, 'dec'):>7.1f}  q{'/'.join(map(str, bits))}, + intensity zstd-19 {mean(k, 'intensity'):.0f} B")
    for e in D1_SWEEP:
        k = ("points", e, False)
        print(f"{'points e=' + format(e * 1000, 'g') + 'mm geometry':<30} {mean(k, 'bytes'):>9.0f} {mean(k, 'bpp'):>6.2f} "
              f"{mean(k, 'd1'):>6.1f} {max(rows[k]['maxerr']) * 1000:>6.2f}mm {med(k, 'enc'):>7.1f} {med(k, 'dec'):>7.1f}")
    rz = ("raw-zstd",)
    print(f"{'raw float32 xyz + zstd-19':<30} {mean(rz, 'geo'):>9.0f} {8 * mean(rz, 'geo') / N:>6.2f}    inf  lossless")
    print(f"{'raw xyz+intensity + zstd-19':<30} {mean(rz, 'full'):>9.0f} {8 * mean(rz, 'full') / N:>6.2f}    inf  lossless")
    print("published (KITTI, D1 peak 59.70): " + "; ".join(
        f"{q}: G-PCC {g} bpp @ {dd} dB" + (f", RENO {r} bpp" if r else "") for q, g, dd, r in PUBLISHED))

    print("\ntargets")
    k1 = ("points", 0.01, True)
    if ("draco", 0.01) in rows:
        kd = ("draco", 0.01)
        ratio = np.mean(np.array(rows[k1]["bytes"]) / (np.array(rows[kd]["bytes"]) + np.array(rows[kd]["intensity"])))
        print(f"  bytes, geometry + lossless intensity at e=1cm vs Draco matched + zstd-19 intensity: "
              f"{ratio:.3f}x (target <= 0.5) {'PASS' if ratio <= 0.5 else 'MISS'}")
        budget = 0.5 * (np.array(rows[kd]["bytes"]) + np.array(rows[kd]["intensity"]))
        inten = np.array(rows[k1]["bytes"]) - np.array(rows[("points", 0.01, False)]["bytes"])
        print(f"    the target leaves {np.mean(8 * (budget - inten)) / N:.2f} bpp for geometry beside this intensity "
              f"({np.mean(8 * inten) / N:.2f} bpp; geometry now {mean(('points', 0.01, False), 'bpp'):.2f} bpp)")
        sp = med(kd, "enc") / med(k1, "enc")
        print(f"  encode speed vs Draco matched (same run): {sp:.2f}x (target >= 3) {'PASS' if sp >= 3 else 'MISS'}")
    geo = [(mean(("points", e, False), "bpp"), mean(("points", e, False), "d1"), e) for e in ERRORS + D1_SWEEP]
    ok = [g for g in geo if g[1] >= 82.2]
    if ok:
        bpp, dd, e = min(ok)
        print(f"  geometry alone at D1 >= 82.2 dB: {bpp:.2f} bpp at {dd:.1f} dB (e={e * 1000:g} mm) "
              f"(target <= 5.5; G-PCC 8.73, RENO 7.31) {'PASS' if bpp <= 5.5 else 'MISS'}")
    te, td = med(k1, "enc"), med(k1, "dec")
    print(f"  encode {te:.1f} ms, decode {td:.1f} ms per scan at e=1cm with intensity (targets <= 20 ms each) "
          f"{'PASS' if te <= 20 else 'MISS'}/{'PASS' if td <= 20 else 'MISS'}")
    rc = min(rows[k1]["ring"])
    print(f"  ring-coded share: min {100 * rc:.2f}% over scans (target >= 99%) {'PASS' if rc >= 0.99 else 'MISS'}")
    if args.cli and draco is not None and ("draco", 0.01) in rows:
        bits = int(np.median(rows[("draco", 0.01)]["bits"]))
        ours, theirs = cli_marginal(files[: args.cli], bits, ["--codec", "points"])
        print(f"  whole compress command, marginal wall time per scan over {min(args.cli, len(files))} scans: "
              f"reccodec --codec points (with latent) {ours:.1f} ms, DracoPy q{bits} {theirs:.1f} ms: "
              f"{theirs / ours:.2f}x (target >= 3) {'PASS' if theirs / ours >= 3 else 'MISS'}")
        ours, theirs = cli_marginal(files[: args.cli], 11, [])
        print(f"  the same for the default codec (auto: recnet on KITTI, with latent and place code) {ours:.1f} ms, "
              f"DracoPy q11 {theirs:.1f} ms: {theirs / ours:.2f}x (target >= 3) {'PASS' if theirs / ours >= 3 else 'MISS'}")


def _ring_streams(xyz, inten, e):
    """The ring arrays the payload encoder hands to the coding core."""
    got, real = {}, core.encode

    def capture(*a, **kw):
        got["a"] = a
        return real(*a, **kw)

    core.encode = capture
    try:
        from reccodec.codecs.points import payload

        payload.encode(xyz, inten, e, None)
    finally:
        core.encode = real
    return got["a"]


def _adaptive_bits(sym, ctx, alphabet):
    """Bits per symbol of an adaptive frequency count per context (additive 1/2 prior)."""
    counts: dict = {}
    bits = 0.0
    for s_, c_ in zip(sym.tolist(), ctx.tolist()):
        t = counts.setdefault(c_, [np.zeros(alphabet), 0.0])
        bits -= np.log2((t[0][s_] + 0.5) / (t[1] + 0.5 * alphabet))
        t[0][s_] += 1
        t[1] += 1
    return bits / max(len(sym), 1)


def _fitted_bits(sym, ctx):
    """Empirical conditional entropy H(sym | ctx) in bits per symbol, the counts taken from the data itself."""
    _, joint = np.unique(np.stack([ctx, sym]), axis=1, return_counts=True)
    _, marg = np.unique(ctx, return_counts=True)
    return float((np.sum(marg * np.log2(marg)) - np.sum(joint * np.log2(joint))) / max(len(sym), 1))


def breakdown(files):
    """Where the bits go at e = 1 cm: geometry by component (each measured as the stream's size
    minus its size with that component zeroed) and intensity against simple adaptive models."""
    rows = []
    for f in files:
        a = np.fromfile(f, np.float32).reshape(-1, 4)
        counts, dtyp, treset, c, R, X, Y, K, Kr = _ring_streams(np.ascontiguousarray(a[:, :3]), a[:, 3].copy(), 0.01)
        n = len(c)
        size = lambda *v: 8 * len(core.encode(counts, dtyp, treset, *v)) / n  # noqa: E731
        z = np.zeros_like(X)
        geo, no_x, no_y, no_r = size(c, R, X, Y), size(c, R, z, Y), size(c, R, X, z), size(c, np.full_like(R, 100), X, Y)
        full = size(c, R, X, Y, K, Kr[:0] if Kr is not None else None)
        k = np.asarray(K)
        first = np.zeros(n, bool)
        first[(np.cumsum(counts) - counts)[np.asarray(counts) > 0]] = True
        kp = np.where(first, 0, np.roll(k, 1))
        alpha = int(k.max()) + 1
        rows.append((geo, geo - no_r, geo - no_x, geo - no_y, full - geo, _adaptive_bits(k, np.minimum(kp, 255), alpha)
                     if alpha <= 4096 else float("nan"), 8 * intensity_anchor(a[:, 3]) / len(a),
                     _fitted_bits(k, kp)))
        print(f"[{len(rows)}/{len(files)}] {f.name}", file=sys.stderr, flush=True)
    m = np.mean(rows, axis=0)
    print(f"{len(files)} scans, e = 1 cm, ring-coded points, bits per point (means)")
    print(f"  geometry {m[0]:.2f}: range ~{m[1]:.2f}, elevation offset {m[2]:.2f}, azimuth offset {m[3]:.2f}, "
          f"column steps and the rest ~{m[0] - m[1] - m[2] - m[3]:.2f}")
    print(f"  intensity: coded {m[4]:.2f}; adaptive counts in the context of the previous value of the ring "
          f"{m[5]:.2f}; zstd-19 of the values in file order {m[6]:.2f}; the scan's own conditional entropy "
          f"given the previous value (its own table, not sent: the floor of any order-1 model) {m[7]:.2f}")


DRACO_LOOP = """
import sys, numpy as np, DracoPy
bits = int(sys.argv[1])
for f in sys.argv[2:]:
    a = np.fromfile(f, np.float32).reshape(-1, 4)
    open(f + ".drc", "wb").write(bytes(DracoPy.encode(np.ascontiguousarray(a[:, :3]), quantization_bits=bits, compression_level=7)))
    np.save(f + ".i.npy", a[:, 3])
"""


def cli_marginal(files, bits, opts):
    """Marginal wall ms per scan of one ``reccodec compress OPTS`` process and one DracoPy loop."""
    import shutil
    import subprocess
    import tempfile

    def wall(cmd):
        best = float("inf")
        for _ in range(2):
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            best = min(best, time.perf_counter() - t0)
        return best

    with tempfile.TemporaryDirectory() as d:
        paths = []
        for f in files:
            paths.append(str(Path(d) / f.name))
            shutil.copy(f, paths[-1])
        exe = shutil.which("reccodec") or "reccodec"
        ours = [wall([exe, "compress", "-q", "-f", *opts, *ps]) for ps in (paths[:1], paths)]
        theirs = [wall([sys.executable, "-c", DRACO_LOOP, str(bits), *ps]) for ps in (paths[:1], paths)]
    k = max(len(paths) - 1, 1)
    return 1e3 * (ours[1] - ours[0]) / k, 1e3 * (theirs[1] - theirs[0]) / k


if __name__ == "__main__":
    main()

"""Bit-exact coding of point clouds (reccodec.codecs.points.lossless) against zstd and Cloudini.

    python benchmarks/bench_lossless.py [--limit 5] [--repeat 3] [--kitti GLOB] [--sim DIR] [--no-sim]

Sources, each cloud float32 x, y, z, intensity (16 B a point):
``kitti`` (the real KITTI 00 scans, ../shared/data/kitti/sequences/00/velodyne/*.bin, in the
sensor's order), ``sim os1-64`` (``reccodec sim --scans 2 --seed 7 --sensor os1-64``, written into
a temporary folder unless ``--sim`` names one), ``kitti shuffled`` (the first KITTI scan's points
in a random order) and ``random`` (as many points of random float32 bits, NaNs and all).

Codecs: ``lossless`` (xyz as the N x 3 cloud, intensity as a field), zstd levels 19 and 3 of the
raw file bytes, and Cloudini lossless (``pureini``, EncodingOptions.LOSSLESS with its zstd stage),
when installed. Per codec and source: mean bytes, their ratio to zstd-19's, and encode and decode
ms (per cloud the minimum thread-CPU time of ``--repeat`` runs, codecs interleaved round by round,
then the median over clouds); wall ms beside them. Every decode is checked bit for bit.
"""

from __future__ import annotations

import argparse
import glob
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zstandard

from reccodec.codecs.points import lossless

ROOT = Path(__file__).resolve().parents[1]
KITTI = str(ROOT.parent / "shared/data/kitti/sequences/00/velodyne/*.bin")


def codecs():
    """name -> (encode(raw bytes) -> blob, decode(blob) -> raw bytes)."""
    z19, z3, zd = zstandard.ZstdCompressor(level=19), zstandard.ZstdCompressor(level=3), zstandard.ZstdDecompressor()

    def ll_enc(raw):
        a = np.frombuffer(raw, np.float32).reshape(-1, 4)
        return lossless.encode(np.ascontiguousarray(a[:, :3]), {"intensity": np.ascontiguousarray(a[:, 3])})

    def ll_dec(blob):
        xyz, f = lossless.decode(blob)
        return np.column_stack([xyz, f["intensity"]]).astype(np.float32).tobytes()

    out = {"lossless": (ll_enc, ll_dec), "zstd-19": (z19.compress, zd.decompress),
           "zstd-3": (z3.compress, zd.decompress)}
    try:
        import pureini
    except ImportError:
        print("pureini (Cloudini) is not installed: pip install '.[bench]'", file=sys.stderr)
        return out
    dec = pureini.PointcloudDecoder()
    encs = {}

    def ci_enc(raw):
        n = len(raw) // 16
        if n not in encs:
            F = pureini.FieldType.FLOAT32
            fields = [pureini.PointField(name, 4 * k, F, None) for k, name in enumerate(("x", "y", "z", "intensity"))]
            info = pureini.EncodingInfo(fields, width=n, height=1, point_step=16,
                                        encoding_opt=pureini.EncodingOptions.LOSSLESS,
                                        compression_opt=pureini.CompressionOption.ZSTD)
            encs.clear()
            encs[n] = pureini.PointcloudEncoder(info)
        return encs[n].encode(raw)

    out["Cloudini lossless"] = (ci_enc, lambda blob: dec.decode(blob)[0])
    return out


def timed(fn, arg):
    t, w = time.thread_time(), time.perf_counter()
    r = fn(arg)
    return r, time.thread_time() - t, time.perf_counter() - w


def measure(clouds: list[bytes], cods: dict, repeat: int) -> dict:
    rows = {name: {"bytes": [], "enc": [], "dec": [], "wenc": [], "wdec": []} for name in cods}
    for raw in clouds:
        best = {name: [np.inf] * 4 for name in cods}
        blobs = {}
        for _ in range(repeat):
            for name, (enc, dec) in cods.items():
                blob, te, we = timed(enc, raw)
                back, td, wd = timed(dec, blob)
                blobs[name] = (blob, back)
                best[name] = [min(a, b) for a, b in zip(best[name], (te, td, we, wd))]
        for name, (blob, back) in blobs.items():
            if bytes(back) != raw:
                raise AssertionError(f"{name} did not give the cloud back bit for bit")
            r = rows[name]
            r["bytes"].append(len(blob))
            for key, v in zip(("enc", "dec", "wenc", "wdec"), best[name]):
                r[key].append(v * 1e3)
    return rows


def report(title: str, clouds: list[bytes], rows: dict):
    print(f"\n{title}: {len(clouds)} clouds, {np.mean([len(c) for c in clouds]) / 16:.0f} points, "
          f"{np.mean([len(c) for c in clouds]) / 1e3:.0f} kB raw")
    ref = np.mean(rows["zstd-19"]["bytes"])
    cols = ("bytes", "x zstd-19", "bits/pt", "enc ms", "dec ms", "wall enc", "wall dec")
    print(f"  {'codec':<18} " + " ".join(f"{c:>9}" for c in cols))
    for name, r in rows.items():
        b = np.mean(r["bytes"])
        med = [statistics.median(r[k]) for k in ("enc", "dec", "wenc", "wdec")]
        bits = 8 * b / (np.mean([len(c) for c in clouds]) / 16)
        print(f"  {name:<18} {b:>9.0f} {b / ref:>9.3f} {bits:>9.2f} " + " ".join(f"{v:>9.1f}" for v in med))


def sim_clouds(folder: str | None) -> list[bytes]:
    tmp = None
    if folder is None:
        tmp = tempfile.TemporaryDirectory()
        folder = tmp.name
        subprocess.run(["reccodec", "sim", "--out", folder, "--scans", "2", "--seed", "7", "--sensor", "os1-64", "-q"],
                       check=True, stdout=subprocess.DEVNULL)
    files = sorted(glob.glob(str(Path(folder) / "sequences/00/velodyne/*.bin")))
    out = [Path(f).read_bytes() for f in files]
    if tmp is not None:
        tmp.cleanup()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--limit", type=int, default=5, help="KITTI scans (default 5)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--kitti", default=KITTI, help="glob of KITTI .bin scans")
    ap.add_argument("--sim", default=None, help="a `reccodec sim` output folder (default: simulate one)")
    ap.add_argument("--no-sim", action="store_true")
    args = ap.parse_args(argv)
    files = sorted(glob.glob(args.kitti))[: args.limit]
    if not files:
        raise SystemExit(f"no KITTI scans at {args.kitti}")
    cods = codecs()
    print(f"lossless compiled core: {lossless.compiled()}; times: min thread-CPU ms of {args.repeat} runs, "
          f"median over clouds; wall beside")
    kitti = [Path(f).read_bytes() for f in files]
    report("kitti", kitti, measure(kitti, cods, args.repeat))
    if not args.no_sim:
        sim = sim_clouds(args.sim)
        report("sim os1-64", sim, measure(sim, cods, args.repeat))
    rng = np.random.default_rng(0)
    a = np.frombuffer(kitti[0], np.float32).reshape(-1, 4)
    shuffled = [a[rng.permutation(len(a))].tobytes()]
    report("kitti shuffled", shuffled, measure(shuffled, cods, args.repeat))
    rand = [rng.integers(0, 1 << 32, size=4 * len(a), dtype=np.uint64).astype(np.uint32).tobytes()]
    report("random float32 bits", rand, measure(rand, cods, 1))


if __name__ == "__main__":
    main()

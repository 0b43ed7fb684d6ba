"""ROS bag throughput: MB/s read from an MCAP, parse only and with compression, and a round trip.

    python benchmarks/bench_bags.py [--data SEQ_DIR] [--messages 60] [--threads 1,2] [--codec range]

Builds an MCAP of PointCloud2 messages (x, y, z, intensity FLOAT32, padding, t UINT32;
point_step 24) from real KITTI scans (``--data``, default the held-out KITTI 00 scans in
``../shared/data/kitti`` or the fixture scans; KITTI has no ring field). Then, in this process:

* ``read``: the bag's raw messages only (rosbags MCAP reader), the I/O ceiling;
* ``parse``: read + deserialise + vectorised PointCloud2 parse to arrays;
* ``compress -T n``: bag -> archive through the batch engine (parse in the workers);
* ``files -T 1``: the same scans as KITTI ``.bin`` files -> archive, the baseline;
* ``round trip``: archive -> MCAP, then stamps compared exactly and points against the bound.

MB/s counts the bag's message bytes. The machine may be shared: compare rows within one run.
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def kitti_scans(data: str | None) -> list[Path]:
    cands = [Path(data)] if data else [ROOT.parent / "shared" / "data" / "kitti" / "sequences" / "00"]
    for c in cands:
        v = c / "velodyne" if (c / "velodyne").is_dir() else c
        found = sorted(v.glob("*.bin"))
        if found:
            return found
    return sorted((ROOT / "fixtures").glob("kitti00_*.bin"))


def build_bag(scans: list[Path], n: int, out: Path, t0: int) -> tuple[int, int]:
    from bagdata import make_msg, write_bag
    from reccodec.formats.bag import PC2_TYPE

    msgs, points = [], 0
    for i in range(n):
        a = np.fromfile(scans[i % len(scans)], dtype=np.float32).reshape(-1, 4)
        cols = {"x": a[:, 0], "y": a[:, 1], "z": a[:, 2], "intensity": a[:, 3],
                "t": np.linspace(0, 1e8, len(a)).astype(np.uint32)}
        layout = [("x", 0), ("y", 4), ("z", 8), ("intensity", 12), ("t", 20)]  # 4 padding bytes before t
        stamp = t0 + i * 100_000_000 + 12_345
        msgs.append((stamp + 1_000, make_msg(cols, stamp=stamp, frame_id="velodyne", layout=layout, point_step=24), PC2_TYPE))
        points += len(a)
    write_bag(out, {"/velodyne_points": msgs})
    return points, len(msgs)


def peak_rss_kb(cli_args: list[str]) -> int:
    """VmHWM of a fresh process running ``reccodec CLI_ARGS``."""
    import subprocess

    # VmHWM of the new image: ru_maxrss would report this (large) process's peak, inherited through exec
    code = ("import atexit, sys\n"
            "def hwm():\n"
            "    for line in open('/proc/self/status'):\n"
            "        if line.startswith('VmHWM:'):\n"
            "            print(int(line.split()[1]), file=sys.stderr)\n"
            "atexit.register(hwm)\n"
            "from reccodec.cli import main\n"
            f"sys.argv = ['reccodec'] + {cli_args!r}\n"
            "main()\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(res.stderr)
    return int(res.stderr.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=None)
    ap.add_argument("--messages", type=int, default=60)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--codec", default="range")
    ap.add_argument("--sensor", default="hdl64")
    args = ap.parse_args()

    from reccodec import batch
    from reccodec.batch.bags import bag_items
    from reccodec.formats.bag import BagReader, decode_message

    scans = kitti_scans(args.data)
    t0 = 1_317_000_000_000_000_000
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        bag = d / "drive.mcap"
        npts, nmsg = build_bag(scans, args.messages, bag, t0)
        size = os.path.getsize(bag)
        print(f"bag: {nmsg} PointCloud2 messages, {npts:,} points, {size / 1e6:.1f} MB "
              f"({len(set(scans[: args.messages]))} distinct KITTI scans, point_step 24)")
        rows = []

        t = time.perf_counter()
        raw = 0
        with BagReader(str(bag)) as r:
            for m in r.messages():
                raw += len(m.raw)
        rows.append(("read (raw messages)", time.perf_counter() - t))

        t = time.perf_counter()
        with BagReader(str(bag)) as r:
            got = sum(len(decode_message(m)) for m in r.messages())
        rows.append(("parse (to arrays)", time.perf_counter() - t))
        assert got == npts

        cfg_kw = dict(codec=args.codec, sensor=args.sensor, latent=False)
        threads = [int(x) for x in args.threads.split(",")]
        first_T = threads[0]
        for T in threads:
            out = d / f"bag_T{T}.rec"
            _, items = bag_items(str(bag))
            t = time.perf_counter()
            batch.create_archive(items, str(out), batch.EncodeConfig(**cfg_kw), threads=T, total=nmsg)
            rows.append((f"compress -T {T} ({args.codec})", time.perf_counter() - t))

        # baseline: the same scans from .bin files, same codec, -T 1
        files = d / "bins"
        files.mkdir()
        for i in range(nmsg):
            os.symlink(scans[i % len(scans)], files / f"{i:06d}.bin")
        items, meta = batch.collect_inputs([str(files)])
        t = time.perf_counter()
        batch.create_archive(items, str(d / "files.rec"), batch.EncodeConfig(**cfg_kw), threads=1, meta=meta)
        rows.append(("files -T 1 (.bin baseline)", time.perf_counter() - t))

        print(f"{'path':<30}{'s':>8}{'MB/s':>9}{'msgs/s':>9}{'x files':>9}")
        base = rows[-1][1]
        for name, s in rows:
            print(f"{name:<30}{s:>8.2f}{raw / 1e6 / s:>9.1f}{nmsg / s:>9.1f}{base / s:>9.2f}")

        # memory: peak RSS of `reccodec compress` (a fresh process) for a third of the bag and all of it
        small = d / "small.mcap"
        build_bag(scans, max(1, nmsg // 3), small, t0)
        for b, n in ((small, max(1, nmsg // 3)), (bag, nmsg)):
            kb = peak_rss_kb(["compress", str(b), "-o", str(d / f"rss_{n}.rec"), "--codec", args.codec,
                              "--sensor", args.sensor, "--no-latent", "-q"])
            print(f"peak RSS, compress {n:>4} messages ({os.path.getsize(b) / 1e6:6.1f} MB bag): {kb / 1024:7.1f} MB")

        # round trip: archive -> MCAP, stamps exact, points against the range codec's bound
        from rosbags.highlevel import AnyReader

        from reccodec.api import decompress
        from reccodec.container import RecFile
        from reccodec.formats.bag import BagWriter

        back = d / "back.mcap"
        t = time.perf_counter()
        with RecFile.open(str(d / f"bag_T{first_T}.rec")) as ar, BagWriter(str(back)) as w:
            for i in range(len(ar)):
                fr = ar.read_frame(i)
                c = decompress(fr)
                m = fr.header["meta"]
                w.add(m["topic"], m["stamp_ns"], m["frame_id"], c.xyz, c.intensity, c.attrs.get("ring"))
        wt = time.perf_counter() - t
        from scipy.spatial import cKDTree

        from reccodec.formats.pointcloud2 import parse_pointcloud2

        stamps, n_in, n_out, fwd, bwd = [], 0, 0, 0.0, 0.0
        with AnyReader([back]) as r:
            for i, (c, _, raw_) in enumerate(r.messages()):
                msg = r.deserialize(raw_, c.msgtype)
                stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
                got = parse_pointcloud2(msg).xyz
                orig = np.fromfile(scans[i % len(scans)], dtype=np.float32).reshape(-1, 4)[:, :3]
                n_in, n_out = n_in + len(orig), n_out + len(got)
                fwd = max(fwd, float(cKDTree(orig).query(got)[0].max()))  # decoded -> nearest source point
                bwd = max(bwd, float(cKDTree(got).query(orig)[0].max()))  # source -> nearest decoded point
        ok = stamps == [t0 + i * 100_000_000 + 12_345 for i in range(nmsg)]
        print(f"round trip: archive -> {back.name} {wt:.2f} s ({os.path.getsize(back) / 1e6:.1f} MB); "
              f"{len(stamps)} messages read back by rosbags; stamps exact: {ok}")
        print(f"round trip points: {n_out:,} of {n_in:,} back ({100 * n_out / n_in:.1f}%); max distance decoded->source "
              f"{1000 * fwd:.1f} mm, source->decoded {1000 * bwd:.1f} mm")


if __name__ == "__main__":
    main()

"""Archive throughput (scans/s, T=1 vs T=2) and peak memory vs frame count.

    python benchmarks/bench_archive.py [--data SEQ_DIR] [--frames 200] [--threads 1,2]
        [--codecs range,range+latent,recnet] [--rss 50,100,200]

Reads KITTI ``.bin`` scans: a sequence directory (``--data``, e.g. from ``reccodec sim``) or,
by default, a temporary KITTI layout whose frames are links to the three fixture scans.
Each run writes one archive with :func:`reccodec.batch.create_archive` (local process pool,
spawned workers, one torch thread each). ``wall`` counts everything, worker start-up included;
``steady`` is the rate after the first 2·T frames. Peak RSS is measured in a fresh process per
frame count (``VmHWM`` of the writer, and the largest ``VmHWM`` among its worker processes).
The machine may be shared: compare rates within one run.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CODECS = {
    "range": ("range", False),
    "range+latent": ("range", True),
    "recnet": ("recnet", False),
}


def make_layout(root: Path, n: int) -> Path:
    scans = sorted((ROOT / "fixtures").glob("kitti00_*.bin"))
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for i in range(n):
        os.symlink(scans[i % len(scans)], seq / "velodyne" / f"{i:06d}.bin")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n)))
    return seq


def _status_kb(pid, key: str) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _descendants(root: int) -> list[int]:
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def run_once(seq: str, n: int, codec: str, latent: bool, threads: int, out: str, sample=None) -> dict:
    from reccodec import batch as archive

    items, meta = archive.collect_inputs([seq])
    items = items[:n]
    cfg = archive.EncodeConfig(codec=codec, sensor="kitti-hdl64", latent=latent)
    stamps = []
    t0 = time.perf_counter()
    res = archive.create_archive(items, out, cfg, threads=threads, meta=meta, force=True,
                                 on_frame=lambda i, e: (stamps.append(time.perf_counter()), sample and sample(i)))
    wall = time.perf_counter() - t0
    k = min(2 * threads, len(stamps) - 2)
    steady = (len(stamps) - 1 - k) / (stamps[-1] - stamps[k]) if len(stamps) > k + 1 else float("nan")
    os.unlink(out)
    if res.failed:
        print(f"  {len(res.failed)} frames failed, e.g. {res.failed[0][1]}", file=sys.stderr)
    return {"frames": res.frames, "wall_s": wall, "wall_rate": res.frames / wall, "steady_rate": steady,
            "bytes_per_frame": res.bytes / res.frames}


def rss_child(seq: str, n: int, threads: int) -> None:
    """Peak RSS of this process (VmHWM: ru_maxrss would include the parent's size at fork)
    and of its largest worker, sampled every 10 frames while the workers live."""
    peak = [0]

    def sample(i):
        if i % 10 == 9:
            peak[0] = max([peak[0]] + [_status_kb(p, "VmHWM") for p in _descendants(os.getpid())])

    with tempfile.TemporaryDirectory() as d:
        r = run_once(seq, n, "range", False, threads, os.path.join(d, "a.rec"), sample)
    print(json.dumps({"frames": r["frames"], "self_kb": _status_kb("self", "VmHWM"), "children_kb": peak[0]}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="a KITTI sequence directory (default: fixture links)")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--codecs", default="range,range+latent,recnet")
    ap.add_argument("--rss", default="50,100,200", help="frame counts for the memory table ('' to skip)")
    ap.add_argument("--rss-child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--rss-threads", type=int, default=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.rss_child is not None:
        return rss_child(a.data, a.rss_child, a.rss_threads)
    threads = [int(t) for t in a.threads.split(",") if t]
    with tempfile.TemporaryDirectory() as tmp:
        need = max([a.frames] + [int(n) for n in a.rss.split(",") if n])
        seq = a.data or str(make_layout(Path(tmp) / "kitti", need))
        print(f"data: {seq}; {a.frames} frames; cores {os.cpu_count()}; load {os.getloadavg()[0]:.1f}")
        print(f"{'codec':<14}{'T':>3}{'wall s':>9}{'wall scans/s':>14}{'steady scans/s':>16}{'bytes/frame':>13}")
        for name in [c for c in a.codecs.split(",") if c]:
            codec, latent = CODECS[name]
            rates = {}
            for t in threads:
                r = run_once(seq, a.frames, codec, latent, t, os.path.join(tmp, "bench.rec"))
                rates[t] = r["steady_rate"]
                print(f"{name:<14}{t:>3}{r['wall_s']:>9.2f}{r['wall_rate']:>14.1f}{r['steady_rate']:>16.1f}"
                      f"{r['bytes_per_frame']:>13.0f}", flush=True)
            if 1 in rates and len(rates) > 1:
                t = max(rates)
                print(f"{'':<14}scaling T={t}/T=1 (steady): {rates[t] / rates[1]:.2f}x")
        counts = [int(n) for n in a.rss.split(",") if n]
        if counts:
            print(f"\npeak RSS, range, T={a.rss_threads}:\n{'frames':>8}{'writer MiB':>12}{'worker MiB':>12}")
            for n in counts:
                p = subprocess.run([sys.executable, __file__, "--data", seq, "--rss-child", str(n),
                                    "--rss-threads", str(a.rss_threads)], capture_output=True, text=True, check=True)
                d = json.loads(p.stdout.strip().splitlines()[-1])
                print(f"{d['frames']:>8}{d['self_kb'] / 1024:>12.1f}{d['children_kb'] / 1024:>12.1f}", flush=True)
        print(f"load at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()

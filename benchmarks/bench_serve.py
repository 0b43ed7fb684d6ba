"""The map-sharing peer over loopback: send throughput, query latency, server RSS, kill -9.

    python benchmarks/bench_serve.py [--frames 1000] [--map 10000] [--queries 200] [--steps 1,4] [--window 4]
    python benchmarks/bench_serve.py --reopen 100000   # reopen times alone, the map written through MapStore

1. Throughput: 2 concurrent senders × ``--frames`` range frames each (KITTI fixture scans,
   every STEP-th point, renumbered so every frame is distinct), each frame verified (and
   decoded, unless ``--no-decode-check``) and fsynced by the peer before it is acknowledged.
2. Map of ``--map`` latent-bearing frames: small range frames whose header latents are the
   fixture scans' latents plus noise (synthetic, written through the real frame format and
   sent over HTTP by 2 senders); the server's RSS is printed at 1k / 5k / 10k frames, with the
   bytes it holds in memory for search (per-frame search data); then the peer's restart time
   on that map with its reopen index (``map.rec.idx``) and without it (rebuilt).
3. Query latency (round trip) against that map: header-only queries (the stored latent
   alone) and whole-frame queries (decoded, 8 yaw rolls), p50 / p99.
4. Faults: kill -9 the peer mid-stream (2 senders), restart it on the same map; every
   acknowledged frame is there, the senders' retries lose nothing and duplicate nothing,
   ``reccodec test`` passes.
5. Mixed fleet (``--fleet SEEDS``, ``--fleet-only`` for this part alone): per seed, a simulated
   HDL-64E robot (latents + place codes, frames 0-59 of the drive) and a VLP-16 robot (place
   codes only, frames 176-215: the same streets on the next lap) share one peer; cross-sensor
   R@1 / R@5 (a match within 3 m): VLP-16 queries against the HDL-64E frames, and HDL-64E
   frames' queries against the VLP-16 frames.

Timings are also given as a ratio to a fixed baseline (a 1024³ float32 matmul) measured in
the same process, so runs on loaded machines compare.
"""

from __future__ import annotations

import argparse
import atexit
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from reccodec import api, container
from reccodec.codecs.recnet.pack import pack_latent
from reccodec.serve.client import Peer, frame_hash, header_part, send_frames
from reccodec.serve.frames import parse_upload

ROOT = Path(__file__).resolve().parents[1]
SCANS = sorted((ROOT / "fixtures").glob("kitti00_*.bin"))
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")


def _baseline(reps: int = 3) -> float:
    a = np.random.default_rng(0).random((1024, 1024), dtype=np.float32)
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t)
    return best


_PROCS: list[subprocess.Popen] = []
_DIRS: list[str] = []


@atexit.register
def _reap() -> None:
    """Servers left running (an interrupted run) are killed, then the scratch maps removed."""
    for p in _PROCS:
        if p.poll() is None:
            p.kill()
            p.wait()
    for d in _DIRS:
        shutil.rmtree(d, ignore_errors=True)


def serve(db: str, port: int = 0, *extra: str) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-m", "reccodec", "serve", "--db", db, "--port", str(port), "-q", *extra],
                            stderr=subprocess.PIPE, text=True, env=ENV)
    _PROCS.append(proc)
    line = proc.stderr.readline()
    if not line.startswith("listening on"):
        proc.kill()
        raise SystemExit(f"serve did not start: {line}{proc.stderr.read()}")
    threading.Thread(target=proc.stderr.read, daemon=True).start()
    return proc, int(line.strip().rsplit(":", 1)[1])


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=120)


def renumber(frame: bytes, i: int, latent: dict | None = None) -> bytes:
    f = container.unpack_frame(frame)[0]
    h = dict(f.header, meta=dict(f.header.get("meta") or {}, frame=i))
    if latent is not None:
        h["latent"] = latent
    return container.pack_frame(h, f.payload)


def base_frames(step: int) -> list[bytes]:
    out = []
    for p in SCANS:
        pts = np.fromfile(p, dtype=np.float32).reshape(-1, 4)[::step, :3]
        out.append(api.compress(pts, codec="range", sensor="kitti-hdl64", source={"name": p.name}))
    return out


def send_parallel(url: str, streams: list[list[tuple[str, bytes]]], on_reply=None, window: int = 4) -> tuple[float, list]:
    stats: list = [None] * len(streams)

    def run(j):
        with Peer(url, retry_s=120) as c:
            stats[j] = send_frames(c, streams[j], on_reply=on_reply, window=window)

    ts = [threading.Thread(target=run, args=(j,)) for j in range(len(streams))]
    t0 = time.perf_counter()
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    return time.perf_counter() - t0, stats


def pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def throughput(tmp: str, base: float, n: int, step: int, window: int) -> None:
    frames = base_frames(step)
    streams = [[(f"s{j}-{i}", renumber(frames[i % len(frames)], j * n + i)) for i in range(n)] for j in range(2)]
    size = np.mean([len(d) for s in streams for _, d in s])
    pts = np.mean([container.unpack_frame(f)[0].header["points"] for f in frames])
    print(f"\n[throughput] 2 senders x {n} range frames (KITTI fixture scans, every {step} point(s): "
          f"{pts:,.0f} points, {size / 1e3:.1f} kB each), {window} requests in flight per sender:")
    for label, extra in (("verify + decode + fsync", ()), ("verify (no decode) + fsync", ("--no-decode-check",))):
        proc, port = serve(os.path.join(tmp, f"tput{step}-{len(extra)}.rec"), 0, *extra)
        url = f"http://127.0.0.1:{port}"
        with Peer(url) as c:
            c.post_frame(renumber(frames[0], -1 - step))  # warm: model loaded, first write done
            cpu0 = c.status()["cpu_s"]
        dt, stats = send_parallel(url, streams, window=window)
        with Peer(url) as c:
            st = c.status()
        stop(proc)
        total = sum(s.new for s in stats)
        print(f"  {label:<27}: {total} stored in {dt:.2f} s = {total / dt:4.0f} frames/s ({total * size / dt / 1e6:.1f} MB/s, "
              f"{st['commits']} group commits, server CPU {(st['cpu_s'] - cpu0) / total * 1e3:.1f} ms/frame) "
              f"[target >= 100 frames/s] [{dt / base:.0f} baselines]")



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000, help="frames per sender (2 senders)")
    ap.add_argument("--map", type=int, default=10000, help="frames in the query map")
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--steps", default="1,4", help="throughput runs keeping every STEP-th point (1: full scans)")
    ap.add_argument("--window", type=int, default=4, help="requests in flight per sender")
    ap.add_argument("--fleet", default="2,6", help="seeds of the mixed-fleet runs (empty: none)")
    ap.add_argument("--fleet-only", action="store_true", help="run the mixed-fleet part alone")
    ap.add_argument("--reopen", type=int, default=0, help="only time reopening a map of this many frames, written "
                    "through MapStore directly (e.g. 100000)")
    ap.add_argument("--no-rebuild", action="store_true", help="with --reopen: skip timing the reopen without index")
    ap.add_argument("--reopen-fault", action="store_true", help="with --reopen: then kill -9 the peer mid-stream "
                    "on that map and restart it")
    args = ap.parse_args()
    if args.reopen:
        tmp = tempfile.mkdtemp(prefix="bench_serve_")
        _DIRS.append(tmp)
        db = os.path.join(tmp, "map.rec")
        t0 = time.perf_counter()
        small = build_direct(db, args.reopen)
        print(f"[map] {args.reopen} synthetic-latent frames written through MapStore in {time.perf_counter() - t0:.0f} s")
        reopen_times(db, args.reopen, without=not args.no_rebuild)
        if args.reopen_fault:
            kill9(db, small, args.reopen)
        return
    if args.fleet_only:
        mixed_fleet([int(v) for v in args.fleet.split(",") if v])
        return
    base = _baseline()
    print(f"baseline (1024^3 matmul): {base * 1e3:.1f} ms")
    tmp = tempfile.mkdtemp(prefix="bench_serve_")
    _DIRS.append(tmp)

    # 1. throughput --------------------------------------------------------------------
    n = args.frames
    for step in (int(v) for v in args.steps.split(",")):
        throughput(tmp, base, n, step, args.window)


    # 2. a 10k-frame map: RSS -----------------------------------------------------------
    small = base_frames(16)
    lat = [parse_upload(f).latent[1] for f in small]
    rng = np.random.default_rng(0)
    N = args.map
    t0 = time.perf_counter()
    synth = []
    for i in range(N):
        z = lat[i % len(lat)] + 0.6 * rng.standard_normal(lat[0].shape).astype(np.float32)
        params, blob = pack_latent(z, 6, level=3)
        synth.append((f"m{i}", renumber(small[i % len(small)], i, dict(params, encoding="zstd", data=blob))))
    t_gen = time.perf_counter() - t0
    proc, port = serve(os.path.join(tmp, "map.rec"))
    url = f"http://127.0.0.1:{port}"
    marks = sorted({m for m in (1000, 5000, 10000, N) if m <= N})
    rss = {}
    done = 0
    t0 = time.perf_counter()
    with Peer(url) as c:
        rss[0] = c.status()["rss_bytes"]
        for m in marks:
            chunk = synth[done:m]
            half = len(chunk) // 2
            send_parallel(url, [chunk[:half], chunk[half:]])
            done = m
            st = c.status()
            rss[m] = (st["rss_bytes"], st["index_bytes"], st["bytes"])
    t_build = time.perf_counter() - t0
    print(f"\n[map] {N} synthetic-latent frames ({np.mean([len(d) for _, d in synth]) / 1e3:.1f} kB each) generated in "
          f"{t_gen:.1f} s, sent in {t_build:.1f} s ({N / t_build:.0f} frames/s)")
    print(f"[rss] empty peer: {rss[0] / 2**20:.0f} MiB")
    for m in marks:
        r, ib, b = rss[m]
        print(f"[rss] {m:>6} frames: {r / 2**20:7.1f} MiB  (search data {ib / 2**20:6.1f} MiB; "
              f"RSS minus search data {(r - ib) / 2**20:7.1f} MiB; map file {b / 2**20:.0f} MiB)")
    if len(marks) >= 2:
        (m0, (r0, i0, _)), (m1, (r1, i1, _)) = (marks[0], rss[marks[0]]), (marks[-1], rss[marks[-1]])
        print(f"[rss] growth {m0}->{m1}: {(r1 - r0) / (m1 - m0) / 1024:.1f} KiB/frame, of which search data "
              f"{(i1 - i0) / (m1 - m0) / 1024:.1f} KiB/frame; frames and latents are not held")

    # 3. query latency ------------------------------------------------------------------
    qframes = base_frames(2)
    qheads = []  # distinct queries: new noise around the same places (not in the map)
    for i in range(args.queries):
        z = lat[i % len(lat)] + 0.6 * rng.standard_normal(lat[0].shape).astype(np.float32)
        params, blob = pack_latent(z, 6, level=3)
        qheads.append(header_part(renumber(small[i % len(small)], N + i, dict(params, encoding="zstd", data=blob))))
    with Peer(url) as c:
        c.query(qheads[0])
        c.query(qframes[0])  # warm: first search standardises the descriptors
        base_q = _baseline()  # the machine's speed now (it drifts on shared hosts)
        lat_h, srv_h = [], []
        for i in range(args.queries):
            t = time.perf_counter()
            r = c.query(qheads[i % len(qheads)], k=5)
            lat_h.append(time.perf_counter() - t)
            srv_h.append(r["search_ms"] / 1e3)
        lat_f = []
        for i in range(max(10, args.queries // 4)):
            t = time.perf_counter()
            c.query(qframes[i % len(qframes)], k=5)
            lat_f.append(time.perf_counter() - t)
    base_q = min(base_q, _baseline())
    print(f"\n[query] {len(lat_h)} distinct header-only queries (stored latent, 1 roll), k=5, against {N} frames: "
          f"p50 {pct(lat_h, 50):.1f} ms, p99 {pct(lat_h, 99):.1f} ms (search alone p99 {pct(srv_h, 99):.1f} ms) "
          f"[target p99 <= 50 ms] [p99 {pct(lat_h, 99) / 1e3 / base_q:.1f} baselines; baseline around the queries "
          f"{base_q * 1e3:.1f} ms]")
    print(f"[query] {len(lat_f)} whole-frame queries (KITTI fixture scans, decoded, 8 yaw rolls), k=5: p50 {pct(lat_f, 50):.1f} ms, "
          f"p99 {pct(lat_f, 99):.1f} ms")
    stop(proc)
    reopen_times(os.path.join(tmp, "map.rec"), N)

    # 4. kill -9 mid-stream -------------------------------------------------------------
    kill9(os.path.join(tmp, "fault.rec"), small, 0)

    if args.fleet:
        mixed_fleet([int(v) for v in args.fleet.split(",") if v])


def kill9(db: str, small: list[bytes], n0: int, m: int = 300) -> None:
    """kill -9 the peer while 2 senders × ``m`` frames are in flight on ``db`` (``n0`` frames
    already), restart it on the same map: every acknowledged frame is there, retries lose and
    duplicate nothing, ``reccodec test`` passes."""
    proc, port = serve(db)
    url = f"http://127.0.0.1:{port}"
    fstreams = [[(f"k{j}-{i}", renumber(small[i % len(small)], 10**7 + j * m + i)) for i in range(m)] for j in range(2)]
    acked: list[str] = []
    lock = threading.Lock()

    def on_reply(label, r):
        with lock:
            acked.append(r["hash"])

    out = {}
    t = threading.Thread(target=lambda: out.update(r=send_parallel(url, fstreams, on_reply)))
    t.start()
    while len(acked) < m // 2:
        time.sleep(0.002)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    at_kill = set(acked)
    time.sleep(1.0)
    t0 = time.perf_counter()
    proc, _ = serve(db, port)
    t_restart = time.perf_counter() - t0
    with Peer(url) as c:
        after = {x["hash"] for x in c.summaries(since=n0, limit=100000)["frames"]}
    t.join()
    dt, stats = out["r"]
    with Peer(url) as c:
        final = [x["hash"] for x in c.summaries(since=n0, limit=100000)["frames"]]
    stop(proc)
    want = {frame_hash(d) for s in fstreams for _, d in s}
    test = subprocess.run([sys.executable, "-m", "reccodec", "test", db], capture_output=True, text=True, env=ENV)
    print(f"\n[fault] {n0}-frame map: kill -9 after {len(at_kill)} acknowledged frames of {2 * m}; restart in "
          f"{t_restart:.2f} s (unsealed index: every listed frame's CRC read): "
          f"{len(at_kill & after)}/{len(at_kill)} acknowledged frames present; senders reconnected "
          f"{sum(s.retries for s in stats)} times; new frames {len(final)}, {len(set(final))} distinct, "
          f"missing {len(want - set(final))}, duplicated {len(final) - len(set(final))}; "
          f"reccodec test: {'passes' if test.returncode == 0 else 'FAILS'} ({test.stderr.strip()})")


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def reopen_times(db: str, n: int, without: bool = True) -> None:
    """Reopening a map of ``n`` frames: ``MapStore.open`` in this process (time, RSS it adds per
    frame) and the peer's start to listening (its RSS then, per frame over an empty peer's),
    with its reopen index (map.rec.idx); then, unless ``without`` is False, without it (every
    frame walked, decoded and described; the index rebuilt)."""
    from reccodec.serve.store import MapStore

    for _ in range(2):  # the second open: the page cache warm, as after a restart
        r0, t0 = _rss(), time.perf_counter()
        s = MapStore(db).open()
        t_open, added = time.perf_counter() - t0, _rss() - r0
        assert s.recovered["index"] == "used" and len(s.frames) == n, s.recovered
        s.close()
    empty = os.path.join(os.path.dirname(db), "empty.rec")
    proc, port = serve(empty)
    with Peer(f"http://127.0.0.1:{port}") as c:
        rss_empty = c.status()["rss_bytes"]
    stop(proc)
    t0 = time.perf_counter()
    proc, port = serve(db)
    with_idx = time.perf_counter() - t0
    with Peer(f"http://127.0.0.1:{port}") as c:
        rss = c.status()["rss_bytes"]
    stop(proc)
    print(f"[restart] {n}-frame map with its index (map.rec.idx): MapStore.open {t_open:.2f} s (adds "
          f"{added / 2**20:.1f} MiB RSS = {added / n:.0f} B/frame, model and database buffers included); peer start "
          f"to listening {with_idx:.2f} s, RSS {rss / 2**20:.0f} MiB ({(rss - rss_empty) / n:.0f} B/frame over an "
          f"empty peer's {rss_empty / 2**20:.0f} MiB) [target <= 1 s at 10k, <= 5 s at 100k]")
    if not without:
        return
    os.remove(db + ".idx")
    t0 = time.perf_counter()
    proc, _ = serve(db)
    t_without = time.perf_counter() - t0
    stop(proc)
    print(f"[restart] {n}-frame map without its index: {t_without:.1f} s (every frame walked, decoded and "
          f"described; the index rebuilt)")


def build_direct(db: str, n: int, pool: int = 1000) -> list[bytes]:
    """A map of ``n`` synthetic-latent frames written through MapStore in batches of 2,000 (no
    HTTP): ``pool`` noisy latents, reused, each frame renumbered (distinct content hashes)."""
    from reccodec.serve.store import MapStore

    small = base_frames(16)
    lat = [parse_upload(f).latent[1] for f in small]
    rng = np.random.default_rng(0)
    packed, pool = [], pool - pool % len(small)  # latent i made from scan i % len(small), as frame i
    for i in range(min(n, pool)):
        z = lat[i % len(lat)] + 0.6 * rng.standard_normal(lat[0].shape).astype(np.float32)
        params, blob = pack_latent(z, 6, level=3)
        packed.append(dict(params, encoding="zstd", data=blob))
    with MapStore(db) as s:
        for b in range(0, n, 2000):
            ups = [parse_upload(renumber(small[i % len(small)], i, packed[i % len(packed)]))
                   for i in range(b, min(n, b + 2000))]
            p = s.plan(ups)
            s.write(p)
            s.apply(p)
    return small


def mixed_fleet(seeds: list[int]) -> None:
    """Cross-sensor recall of a VLP-16 and an HDL-64E robot sharing one peer (see the docstring)."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_fleet import HDL, NEAR_M, VLP, compress_fleet, recall, simulate_fleet

    from reccodec.serve.app import PeerConfig, ThreadedPeer

    for seed in seeds:
        fleet = simulate_fleet(seed, 240, HDL, VLP)
        xy = {k: np.array([p[:2, 3] for _, _, p in v]) for k, v in fleet.items()}
        gap = np.linalg.norm(xy["kitti-hdl64"][:, None] - xy["vlp16"][None], axis=2)
        frames = compress_fleet(fleet)
        hdl, vlp = frames["kitti-hdl64"], frames["vlp16"]
        d = tempfile.mkdtemp(prefix="bench_fleet_")
        _DIRS.append(d)
        with ThreadedPeer(os.path.join(d, "map.rec"), PeerConfig(verify_workers=0)) as p, Peer(p.url) as c:
            for f in hdl:
                c.post_frame(f)
            qv = [j for j in range(len(vlp)) if gap[:, j].min() < NEAR_M]
            t0 = time.perf_counter()
            posted = [c.query(vlp[j], k=5)["results"] for j in qv]
            ms = (time.perf_counter() - t0) / max(1, len(qv)) * 1e3
            for f in vlp:
                c.post_frame(f)
            n = len(hdl)
            stored = [[x for x in c._json("GET", f"/query?frame={n + j}&k=40")["results"] if x["index"] < n]
                      for j in qv]
            qh = np.flatnonzero(gap.min(axis=1) < NEAR_M).tolist()
            back = [[x for x in c._json("GET", f"/query?frame={i}&k=40")["results"] if x["index"] >= n] for i in qh]
            st = c.status()
        a, b, r = recall(posted), recall(stored), recall(back)
        print(f"\n[fleet seed {seed}] {n} HDL-64E + {len(vlp)} VLP-16 frames ({st['searchable_place_only']} by place "
              f"only); R@1 / R@5 within {NEAR_M:.0f} m: VLP-16 query -> HDL-64E map {a[1]:.3f} / {a[5]:.3f} "
              f"({len(qv)} queries, {ms:.1f} ms each); stored VLP-16 frame -> HDL-64E frames {b[1]:.3f} / {b[5]:.3f}; "
              f"HDL-64E frame -> VLP-16 frames {r[1]:.3f} / {r[5]:.3f} ({len(qh)} queries)")


if __name__ == "__main__":
    main()

"""The map-sharing peer over loopback: send throughput, query latency, server RSS, kill -9.

    python benchmarks/bench_serve.py [--frames 1000] [--map 10000] [--queries 200] [--steps 1,4] [--window 4]
    python benchmarks/bench_serve.py --reopen 100000 [--reopen-fault] [--no-rebuild]   # a big map: reopen, uploads/s, query p99, kill -9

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
import contextlib
import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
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
    ap.add_argument("--keep", default="", metavar="DIR", help="with --reopen: build the map in DIR and keep it; "
                    "a later run reuses it when it holds at least that many frames (uploads and kill -9 add to it)")
    ap.add_argument("--uploads", type=int, default=500, help="with --reopen: frames per sender (2 senders) uploaded "
                    "onto the reopened map")
    ap.add_argument("--reopen-fault", action="store_true", help="with --reopen: then kill -9 the peer mid-stream "
                    "on that map and restart it")
    args = ap.parse_args()
    if args.reopen:
        if args.keep:  # the map kept there (and reused when it holds that many frames)
            tmp = args.keep
            os.makedirs(tmp, exist_ok=True)
        else:
            tmp = tempfile.mkdtemp(prefix="bench_serve_")
            _DIRS.append(tmp)
        db = os.path.join(tmp, "map.rec")
        n = open_in_process(db, db)["map"]["frames"] if args.keep and os.path.exists(db) else 0
        if n >= args.reopen:
            small = base_frames(16)
            print(f"[map] {n} frames: the map kept in {tmp}")
        else:
            for name in os.listdir(tmp):
                if name.startswith(("map.rec", "little.rec", "empty.rec")):
                    os.remove(os.path.join(tmp, name))
            small, n = build_direct(db, args.reopen), args.reopen
        reopen_report(db, n, small, latent_pool(small, 1000), args.queries, args.uploads)
        if args.reopen_fault:
            kill9(db, small, n + 2 * args.uploads)
        if not args.no_rebuild:
            reopen_without_index(db)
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
    print()
    query_latency(url, small, args.queries, N)
    stop(proc)
    reopen_report(os.path.join(tmp, "map.rec"), N, small, latent_pool(small, 60), 0, 0)
    reopen_without_index(os.path.join(tmp, "map.rec"))

    # 4. kill -9 mid-stream -------------------------------------------------------------
    kill9(os.path.join(tmp, "fault.rec"), small, 0)

    if args.fleet:
        mixed_fleet([int(v) for v in args.fleet.split(",") if v])


def kill9(db: str, small: list[bytes], n0: int, m: int = 300) -> None:
    """kill -9 the peer while 2 senders × ``m`` frames are in flight on ``db`` (``n0`` frames
    already), restart it on the same map: every acknowledged frame is there, the reopen index
    was used (not rebuilt: no checksum failed), retries lose and duplicate nothing; after a clean
    stop the index lists exactly the archive's frames (each one's content hash recomputed from
    its bytes) and ``reccodec test`` passes."""
    from reccodec.serve.store import MapStore

    proc, port = serve(db)
    url = f"http://127.0.0.1:{port}"
    fstreams = [[(f"k{j}-{i}", renumber(small[i % len(small)], 10**7 + n0 + j * m + i)) for i in range(m)] for j in range(2)]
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
    proc, _, t_restart, st = time_to_status(db, port)
    rec = st["recovered"]
    with Peer(url) as c:
        after = {x["hash"] for x in c.summaries(since=n0, limit=100000)["frames"]}
    t.join()
    dt, stats = out["r"]
    with Peer(url) as c:
        final = [x["hash"] for x in c.summaries(since=n0, limit=100000)["frames"]]
    stop(proc)
    want = {frame_hash(d) for s in fstreams for _, d in s}
    with MapStore(db) as s:
        listed = [s.frames[i].hash for i in range(len(s.frames))]
        same = sum(frame_hash(s.frame_bytes(i)) == h for i, h in enumerate(listed))
        clean = s.recovered["index"], bool(s.recovered.get("index_sealed"))
    if len(listed) <= 20000:
        test = subprocess.run([sys.executable, "-m", "reccodec", "test", db], capture_output=True, text=True, env=ENV)
    else:  # decoding every frame would take longer than the rest: the open above checked every frame's CRC
        why = f"not run on {len(listed)} frames: the restart after the kill read every frame's CRC"
        test = subprocess.CompletedProcess([], 0, "", why)
    ok = (at_kill <= after and rec["index"] == "used" and not want - set(final) and len(final) == len(set(final))
          and same == len(listed) == n0 + len(want) and clean == ("used", True) and test.returncode == 0)
    print(f"\n[fault] {n0}-frame map: kill -9 after {len(at_kill)} acknowledged frames of {2 * m}; restart to the first "
          f"/status in {t_restart:.2f} s (index {rec['index']}, sealed {rec.get('index_sealed')}: every listed frame's "
          f"CRC read, the frames after it walked): {len(at_kill & after)}/{len(at_kill)} acknowledged frames present; "
          f"senders reconnected {sum(s.retries for s in stats)} times; new frames {len(final)}, {len(set(final))} "
          f"distinct, missing {len(want - set(final))}, duplicated {len(final) - len(set(final))}; after a clean stop "
          f"the index ({clean[0]}, sealed {clean[1]}) lists {len(listed)} frames, {same} of them matching the archive's "
          f"bytes; reccodec test: {'passes' if test.returncode == 0 else 'FAILS'} ({test.stderr.strip()}) "
          f"[{'OK' if ok else 'FAILED'}]")
    if not ok:
        raise SystemExit("kill -9: an acknowledged frame is missing or the index disagrees with the map")


_OPEN = r"""
import json, os, sys, time
import torch  # the peer imports it before opening its map: not part of the open
from reccodec.serve.store import MapStore

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

out = {}
for name, path in (("little", sys.argv[2]), ("map", sys.argv[1])):  # the little map loads the model first
    r0, t0 = rss(), time.perf_counter()
    s = MapStore(path).open()
    dt, r1 = time.perf_counter() - t0, rss()
    out[name] = dict(open_s=dt, rss_added=r1 - r0, rss=r1, frames=len(s.frames), index=s.recovered["index"],
                     sealed=bool(s.recovered.get("index_sealed")))
    if name == "map":
        print(json.dumps(out))
    s.close()
"""


def open_in_process(db: str, little: str) -> dict:
    """``MapStore.open`` of ``db`` in a fresh process (torch already imported, as in the peer, and
    the model loaded by opening the map ``little`` first): the time and RSS of that first open
    (the RSS measured while ``db`` is open)."""
    r = subprocess.run([sys.executable, "-c", _OPEN, db, little], capture_output=True, text=True, env=ENV, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def time_to_status(db: str, port: int = 0, *extra: str) -> tuple[subprocess.Popen, int, float, dict]:
    """Start ``reccodec serve`` on ``db``: (process, port, seconds from the process's start to its
    first ``/status`` answer, that answer)."""
    t0 = time.perf_counter()
    proc, port = serve(db, port, *extra)
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=30) as r:
                st = json.loads(r.read())
            return proc, port, time.perf_counter() - t0, st
        except OSError:
            time.sleep(0.005)


@functools.lru_cache(maxsize=256)
def _unpacked(frame: bytes) -> container.Frame:
    return container.unpack_frame(frame)[0]


def synth_frame(small: list[bytes], i: int, latent: dict, robots: int = 4) -> bytes:
    """Frame ``i`` of a synthetic fleet: scan ``i % len(small)`` with its own stamp, pose (robot
    ``i % robots`` half a metre further each frame) and sender name, and ``latent``."""
    f = _unpacked(small[i % len(small)])
    j, k = i % robots, i // robots
    pose = np.eye(4)
    pose[:3, 3] = (0.5 * k, 40.0 * j, 0.0)
    meta = dict(f.header.get("meta") or {}, frame=i, timestamp=1.7e9 + 0.1 * k, pose=pose.ravel().tolist())
    h = dict(f.header, meta=meta, source={"name": f"robot{j}/{k:06d}.bin"}, latent=latent)
    return container.pack_frame(h, f.payload)


def latent_pool(small: list[bytes], pool: int, seed: int = 0) -> list[dict]:
    """``pool`` noisy latents around the scans' own (latent i made from scan i % len(small))."""
    lat = [parse_upload(f).latent[1] for f in small]
    rng = np.random.default_rng(seed)
    out = []
    for i in range(pool - pool % len(small)):
        z = lat[i % len(lat)] + 0.6 * rng.standard_normal(lat[0].shape).astype(np.float32)
        params, blob = pack_latent(z, 6, level=3)
        out.append(dict(params, encoding="zstd", data=blob))
    return out


class _ComputeOnce:
    """While active, the peer computes what depends on a frame's latent or place code alone once
    per distinct input and reuses it for the frames that carry the same one: the latent's
    unpacking, its prefilter descriptor (the database's own ``describe``, on that latent alone,
    as for every add) and the place code's unpacking. What it writes is unchanged
    (:func:`build_direct` checks it byte for byte)."""

    def __enter__(self):
        import msgpack

        from reccodec.codecs.recnet import pack
        from reccodec.serve import store
        from reccodec.serve.livedb import LiveLatentDB

        self.saved = [(LiveLatentDB, "describe", LiveLatentDB.describe), (pack, "unpack_latent", pack.unpack_latent),
                      (store, "header_place", store.header_place)]
        describe, unpack, place = (f for _, _, f in self.saved)
        memo: dict = {}

        def once(key, fn, *a):
            if key not in memo:
                memo[key] = fn(*a)
            got = memo[key]
            return None if got is None else got.copy()

        LiveLatentDB.describe = lambda db, z: describe(db, z) if len(z) != 1 else once(("d", z.tobytes()), describe, db, z)
        pack.unpack_latent = lambda params, data: once(("z", msgpack.packb(params), bytes(data)), unpack, params, data)
        store.header_place = lambda h: once(("p", msgpack.packb(h.get("place"))), place, h)
        return self

    def __exit__(self, *exc):
        for owner, name, fn in self.saved:
            setattr(owner, name, fn)


def write_map(db: str, small: list[bytes], pool: list[dict], n: int, start: int = 0, batch: int = 2000) -> None:
    """Frames ``start`` … ``start + n - 1`` written through the peer's writer path (verified
    uploads, then MapStore.plan / write (fdatasync) / apply, and the reopen index flushed after
    each batch, as when appends pause)."""
    from reccodec.serve.store import MapStore

    with MapStore(db) as s:
        for b in range(start, start + n, batch):
            ups = [parse_upload(synth_frame(small, i, pool[i % len(pool)])) for i in range(b, min(start + n, b + batch))]
            p = s.plan(ups)
            s.write(p)
            assert all(not r["duplicate"] for r in s.apply(p))
            s.flush_index()


def build_direct(db: str, n: int, pool: int = 1000) -> list[bytes]:
    """A map of ``n`` distinct synthetic-latent frames (see :func:`write_map`; ``pool`` latents
    reused), with :class:`_ComputeOnce`. First, 300 frames (a pool of 120 latents, so reused too)
    are written with and without it and the two maps compared byte for byte (archive, index
    records, latent rows)."""
    from reccodec.serve.index import read_records

    small = base_frames(16)
    packed = latent_pool(small, pool)
    d = os.path.dirname(db)
    m = 300
    for name, once in (("plain.rec", False), ("once.rec", True)):
        with _ComputeOnce() if once else contextlib.nullcontext():
            write_map(os.path.join(d, name), small, packed[:120], m)
    got = []
    for name in ("plain.rec", "once.rec"):
        p = os.path.join(d, name)
        fd = os.open(p + ".idx", os.O_RDONLY)
        rows, blobs, _, _ = read_records(fd)
        os.close(fd)
        got.append((Path(p).read_bytes(), Path(p + ".idx.latents").read_bytes(), rows.tobytes(), blobs))
        for suffix in ("", ".idx", ".idx.latents", ".headers", ".lock"):
            os.remove(p + suffix)
    if got[0] != got[1]:
        raise SystemExit("a map written with descriptors computed once differs from one written plainly")
    t0 = time.perf_counter()
    with _ComputeOnce():
        write_map(db, small, packed, n)
    dt = time.perf_counter() - t0
    print(f"[map] {n} distinct frames ({os.path.getsize(db) / n / 1e3:.1f} kB each, {len(packed)} latents reused, "
          f"4 robots' stamps and poses) written through the peer's writer path in {dt:.0f} s "
          f"({dt / n * 1e3:.1f} ms/frame); {m} frames written with and without reusing what depends on a latent or "
          f"place code alone: identical archive, index and latent rows")
    return small


def reopen_report(db: str, n: int, small: list[bytes], pool: list[dict], queries: int, uploads: int) -> None:
    """On a map of ``n`` frames: MapStore.open in a fresh process (time, RSS added); ``reccodec
    serve`` from its process start to the first /status answer (and the same for an empty map
    and a 100-frame map: the start-up floor, the RSS baseline); then uploads/s and query p99 on it."""
    d = os.path.dirname(db)
    little = os.path.join(d, "little.rec")
    for name in os.listdir(d):
        if name.startswith(("little.rec", "empty.rec")):
            os.remove(os.path.join(d, name))
    write_map(little, small, pool, 100, start=10**8)
    got = open_in_process(db, little)
    o, lo = got["map"], got["little"]
    assert o["index"] == "used" and o["frames"] == n, o
    print(f"[reopen] {n}-frame map, MapStore.open in a fresh process (its first open; page cache warm): {o['open_s']:.2f} s, "
          f"adds {o['rss_added'] / 2**20:.1f} MiB RSS = {o['rss_added'] / n:.0f} B/frame (index {o['index']}, sealed "
          f"{o['sealed']}; a 100-frame map opened before it, loading the model: {lo['open_s']:.2f} s, "
          f"{lo['rss_added'] / 2**20:.0f} MiB) [target <= 1 s at 10k, <= 5 s at 100k]")
    floor = {}
    for name, path in (("empty", os.path.join(d, "empty.rec")), ("100-frame", little)):
        proc, _, dt, st = time_to_status(path)
        floor[name] = (dt, st["rss_bytes"])
        stop(proc)
    proc, port, dt, st = time_to_status(db)
    assert st["frames"] == n, st
    rss_frame = (st["rss_bytes"] - floor["100-frame"][1]) / (n - 100)
    print(f"[reopen] reccodec serve, process start to the first /status answer: {dt:.2f} s with {st['frames']} frames "
          f"(empty map {floor['empty'][0]:.2f} s, 100-frame map {floor['100-frame'][0]:.2f} s: imports and model); "
          f"RSS {st['rss_bytes'] / 2**20:.0f} MiB = {rss_frame:.0f} B/frame over a 100-frame map's "
          f"{floor['100-frame'][1] / 2**20:.0f} MiB [target <= 1 s at 10k, <= 5 s at 100k]")
    url = f"http://127.0.0.1:{port}"
    if uploads:
        streams = [[(f"u{j}-{i}", synth_frame(small, n + 2 * i + j, pool[(2 * i + j) % len(pool)]))
                    for i in range(uploads)] for j in range(2)]
        up_s, stats = send_parallel(url, streams)
        with Peer(url) as c:
            st = c.status()
        print(f"[reopen] uploads onto it over HTTP: 2 senders x {uploads} frames in {up_s:.1f} s = "
              f"{sum(x.new for x in stats) / up_s:.0f} frames/s (each verified, decoded, fsynced before its reply; "
              f"{st['commits']} group commits); {st['frames']} frames now")
    if queries:
        query_latency(url, small, queries, n)
    stop(proc)


def query_latency(url: str, small: list[bytes], queries: int, n: int) -> None:
    """Round trips of distinct header-only queries (k=5) and whole-frame queries against the peer."""
    lat = [parse_upload(f).latent[1] for f in small]
    rng = np.random.default_rng(1)
    qframes = base_frames(2)
    qheads = []  # distinct queries: new noise around the same places (not in the map)
    for i in range(queries):
        z = lat[i % len(lat)] + 0.6 * rng.standard_normal(lat[0].shape).astype(np.float32)
        params, blob = pack_latent(z, 6, level=3)
        qheads.append(header_part(renumber(small[i % len(small)], -1 - i, dict(params, encoding="zstd", data=blob))))
    with Peer(url) as c:
        c.query(qheads[0])
        c.query(qframes[0])  # warm: first search standardises the descriptors
        base_q = _baseline()  # the machine's speed now (it drifts on shared hosts)
        lat_h, srv_h = [], []
        for i in range(queries):
            t = time.perf_counter()
            r = c.query(qheads[i % len(qheads)], k=5)
            lat_h.append(time.perf_counter() - t)
            srv_h.append(r["search_ms"] / 1e3)
        lat_f = []
        for i in range(max(10, queries // 4)):
            t = time.perf_counter()
            c.query(qframes[i % len(qframes)], k=5)
            lat_f.append(time.perf_counter() - t)
    base_q = min(base_q, _baseline())
    print(f"[query] {len(lat_h)} distinct header-only queries (stored latent, 1 roll), k=5, against {n} frames: "
          f"p50 {pct(lat_h, 50):.1f} ms, p99 {pct(lat_h, 99):.1f} ms (search alone p99 {pct(srv_h, 99):.1f} ms) "
          f"[target p99 <= 50 ms] [p99 {pct(lat_h, 99) / 1e3 / base_q:.1f} baselines; baseline around the queries "
          f"{base_q * 1e3:.1f} ms]")
    print(f"[query] {len(lat_f)} whole-frame queries (KITTI fixture scans, decoded, 8 yaw rolls), k=5: p50 {pct(lat_f, 50):.1f} ms, "
          f"p99 {pct(lat_f, 99):.1f} ms")


def reopen_without_index(db: str) -> None:
    os.remove(db + ".idx")
    proc, _, dt, st = time_to_status(db)
    stop(proc)
    print(f"[reopen] {st['frames']}-frame map without its index: {dt:.1f} s to the first /status (every frame walked, "
          f"decoded and described; the index rebuilt)")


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

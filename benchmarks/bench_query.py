"""Query speed of :class:`reccodec.search.retrieve.LatentDB` on a 10k-entry database, single-threaded.

    python benchmarks/bench_query.py [--entries 10000] [--queries 10] [--prefilter 32]
                                     [--data DIR_KITTI_LAYOUT [--sequence 00]]

The database is made of the fixture scans' latents at random yaw rolls plus noise (content
does not change the cost). Times are reported in ms and as a ratio to a fixed baseline
measured in the same process (a 1024³ float32 matmul), so runs on loaded machines compare.
With ``--data`` the prefilter's recall cost is measured on that drive's revisits (LoGG3D-Net
split: candidates at least 30 s older, top-1 within 3 m), full tail scoring vs prefiltered.
With ``--distractors DIR...`` as well, those drives' scans join the database (never a true
match) and the coarse pass's recall cost is measured: R@1 with the coarse pass keeping
``--coarse-keep`` entries (comma-separated) against the prefilter over every candidate.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from reccodec.codecs.recnet.engine import model_for_sensor  # noqa: E402
from reccodec.projection import project  # noqa: E402
from reccodec.search.place import place_heights  # noqa: E402
from reccodec.search.retrieve import DEFAULT_PREFILTER, LatentDB, Query, col_px, encode_query  # noqa: E402
from reccodec.sensor import get_sensor  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _baseline(reps: int = 3) -> float:
    a = np.random.default_rng(0).random((1024, 1024), dtype=np.float32)
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t)
    return best


def _fixture_queries(model, rolls):
    out = []
    for p in sorted((ROOT / "fixtures").glob("kitti00_*.bin")):
        pts = np.fromfile(p, dtype=np.float32).reshape(-1, 4)[:, :3]
        out.append(encode_query(model, project(pts, model.sensor).range, rolls, place=place_heights(pts)))
    return out


def _synthetic_db(model, queries, n, seed=0, places=False):
    """n latents near the fixtures' rolls; with ``places``, place codes near the fixtures' too."""
    rng = np.random.default_rng(seed)
    base = np.concatenate([q.latents for q in queries])  # every roll of every fixture
    idx = rng.integers(0, len(base), n)
    lat = base[idx] * rng.uniform(0.8, 1.2, (n, base.shape[1], 1)).astype(np.float32)
    lat += rng.normal(0, 0.3 * base.std(), lat.shape).astype(np.float32)
    pl = None
    if places:
        src = np.stack([q.place for q in queries])[idx // len(queries[0].latents)]
        pl = np.clip(src + rng.normal(0, 1.0, src.shape).astype(np.float32), -12.7, 12.7) * (src != 0)
    return LatentDB.from_latents(model, lat, places=pl)


def _recall_cost(model, data, sequence, prefilter, rolls):
    from reccodec.eval.placerec import encode_sequence, protocol_mask

    enc = encode_sequence(data, sequence, model, rolls, 6, cache_dir=os.path.join("/tmp", "reccodec-bench-cache"))
    db = LatentDB.from_latents(model, enc.latents)
    pos = enc.poses[:, :3, 3]
    D = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    V = protocol_mask("logg3d", enc.times, enc.frames)
    qs = [i for i in range(len(D)) if (V[i] & (D[i] <= 3.0)).any()]
    if not qs:
        print(f"recall cost: {data} has no revisit under the LoGG3D split")
        return
    hits = {"full": 0, "prefilter": 0}
    agree = 0
    t_full = t_pf = 0.0
    for i in qs:
        z = enc.rolls[i].astype(np.float32)
        z[0] = enc.latents[i]
        q = Query(z, enc.rolls_px, model.net.input_hw[1], col_px(model.net))
        tops = {}
        for name, pf in (("full", 0), ("prefilter", prefilter)):
            t = time.perf_counter()
            s = db.score(q, candidates=V[i], prefilter=pf)
            dt = time.perf_counter() - t
            if name == "full":
                t_full += dt
            else:
                t_pf += dt
            key = np.where(V[i], s.rank_key, -np.inf)
            tops[name] = int(np.argmax(key))
            hits[name] += D[i, tops[name]] <= 3.0
        agree += tops["full"] == tops["prefilter"]
    n = len(qs)
    print(f"recall cost on {data} ({n} revisit queries, candidates >= 30 s older, "
          f"{int(V[qs].sum(1).mean())} per query on average):")
    print(f"  R@1 full tail {hits['full'] / n:.3f} ({t_full / n * 1e3:.0f} ms/query), "
          f"prefilter {prefilter} + tail {hits['prefilter'] / n:.3f} ({t_pf / n * 1e3:.0f} ms/query); "
          f"same top-1 {agree / n:.3f}")


def _coarse_cost(model, data, sequence, distractors, keeps, prefilter, rolls, skip_full=False):
    """Every drive in turn queries a database of all of them (the others are distractors)."""
    from reccodec.eval.placerec import encode_sequence, protocol_mask

    cache = os.path.join("/tmp", "reccodec-bench-cache")
    encs = [encode_sequence(d, sequence, model, rolls, 6, cache_dir=cache) for d in [data, *distractors]]
    sizes = [len(e.latents) for e in encs]
    starts = np.cumsum([0] + sizes)
    db = LatentDB.from_latents(model, np.concatenate([e.latents for e in encs]))
    n = len(db)
    work = []
    for d, enc in enumerate(encs):
        pos = enc.poses[:, :3, 3]
        D = np.linalg.norm(pos[:, None] - pos[None], axis=2)
        V = protocol_mask("logg3d", enc.times, enc.frames)
        for i in range(len(enc.latents)):
            if (V[i] & (D[i] <= 3.0)).any():
                cand = np.ones(n, bool)
                cand[starts[d] : starts[d + 1]] = V[i]
                pos_ok = np.zeros(n, bool)
                pos_ok[starts[d] : starts[d + 1]] = V[i] & (D[i] <= 3.0)
                work.append((d, i, cand, pos_ok))
    print(f"coarse-pass cost: {len(encs)} drives, {n} entries, {len(work)} revisit queries (LoGG3D split within "
          f"each drive, every other drive a distractor), top {prefilter} reranked")
    for keep in ([] if skip_full else [n]) + list(keeps):
        db.coarse_keep = keep
        hits = found = 0
        t = time.perf_counter()
        for d, i, cand, pos_ok in work:
            enc = encs[d]
            z = enc.rolls[i].astype(np.float32)
            z[0] = enc.latents[i]
            q = Query(z, enc.rolls_px, model.net.input_hw[1], col_px(model.net))
            s = db.score(q, candidates=cand, prefilter=prefilter)
            key = np.where(cand, s.rank_key, -np.inf)
            hits += bool(pos_ok[int(np.argmax(key))])
            found += bool((pos_ok & ~np.isnan(s.score)).any())  # a true match was reranked
        dt = (time.perf_counter() - t) / max(len(work), 1)
        eff = max(keep, 8 * prefilter)
        what = "prefilter over every candidate" if keep == n else f"coarse pass keeping {eff:5d} ({eff / n:4.0%})"
        print(f"  {what:34s}: R@1 {hits / len(work):.3f}, a true match reranked {found / len(work):.3f} "
              f"({dt * 1e3:.0f} ms/query)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--entries", type=int, default=10000)
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--prefilter", type=int, default=DEFAULT_PREFILTER)
    ap.add_argument("--rolls", type=int, default=8)
    ap.add_argument("--full-queries", type=int, default=1, help="queries timed with full tail scoring")
    ap.add_argument("--data", default=None, help="KITTI-layout drive for the recall cost")
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--distractors", nargs="*", default=[], help="KITTI-layout drives added to --data's database")
    ap.add_argument("--coarse-keep", default="", help="coarse-pass sizes to compare (comma-separated)")
    ap.add_argument("--skip-timing", action="store_true", help="only the recall measurements")
    args = ap.parse_args()

    model = model_for_sensor(get_sensor("kitti-hdl64"))
    model.net  # build the torch tail outside the timings
    if args.skip_timing:
        if args.data and args.distractors:
            keeps = [int(v) for v in args.coarse_keep.split(",") if v]
            _coarse_cost(model, args.data, args.sequence, args.distractors, keeps, args.prefilter, args.rolls)
        return
    qs = _fixture_queries(model, args.rolls)
    t = time.perf_counter()
    db = _synthetic_db(model, qs, args.entries)
    db.latents  # pooled descriptors are built once, at the first query
    build = time.perf_counter() - t
    base = _baseline()
    print(f"database: {len(db)} entries (latents {db.latents.nbytes / 2**20:.0f} MiB float16), built in {build:.2f} s")
    print(f"baseline (1024^3 float32 matmul, 1 thread): {base * 1e3:.1f} ms")

    db.search(qs[0], k=5, prefilter=args.prefilter)  # warm-up
    times, pf_times = [], []
    for i in range(args.queries):
        q = qs[i % len(qs)]
        t = time.perf_counter()
        db.prefilter(q)
        pf_times.append(time.perf_counter() - t)
        t = time.perf_counter()
        db.search(q, k=5, prefilter=args.prefilter)
        times.append(time.perf_counter() - t)
    med = float(np.median(times))
    full = []
    for i in range(args.full_queries):
        t = time.perf_counter()
        db.search(qs[i % len(qs)], k=5, prefilter=0)
        full.append(time.perf_counter() - t)
    fmed = float(np.median(full))
    print(f"prefiltered ({args.rolls} rolls, top {args.prefilter} reranked): {med * 1e3:7.1f} ms  "
          f"= {med / base:6.1f} x baseline  (prefilter alone {np.median(pf_times) * 1e3:.1f} ms)")
    print(f"full tail on all {len(db)} entries:            {fmed * 1e3:7.1f} ms  = {fmed / base:6.1f} x baseline")
    print(f"speed-up {fmed / med:.0f}x")
    dbp = _synthetic_db(model, qs, args.entries, places=True)
    dbp.search(qs[0], k=5, prefilter=args.prefilter)
    assert dbp.has_places
    pt = []
    for i in range(args.queries):
        t = time.perf_counter()
        dbp.search(qs[i % len(qs)], k=5, prefilter=args.prefilter)
        pt.append(time.perf_counter() - t)
    pmed = float(np.median(pt))
    print(f"with place codes (fused, + {dbp.place_candidates} ring-key candidates): {pmed * 1e3:7.1f} ms  "
          f"= {pmed / base:6.1f} x baseline  ({pmed / med:.2f} x the latent alone)")
    if args.data:
        _recall_cost(model, args.data, args.sequence, args.prefilter, args.rolls)
        if args.distractors:
            keeps = [int(v) for v in args.coarse_keep.split(",") if v]
            _coarse_cost(model, args.data, args.sequence, args.distractors, keeps, args.prefilter, args.rolls)


if __name__ == "__main__":
    main()

"""Place-recognition evaluation on a KITTI-layout sequence: RecNet latents and Scan Context.

Protocols (all count a top-1 candidate within ``pos`` = 3 m of the query as correct):

* ``paper`` (Sec. IV-A of the RecNet paper): the first 170 s are the map, later scans are the
  queries; a query's top-1 is a predicted loop when its score passes the threshold (the
  paper's ĉ ≥ 0.75 ≈ 3 m is reported as an operating point); PR over thresholds, recall over
  queries that have a map scan within 3 m.
* ``logg3d`` (LoGG3D-Net): every scan queries all scans at least 30 s older; a predicted
  top-1 is a TP within 3 m and an FP beyond 20 m (in between it is ignored); FN: a query with
  a revisit whose top-1 score is under the threshold (the LoGG3D-Net counting).
* ``ot`` (OverlapTransformer): every scan queries all scans at least 100 frames older;
  recall@1 and recall@1 % over the queries that have a revisit.

Every protocol reports F1max, R@1 and R@1 %. Scores: ĉ of the tail for RecNet and
1 − distance for Scan Context. With few scans (the 60 real KITTI frames) the splits may leave
no revisit; the ``pairs`` report then scores known pairs instead: consecutive scans within 3 m
are positives, scans more than 20 m apart negatives (score distributions and ROC AUC).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = [
    "PROTOCOLS", "protocol_mask", "evaluate_matrix", "pr_curve", "roc_auc", "pairs_report", "known_pairs", "segments",
    "encode_sequence",
    "run_eval", "relative_yaw_deg",
]

PROTOCOLS = ("paper", "logg3d", "ot")
POS_RADIUS, NEG_RADIUS = 3.0, 20.0


# --------------------------------------------------------------------------- protocols
def protocol_mask(protocol: str, times: np.ndarray, frames: np.ndarray, map_seconds: float = 170.0,
                  exclude_seconds: float = 30.0, exclude_frames: int = 100) -> np.ndarray:
    """N×N bool: candidate j is allowed for query i (a row without any is not a query)."""
    t = np.asarray(times, dtype=np.float64)
    f = np.asarray(frames, dtype=np.int64)
    if protocol == "paper":
        in_map = t < t.min() + map_seconds if len(t) else np.zeros(0, bool)
        return (~in_map)[:, None] & in_map[None, :]
    if protocol == "logg3d":
        return t[None, :] <= t[:, None] - exclude_seconds
    if protocol == "ot":
        return f[None, :] < f[:, None] - exclude_frames
    raise InputError(f"unknown protocol {protocol!r}; choose one of: {', '.join(PROTOCOLS)}")


def pr_curve(top_score, top_dist, has_revisit, pos: float = POS_RADIUS, neg: float | None = None,
             logg3d: bool = False) -> dict:
    """Precision/recall of top-1 candidates over every threshold (descending).

    A query with top-1 score ≥ thr predicts a loop: TP if its top-1 is within ``pos``, FP if
    beyond ``neg`` (default ``pos``). Recall is TP over queries with a revisit, or with
    ``logg3d`` TP / (TP + FN), FN being revisit queries not predicted.
    """
    s = np.asarray(top_score, dtype=np.float64)
    d = np.asarray(top_dist, dtype=np.float64)
    h = np.asarray(has_revisit, dtype=bool)
    neg = pos if neg is None else neg
    n_rev = int(h.sum())
    if not len(s):
        return {"threshold": [], "precision": [], "recall": [], "f1": [], "f1max": None, "f1max_threshold": None}
    order = np.argsort(-s, kind="stable")
    s, d, h = s[order], d[order], h[order]
    tp = np.cumsum(d <= pos)
    fp = np.cumsum(d > neg)
    last = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]  # end of each tie group
    tp, fp, thr = tp[last], fp[last], s[last]
    with np.errstate(invalid="ignore", divide="ignore"):
        prec = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)
        if logg3d:
            fn = n_rev - np.cumsum(h)[last]
            rec = np.where(tp + fn > 0, tp / np.maximum(tp + fn, 1), 0.0)
        else:
            rec = tp / n_rev if n_rev else np.zeros_like(prec)
        f1 = np.where(prec + rec > 0, 2 * prec * rec / np.maximum(prec + rec, 1e-12), 0.0)
    i = int(np.argmax(f1))
    return {
        "threshold": thr.tolist(), "precision": prec.tolist(), "recall": rec.tolist(), "f1": f1.tolist(),
        "f1max": float(f1[i]) if n_rev else None, "f1max_threshold": float(thr[i]) if n_rev else None,
        "precision_at_f1max": float(prec[i]), "recall_at_f1max": float(rec[i]),
    }


def _at_threshold(top_score, top_dist, has_revisit, thr, pos, neg, logg3d) -> dict:
    s = np.asarray(top_score)
    d = np.asarray(top_dist)
    h = np.asarray(has_revisit, bool)
    pred = s >= thr
    tp = int(np.sum(pred & (d <= pos)))
    fp = int(np.sum(pred & (d > (pos if neg is None else neg))))
    n = int(np.sum(h & ~pred)) + tp if logg3d else int(h.sum())
    p = tp / (tp + fp) if tp + fp else 1.0
    r = tp / n if n else 0.0
    return {"threshold": float(thr), "precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r else 0.0,
            "tp": tp, "fp": fp}


def evaluate_matrix(scores: np.ndarray, dist: np.ndarray, valid: np.ndarray, pos: float = POS_RADIUS,
                    neg: float | None = None, logg3d: bool = False, threshold: float | None = None,
                    keep_curve: bool = True) -> dict:
    """Metrics of a query × database score matrix (higher = more similar).

    ``valid`` marks allowed candidates; rows with none are not queries. R@1: share of revisit
    queries (a valid candidate within ``pos``) whose top-1 is within ``pos``; R@1 %: within the
    top max(1, round(1 % of the candidates)).
    """
    S = np.where(valid, np.asarray(scores, dtype=np.float64), -np.inf)
    S = np.where(np.isnan(S), -np.inf, S)
    Dm = np.asarray(dist, dtype=np.float64)
    rows = np.flatnonzero(valid.any(axis=1))
    out = {"n_queries": int(len(rows)), "n_revisit": 0, "f1max": None, "r1": None, "r1pct": None}
    if not len(rows):
        out["note"] = "no queries: the split leaves no candidates"
        return out
    S, Dm, V = S[rows], Dm[rows], valid[rows]
    top = np.argmax(S, axis=1)
    ts = S[np.arange(len(rows)), top]
    td = Dm[np.arange(len(rows)), top]
    has = (V & (Dm <= pos)).any(axis=1)
    n_rev = int(has.sum())
    out["n_revisit"] = n_rev
    ncand = V.sum(axis=1)
    k1 = np.maximum(1, np.rint(0.01 * ncand)).astype(np.int64)
    order = np.argsort(-S, axis=1, kind="stable")
    hit1pct = np.array([(Dm[r, order[r, : k1[r]]] <= pos).any() for r in range(len(rows))])
    if n_rev:
        out["r1"] = float(np.mean(td[has] <= pos))
        out["r1pct"] = float(np.mean(hit1pct[has]))
    else:
        out["note"] = "no query has a candidate within %g m: nothing to recall" % pos
    curve = pr_curve(ts, td, has, pos, neg, logg3d)
    out["f1max"] = curve["f1max"]
    out["f1max_threshold"] = curve["f1max_threshold"]
    if threshold is not None:
        out["at_threshold"] = _at_threshold(ts, td, has, threshold, pos, neg, logg3d)
    if keep_curve:
        out["pr"] = {k: curve[k] for k in ("threshold", "precision", "recall")}
    out["_top"] = (rows, top, ts, td, has)
    return out


def roc_auc(pos_scores, neg_scores) -> float | None:
    """Probability that a positive outscores a negative (ties count half)."""
    p = np.asarray(pos_scores, dtype=np.float64)
    n = np.asarray(neg_scores, dtype=np.float64)
    if not len(p) or not len(n):
        return None
    allv = np.concatenate([p, n])
    from scipy.stats import rankdata

    r = rankdata(allv)
    return float((r[: len(p)].sum() - len(p) * (len(p) + 1) / 2) / (len(p) * len(n)))


def _stats(v) -> dict:
    v = np.asarray(v, dtype=np.float64)
    if not len(v):
        return {"n": 0}
    q = np.percentile(v, [5, 25, 50, 75, 95])
    return {"n": int(len(v)), "mean": float(v.mean()), "std": float(v.std()), "p5": q[0], "p25": q[1],
            "median": q[2], "p75": q[3], "p95": q[4]}


def relative_yaw_deg(Ti: np.ndarray, Tj: np.ndarray) -> float:
    """Heading of sensor i relative to sensor j (counter-clockwise about j's z), degrees."""
    R = Tj[:3, :3].T @ Ti[:3, :3]
    return float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))


def pairs_report(scores: dict, pos_pairs, neg_pairs, dist, cross=None) -> dict:
    """Score distributions and ROC AUC of known positive / negative pairs for each method.

    ``scores``: name → list of scores of ``pos_pairs + neg_pairs``; ``cross``: bool per
    negative, True when its scans lie in different segments of the drive (split at frame gaps).
    """
    n_pos = len(pos_pairs)
    cross = np.zeros(len(neg_pairs), bool) if cross is None else np.asarray(cross, bool)
    out = {"n_pos": int(n_pos), "n_neg": int(len(neg_pairs)), "n_neg_cross_segment": int(cross.sum()),
           "pos_distance_m": _stats([dist[i, j] for i, j in pos_pairs]),
           "neg_distance_m": _stats([dist[i, j] for i, j in neg_pairs])}
    for name, v in scores.items():
        v = np.asarray(v, dtype=np.float64)
        ps, ns = v[:n_pos], v[n_pos:]
        out[name] = {"auc": roc_auc(ps, ns), "pos": _stats(ps), "neg": _stats(ns)}
        if cross.any():
            out[name]["auc_cross_segment"] = roc_auc(ps, ns[cross])
            out[name]["neg_cross_segment"] = _stats(ns[cross])
    return out


def segments(frames: np.ndarray, gap: int = 10) -> np.ndarray:
    """Segment id per scan: a new segment starts where the frame numbers jump by more than ``gap``."""
    f = np.asarray(frames, dtype=np.int64)
    return np.concatenate([[0], np.cumsum(np.diff(f) > gap)]) if len(f) else np.zeros(0, np.int64)


def known_pairs(pos3: np.ndarray, frames: np.ndarray, pos: float = POS_RADIUS, neg: float = NEG_RADIUS,
                max_neg: int = 4000, seed: int = 0):
    """Positives: consecutive scans (same segment) within ``pos``; negatives: pairs farther than
    ``neg`` (a fixed random subset of at most ``max_neg``). Pairs are (later, earlier) indices.
    Returns (positives, negatives, cross-segment flag per negative, distance matrix)."""
    n = len(pos3)
    seg = segments(frames)
    D = np.linalg.norm(pos3[:, None] - pos3[None], axis=2)
    P = [(i + 1, i) for i in range(n - 1) if D[i, i + 1] <= pos and seg[i] == seg[i + 1]]
    iu = np.argwhere(np.triu(D > neg, 1))
    if len(iu) > max_neg:
        iu = iu[np.sort(np.random.default_rng(seed).choice(len(iu), max_neg, replace=False))]
    N = [(int(b), int(a)) for a, b in iu]
    cross = [bool(seg[a] != seg[b]) for a, b in N]
    return P, N, cross, D


# --------------------------------------------------------------------------- encoding (cached)
@dataclass
class Encoded:
    frames: np.ndarray
    times: np.ndarray
    poses: np.ndarray | None
    latents: np.ndarray  # N×C×W float32, quantized as a .rec header descriptor
    rolls: np.ndarray  # N×R×C×W float16 query latents (roll 0 = ``latents``)
    rolls_px: np.ndarray
    sc: np.ndarray  # N×20×60 Scan Context
    seconds: dict


def _fingerprint(seq, model, rolls: int, bits: int, rate: int | None = None) -> str:
    h = hashlib.sha256()
    h.update((f"{model.sha256}|{rolls}|{bits}|v1" + (f"|rate{rate}" if rate else "")).encode())
    for f in seq.frames:
        st = os.stat(seq.path(int(f)))
        h.update(f"{int(f)}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def encode_sequence(root: str, sequence: str = "00", model=None, rolls: int = 8, bits: int = 6,
                    cache_dir: str | None = None, progress=None, rate: int | None = None) -> Encoded:
    """Latent (``bits``-bit, as stored in `.rec` headers, or coded by the model's latent prior
    at ``rate`` as in recnet payloads), roll latents and Scan Context of every scan, cached in
    ``cache_dir`` by model, frames and file stamps."""
    from ..learn.datasets import KittiSequence
    from ..codecs.recnet.pack import pack_latent, unpack_latent
    from ..projection import project
    from ..search.retrieve import encode_query
    from .scancontext import scan_context

    seq = KittiSequence(root, sequence)
    if not len(seq):
        raise InputError(f"{seq.velodyne_dir}: no scans")
    if seq.poses is None:
        raise InputError(f"{root}: sequence {sequence} has no poses; place recognition needs ground truth")
    if model is None:
        from ..codecs.recnet.engine import model_for_sensor
        from ..sensor import get_sensor

        model = model_for_sensor(get_sensor("kitti-hdl64"))
    prior = None
    if rate:
        from ..codecs.recnet.prior import pack_prior_latent, prior_for_model

        prior = prior_for_model(model)
        if prior is None:
            raise InputError(f"RecNet model {model.id} has no latent prior installed (--rate)")
    times = seq.scan_times if seq.scan_times is not None else seq.frames * 0.1
    cache = None
    if cache_dir:
        os.makedirs(cache_dir, exist_ok=True)
        cache = os.path.join(cache_dir, f"placerec-{sequence}-{_fingerprint(seq, model, rolls, bits, rate)}.npz")
        if os.path.exists(cache):
            try:
                z = np.load(cache)
                return Encoded(seq.frames, np.asarray(times), seq.poses, z["latents"], z["rolls"], z["rolls_px"],
                               z["sc"], {"cached": True})
            except (OSError, KeyError, ValueError):
                pass  # rebuild a damaged cache
    lats, rl, scs = [], [], []
    t_enc = t_sc = 0.0
    offs = None
    for scan in seq:
        t0 = time.perf_counter()
        img = project(scan.points[:, :3], model.sensor).range
        q = encode_query(model, img, rolls)
        if rate:
            params, blob = pack_prior_latent(q.latents[0], prior, rate)
            q.latents[0] = unpack_latent(params, blob)
        elif bits < 32:
            params, blob = pack_latent(q.latents[0], bits)
            q.latents[0] = unpack_latent(params, blob)
        t1 = time.perf_counter()
        scs.append(scan_context(scan.points))
        t_sc += time.perf_counter() - t1
        t_enc += t1 - t0
        lats.append(q.latents[0].astype(np.float32))
        rl.append(q.latents.astype(np.float16))
        offs = q.rolls_px
        if progress is not None:
            progress(1)
    enc = Encoded(seq.frames, np.asarray(times), seq.poses, np.stack(lats), np.stack(rl), offs, np.stack(scs),
                  {"cached": False, "recnet_encode_s": t_enc, "scancontext_s": t_sc})
    if cache:
        tmp = cache + ".tmp.npz"
        np.savez(tmp, latents=enc.latents, rolls=enc.rolls, rolls_px=enc.rolls_px, sc=enc.sc)
        os.replace(tmp, cache)
    return enc


# --------------------------------------------------------------------------- evaluation
def recnet_matrices(enc: Encoded, model, masks: dict, prefilter: int | None, progress=None, places=None):
    """Per protocol: rank-key matrix (tail ĉ for reranked candidates) and yaw matrix; tail
    scores are shared between protocols. With ``places`` (N×R×S place-code heights) and a
    learned descriptor tail, also the fused matrices and yaws of a search with place codes
    (the latent's candidates and the place code's nearest ring keys, :meth:`LatentDB.place_scores`),
    and the place similarity and descriptor cosine behind them (NaN where never reranked)."""
    from ..search.place import fused_score
    from ..search.retrieve import LatentDB, Query, col_px
    from ..search.scancontext import shift_to_yaw

    db = LatentDB.from_latents(model, enc.latents, places=places)
    n = len(enc.latents)
    tail = np.full((n, n), np.nan, np.float32)
    yaw = np.full((n, n), np.nan, np.float32)
    out = {p: np.full((n, n), -np.inf, np.float32) for p in masks}
    fuse = places is not None and db.learned
    fused = {p: np.full((n, n), -np.inf, np.float32) for p in masks} if fuse else None
    fz = np.full((n, n), np.nan, np.float32)
    fyaw = np.full((n, n), np.nan, np.float32)
    fsim = np.full((n, n), np.nan)
    fcos = np.full((n, n), np.nan)
    W = model.net.input_hw[1]
    cp = col_px(model.net)
    for i in range(n):
        rows = {p: m[i] for p, m in masks.items() if m[i].any()}
        if not rows:
            if progress is not None:
                progress(1)
            continue
        z = enc.rolls[i].astype(np.float32)
        z[0] = enc.latents[i]
        q = Query(z, enc.rolls_px, W, cp, place=None if places is None else places[i])
        pf, per = db.prefilter(q)
        for p, valid in rows.items():
            cand = np.flatnonzero(valid)
            if prefilter and prefilter < len(cand):
                sel = cand[np.argsort(-pf[cand], kind="stable")[: int(prefilter)]]
            else:
                sel = cand
            todo = sel[np.isnan(tail[i, sel])]
            if len(todo):
                sc, yw, _, _ = db.tail_scores(q, todo, per[todo])
                tail[i, todo] = sc
                yaw[i, todo] = yw
            row = out[p][i]
            row[cand] = pf[cand] - 4.0  # below every tail score
            row[sel] = tail[i, sel]
            if fuse:
                sel = np.union1d(sel, db._ring_top(q, cand))
                todo = sel[np.isnan(fz[i, sel])]
                if len(todo):  # as LatentDB.place_scores, keeping its parts
                    sim, shift, c = db.place_parts(q, todo)
                    fsim[i, todo], fcos[i, todo] = sim, c
                    fz[i, todo], fyaw[i, todo] = fused_score(sim, c), shift_to_yaw(shift)
                row = fused[p][i]
                row[cand] = pf[cand] - 4.0
                row[sel] = fz[i, sel]
        if progress is not None:
            progress(1)
    return out, tail, yaw, db, (fused, fz, fyaw, fsim, fcos)


def place_matrices(places: np.ndarray, masks: dict):
    """Per protocol: ĉ of the place codes alone on the candidates :class:`~reccodec.search.fused.PlaceDB`
    reranks (the nearest ring keys), the others −inf; and the yaw matrix."""
    from ..search.place import PLACE_CANDIDATES, place_int8, place_score, ring_nearest, ring_sums
    from .scancontext import sc_distance_matrix, shift_to_yaw

    d, sh = sc_distance_matrix(places, places)
    score = place_score(1.0 - d).astype(np.float32)
    sums = ring_sums(place_int8(places))
    out = {}
    for p, m in masks.items():
        S = np.full(m.shape, -np.inf, np.float32)
        for i in np.flatnonzero(m.any(axis=1)):
            cand = np.flatnonzero(m[i])
            sel = cand[ring_nearest(sums[cand], places[i], PLACE_CANDIDATES)]
            S[i, sel] = score[i, sel]
        out[p] = S
    return out, shift_to_yaw(sh)


def stored_places(sc: np.ndarray) -> np.ndarray:
    """Scan Context grids as a frame's place code holds them (int8 steps of ``place.STEP``)."""
    from ..search.place import STEP

    return (np.clip(np.rint(np.asarray(sc, np.float32) / STEP), -127, 127) * np.float32(STEP)).astype(np.float32)


def _pair_scores(enc, model, pairs, cache: np.ndarray, score, places=None) -> list[float]:
    """``score(query, entries)`` of each (query, entry) pair, one call per query, kept in ``cache``
    (N×N, NaN where not scored yet); the queries carry their place codes when ``places`` is given."""
    from ..search.retrieve import Query, col_px

    W, cp = model.net.input_hw[1], col_px(model.net)
    by_q: dict[int, list[int]] = {}
    for i, j in pairs:
        by_q.setdefault(int(i), []).append(int(j))
    for i, js in by_q.items():
        js = np.array(js)
        todo = js[np.isnan(cache[i, js])]
        if len(todo):
            z = enc.rolls[i].astype(np.float32)
            z[0] = enc.latents[i]
            cache[i, todo] = score(Query(z, enc.rolls_px, W, cp, place=None if places is None else places[i]), todo)
    return [float(cache[int(i), int(j)]) for i, j in pairs]


def run_eval(root: str, sequence: str = "00", protocols=PROTOCOLS, out_dir: str | None = None, *,
             prefilter: int | None = 48, rolls: int = 8, bits: int = 6, rate: int | None = None,
             map_seconds: float = 170.0,
             exclude_seconds: float = 30.0, exclude_frames: int = 100, threshold: float = 0.75,
             cache_dir: str | None = None, pairs: bool = True, model=None, progress=None, log=None,
             tail: str | None = "latest") -> dict:
    """Encode (cached) and evaluate RecNet and Scan Context on one sequence; writes
    ``placerec.json`` and PR / pair PNGs to ``out_dir`` when given."""
    from .scancontext import sc_distance_matrix, shift_to_yaw

    if model is None:
        from ..codecs.recnet.engine import model_for_sensor
        from ..sensor import get_sensor

        model = model_for_sensor(get_sensor("kitti-hdl64"))
    model.use_tail(tail)
    log = log or (lambda msg: None)
    if cache_dir is None and out_dir:
        cache_dir = os.path.join(out_dir, "cache")
    t0 = time.perf_counter()
    enc = encode_sequence(root, sequence, model, rolls, bits, cache_dir, progress, rate)
    t_enc = time.perf_counter() - t0
    n = len(enc.frames)
    pos3 = enc.poses[:, :3, 3]
    D = np.linalg.norm(pos3[:, None] - pos3[None], axis=2)
    masks = {p: protocol_mask(p, enc.times, enc.frames, map_seconds, exclude_seconds, exclude_frames)
             for p in protocols}
    log(f"encoded {n} scans in {t_enc:.1f} s{' (cache)' if enc.seconds.get('cached') else ''}; scoring")
    t1 = time.perf_counter()
    places = stored_places(enc.sc)
    rec_mats, tail, yaw, db, (fused, fz, fyaw, _, _) = recnet_matrices(enc, model, masks, prefilter, places=places)
    t_rec = time.perf_counter() - t1
    t2 = time.perf_counter()
    sc_dist, sc_shift = sc_distance_matrix(enc.sc, enc.sc)
    t_sc = time.perf_counter() - t2
    sc_score = 1.0 - sc_dist
    methods = [("recnet", rec_mats, yaw, threshold)]
    if fused is not None:  # the files' place codes (quantized Scan Context) fused with the latent descriptor
        methods.append(("recnet+place", fused, fyaw, threshold))
    methods.append(("place", *place_matrices(places, masks), threshold))  # as frames without a latent rank
    report = {
        "dataset": os.path.abspath(root), "sequence": sequence, "scans": n,
        "duration_s": float(enc.times.max() - enc.times.min()) if n else 0.0,
        "model": {"id": model.id, "sha256": model.sha256, "tail": model.tail_id},
        "settings": {"prefilter": prefilter, "rolls": rolls, "latent_bits": None if rate else bits, "rate": rate,
                     "map_seconds": map_seconds,
                     "exclude_seconds": exclude_seconds, "exclude_frames": exclude_frames,
                     "pos_radius_m": POS_RADIUS, "neg_radius_m": NEG_RADIUS, "threshold": threshold},
        "timing_s": {"encode": t_enc, "recnet_scoring": t_rec, "scancontext_scoring": t_sc},
        "protocols": {},
    }
    for p in protocols:
        lg = p == "logg3d"
        neg = NEG_RADIUS if lg else None
        entry = {}
        for name, S, Y, thr in [(k, M[p], y, t) for k, M, y, t in methods] + \
                [("scancontext", sc_score, shift_to_yaw(sc_shift), None)]:
            m = evaluate_matrix(S, D, masks[p], POS_RADIUS, neg, lg, thr)
            top = m.pop("_top", None)
            if top is not None:
                rows, col, _, td, has = top
                ok = td <= POS_RADIUS
                if ok.any():
                    err = [abs((float(Y[r, c]) - relative_yaw_deg(enc.poses[r], enc.poses[c]) + 180) % 360 - 180)
                           for r, c in zip(rows[ok], col[ok])]
                    m["yaw_error_deg_median"] = float(np.median(err))
                    m["yaw_error_deg_p90"] = float(np.percentile(err, 90))
            entry[name] = m
        entry["n_queries"] = entry["recnet"]["n_queries"]
        entry["n_revisit"] = entry["recnet"]["n_revisit"]
        report["protocols"][p] = entry
    if pairs:
        P, N, cross, _ = known_pairs(pos3, enc.frames)
        if P and N:
            allp = P + N
            scores = {"recnet": _pair_scores(enc, model, allp, tail, lambda q, t: db.tail_scores(q, t)[0])}
            if fused is not None:
                scores["recnet+place"] = _pair_scores(enc, model, allp, fz, lambda q, t: db.place_scores(q, t)[0],
                                                      places)
            scores["scancontext"] = [float(sc_score[i, j]) for i, j in allp]
            report["pairs"] = pairs_report(scores, P, N, D, cross)
            report["pairs"]["_scores"] = dict(scores, n_pos=len(P))
        else:
            report["pairs"] = {"n_pos": len(P), "n_neg": len(N), "note": "no positive or no negative pairs"}
    if out_dir:
        write_outputs(report, out_dir)
    report.get("pairs", {}).pop("_scores", None)
    return report


def write_outputs(report: dict, out_dir: str) -> list[str]:
    """``placerec.json``, ``pr_<protocol>.png`` and ``pairs.png`` in ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    written = []
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plots are optional (the bench extra); the JSON is always written
        plt = None
        report["plots"] = "matplotlib is not installed: no PNGs"
    for p, entry in report["protocols"].items():
        if plt is None or not entry.get("n_revisit"):
            continue
        fig, ax = plt.subplots(figsize=(5, 4))
        for name, style in (("recnet", "-"), ("recnet+place", "-."), ("place", ":"), ("scancontext", "--")):
            m = entry.get(name, {})
            if m.get("pr") and m.get("f1max") is not None:
                ax.plot(m["pr"]["recall"], m["pr"]["precision"], style,
                        label=f"{name} (F1max {m['f1max']:.3f}, R@1 {m['r1']:.3f})")
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_xlim(0, 1.02)
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{p} protocol, sequence {report['sequence']} ({entry['n_queries']} queries)")
        ax.legend(loc="lower left", fontsize=8)
        ax.grid(alpha=0.3)
        path = os.path.join(out_dir, f"pr_{p}.png")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    ps = report.get("pairs", {}).get("_scores")
    if ps and plt is not None:
        k = ps["n_pos"]
        names = [k for k in ("recnet", "recnet+place", "scancontext") if k in ps]
        fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.5))
        for ax, name in zip(axes, names):
            v = np.asarray(ps[name])
            bins = np.linspace(min(0.0, v.min()), 1.0, 31)
            ax.hist(v[:k], bins, alpha=0.6, density=True, label=f"≤ {POS_RADIUS:g} m (consecutive)")
            ax.hist(v[k:], bins, alpha=0.6, density=True, label=f"> {NEG_RADIUS:g} m")
            auc = report["pairs"][name]["auc"]
            ax.set_title(f"{name}: AUC {auc:.3f}" if auc is not None else name)
            ax.set_xlabel("score")
            ax.legend(fontsize=8)
        fig.tight_layout()
        path = os.path.join(out_dir, "pairs.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    js = os.path.join(out_dir, "placerec.json")
    clean = json.loads(json.dumps({k: v for k, v in report.items()}, default=_jsonable))
    clean.get("pairs", {}).pop("_scores", None)
    tmp = js + ".tmp"
    with open(tmp, "w") as f:
        json.dump(clean, f, indent=1)
    os.replace(tmp, js)
    written.append(js)
    return written


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(type(o).__name__)

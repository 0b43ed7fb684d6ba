"""The compact search (int8 prefilter, exact rescoring at the cut, vectorised alignment) returns
what the float32 formulation of the prefilter and the per-shift trace of the alignment return."""

import math

import numpy as np
import pytest

from conftest import FIXTURES

from reccodec.codecs.recnet.engine import model_for_sensor  # noqa: E402
from reccodec.projection import project  # noqa: E402
from reccodec.search import align, database, descriptors, types  # noqa: E402
from reccodec.search.database import LatentDB  # noqa: E402
from reccodec.search.descriptors import pooled_descriptor  # noqa: E402
from reccodec.search.encode import encode_query  # noqa: E402
from reccodec.search.types import Query  # noqa: E402
from reccodec.sensor import get_sensor  # noqa: E402
from reccodec.serve.livedb import LiveLatentDB  # noqa: E402

N = 700  # more than two sealed blocks of the live database, and an open one


@pytest.fixture(scope="module")
def setup():
    """The pooled prefilter and the paper's tail: the model's own tail, not a shipped descriptor
    tail (tests/test_descriptor_tail.py covers that path)."""
    model = model_for_sensor(get_sensor("kitti-hdl64"))
    model.use_tail(None)
    qs = []
    for p in sorted(FIXTURES.glob("kitti00_*.bin")):
        pts = np.fromfile(p, dtype=np.float32).reshape(-1, 4)[:, :3]
        qs.append(encode_query(model, project(pts, model.sensor).range, 8))
    rng = np.random.default_rng(0)
    base = np.concatenate([q.latents for q in qs])  # every roll of every scan: many near-ties
    idx = rng.integers(0, len(base), N)
    lat = base[idx] * rng.uniform(0.8, 1.2, (N, base.shape[1], 1)).astype(np.float32)
    lat += rng.normal(0, 0.3 * base.std(), lat.shape).astype(np.float32)
    db = LatentDB.from_latents(model, lat)
    live = LiveLatentDB(model)
    for z in lat:
        live.add(z)
    one = [Query(q.latents[:1], q.rolls_px[:1], q.width, q.col_px) for q in qs]
    yield model, db, live, qs + one
    model.use_tail("latest")


def _ref_shift(q, d, T):
    """The alignment as first written: one trace of the Gram matrix per shift."""
    qc, dc = q - q.mean(axis=2, keepdims=True), d - d.mean(axis=2, keepdims=True)
    G = np.matmul(qc.transpose(0, 2, 1), dc)
    W = q.shape[2]
    nq = np.concatenate([np.zeros((len(q), 1)), np.cumsum((qc * qc).sum(axis=1), axis=1)], axis=1)
    nd = np.concatenate([np.zeros((len(d), 1)), np.cumsum((dc * dc).sum(axis=1), axis=1)], axis=1)
    T = int(min(T, W - 8))
    best, arg = np.full(len(q), -np.inf), np.zeros(len(q), np.int64)
    for t in sorted(range(-T, T + 1), key=lambda v: (abs(v), v)):
        lo, hi = max(0, t), min(W, W + t)
        c = np.trace(G, offset=-t, axis1=1, axis2=2) / np.maximum(
            np.sqrt((nq[:, hi] - nq[:, lo]) * (nd[:, hi - t] - nd[:, lo - t])), 1e-12)
        upd = c > best
        best[upd], arg[upd] = c[upd], t
    return arg


def _reference(model, lat16, q, k, prefilter=database.DEFAULT_PREFILTER, subset=None):
    """float32 prefilter over every entry (or only ``subset``, standardised over all), then the
    tail on its top ``prefilter`` (one roll each)."""
    import torch

    d = pooled_descriptor(lat16)
    mu, sd = d.mean(axis=0), d.std(axis=0)
    sd = np.where(sd > 1e-6 * max(float(sd.max()), 1e-12), sd, max(float(sd.max()), 1.0))

    def unit(x):
        x = (x - mu) / sd
        return (x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)).astype(np.float32)

    per = unit(d) @ unit(pooled_descriptor(q.latents)).T
    pf = per.max(axis=1)
    if subset is not None:
        pf = np.where(np.isin(np.arange(len(pf)), subset), pf, -np.inf)
    sel = np.argsort(-pf, kind="stable")[:prefilter]
    R = len(q.latents)
    T = int(math.ceil(q.width / (R * q.col_px) / 2)) + 1 if R > 1 else 12
    roll = np.argmax(per[sel], axis=1)
    dl = lat16[sel].astype(np.float32)
    ql = q.latents[roll]
    t = _ref_shift(ql, dl, T)
    W = dl.shape[2]
    cols = np.arange(W)[None] + t[:, None]
    a = np.take_along_axis(ql, np.clip(cols, 0, W - 1)[:, None, :].repeat(ql.shape[1], 1), axis=2)
    a = np.where(((cols >= 0) & (cols < W))[:, None, :], a, dl)
    with torch.inference_mode():
        sc = model.net.tail(torch.from_numpy(a)[:, :, None, :], torch.from_numpy(dl)[:, :, None, :]).numpy()
    yaw = align.wrap_deg((q.col_px * t - q.rolls_px[roll]) * 360.0 / q.width)
    order = np.argsort(-sc, kind="stable")[:k]
    return sel[order], sc[order], yaw[order], pf[sel[order]]


@pytest.mark.parametrize("which", ["db", "live"])
def test_top_k_as_float32_reference(setup, which):
    model, db, live, queries = setup
    store = db if which == "db" else live
    lat16 = db.latents
    for q in queries:
        idx, sc, yaw, pf = _reference(model, lat16, q, k=10)
        got = store.search(q, k=10)
        assert [m.index for m in got] == idx.tolist()
        np.testing.assert_allclose([m.score for m in got], sc, atol=1e-5)
        np.testing.assert_allclose([m.yaw_deg for m in got], yaw, atol=1e-6)
        np.testing.assert_allclose([m.prefilter for m in got], pf, atol=1e-5)


def test_int8_prefilter_within_its_error_bound(setup):
    model, db, live, queries = setup
    for q in queries:
        approx = db.prefilter(q)[1]
        exact = db.exact_prefilter(q, np.arange(N))[1]
        err = db.prefilter_error(q)
        gap = np.abs(approx - exact).max(axis=1)
        assert gap.max() > 0  # really quantised
        assert (gap <= err).all()  # the 8σ bound holds
        assert np.median(gap) < err.min() / 4 and err.max() < 5e-3  # and is not a vacuous one


def test_live_prefilter_is_the_float32_one(setup):
    model, db, live, queries = setup
    for q in queries[:4]:
        np.testing.assert_allclose(live.prefilter(q)[1], db.exact_prefilter(q, np.arange(N))[1], atol=2e-6)
        sub = np.array([5, 77, 300, 699])
        got = live.prefilter(q, sub)[0]
        assert np.isnan(np.delete(got, sub)).all() and np.isfinite(got[sub]).all()


def _coarse_reference(lat16, q, keep):
    """Channel means, standardised over the database, cosine with the query's rolls (max)."""
    c = lat16.astype(np.float32).mean(axis=2).astype(np.float64)
    mu, sd = c.mean(axis=0), c.std(axis=0)
    u = (c - mu) / sd
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = (q.latents.mean(axis=2) - mu) / sd
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    s = (u @ v.T).max(axis=1)
    return np.sort(np.argsort(-s, kind="stable")[:keep])


@pytest.mark.parametrize("which", ["db", "live"])
def test_coarse_pass_keeps_the_nearest_channel_means(setup, which):
    model, db, live, queries = setup
    store = db if which == "db" else live
    lat16 = db.latents
    for q in queries[:6]:
        got = store.coarse_top(q, np.arange(N), 150)
        ref = _coarse_reference(lat16, q, 150)
        assert len(got) == 150 and len(np.intersect1d(got, ref)) >= 149  # float32 near-ties at the cut


def test_coarse_pass_on_a_large_map(setup, monkeypatch):
    """Past ``coarse_keep`` candidates only the coarse pass's best go on: both databases agree,
    and the result is the float32 reference run on that subset."""
    model, db, live, queries = setup
    db.coarse_keep = live.coarse_keep = 400
    try:
        lat16 = db.latents
        changed = 0
        for q in queries:
            a = db.search(q, k=10)
            b = live.search(q, k=10)
            assert [m.index for m in a] == [m.index for m in b]
            keep = db.coarse_top(q, np.arange(N), 400)
            idx, sc, _, _ = _reference(model, lat16, q, k=10, subset=keep)
            assert [m.index for m in a] == idx.tolist()
            np.testing.assert_allclose([m.score for m in a], sc, atol=1e-5)
            full = _reference(model, lat16, q, k=10)[0]
            changed += int(idx.tolist() != full.tolist())
        assert changed < len(queries)  # the cut rarely reaches the top ten
    finally:
        db.coarse_keep = live.coarse_keep = database.COARSE_KEEP


def test_vectorised_shift_as_trace(setup):
    _, db, _, queries = setup
    rng = np.random.default_rng(1)
    d = db.latents[rng.integers(0, N, 40)].astype(np.float32)
    for q in queries[:3]:
        qq = q.latents[rng.integers(0, len(q.latents), 40)]
        assert align.best_shift(qq, d, 12).tolist() == _ref_shift(qq, d, 12).tolist()


def test_int8_products_exact_without_the_quantized_kernel(setup, monkeypatch):
    _, db, _, queries = setup
    from reccodec.search import descriptors

    before = db.prefilter(queries[0])[1]
    monkeypatch.setattr(descriptors, "_FAST", [False])
    assert np.array_equal(db.prefilter(queries[0])[1], before)


def test_split_query_products_are_exact_integer_sums():
    from reccodec.search import descriptors

    rng = np.random.default_rng(3)
    rows = rng.integers(-127, 128, (700, 4096)).astype(np.int8)
    w = rng.normal(size=(4096, 3))
    q, s = descriptors._split_query(w)
    assert np.abs(q).max() <= 63
    back = (q[:, :3] + q[:, 3:6] / 127 + q[:, 6:] / 127**2) * s
    assert np.abs(back - w).max() <= np.abs(w).max() / 63 * 0.5 / 127**2 * 1.001  # ~20 bits
    exact = (rows.astype(np.float64) @ q.astype(np.float64)).astype(np.float32)
    np.testing.assert_array_equal(descriptors.PackedRows(rows).mm(q), exact)


def test_live_search_excluding_an_entry(setup):
    model, db, live, queries = setup
    cand = np.ones(N, bool)
    q = queries[0]
    top = live.search(q, k=1)[0].index
    cand[top] = False
    a = [m.index for m in live.search(q, k=5, candidates=cand)]
    b = [m.index for m in db.search(q, k=5, candidates=cand)]
    assert top not in a and a == b


def test_live_database_holds_no_descriptors_in_memory(setup):
    model, db, _, queries = setup
    built = []
    live = LiveLatentDB(model, entry_of=lambda i: built.append(i) or types.Entry(f"e{i}", i))
    lat = db.latents
    for z in lat:
        live.add(z)
    assert live.memory_bytes() == 0 and len(live.entries) == len(lat) and built == []  # nothing held per entry
    np.testing.assert_array_equal(live.latents[[3, 600]], lat[[3, 600]])  # the scratch file gives them back
    ref = db.coarse_top(queries[0], np.arange(N), 150)  # coarse rows read back from their own scratch file
    assert len(np.intersect1d(live.coarse_top(queries[0], np.arange(N), 150), ref)) >= 149
    got = live.search(queries[0], k=3)
    assert [m.entry.path for m in got] == [f"e{m.index}" for m in got] and sorted(built) == sorted(m.index for m in got)
    assert live.memory_bytes() == 4 * len(lat)  # once searched: the coarse rows' cached norms
    live.close()


def test_full_scoring_ranks_rolls_by_float32(setup):
    _, db, _, queries = setup
    q = queries[0]
    s = db.score(q, prefilter=0)
    exact = db.exact_prefilter(q, np.arange(N))[0]
    np.testing.assert_allclose(s.prefilter, exact, atol=1e-6)


def test_prefilter_descriptors_are_float16_values_so_half_storage_is_lossless(setup):
    _, db, live, _ = setup
    d = pooled_descriptor(db.latents[:64])
    assert d.dtype == np.float32 and np.array_equal(d.astype(np.float16).astype(np.float32), d)
    np.testing.assert_array_equal(live.raw_descriptors(np.arange(64)), d)  # the scratch file's float16 copy
    coarse = descriptors.CoarseIndex.describe(db.latents[:64])
    assert np.array_equal(coarse.astype(np.float16).astype(np.float32), coarse)

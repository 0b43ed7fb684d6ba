"""Learned descriptor tails: ĉ = σ(a·⟨H(β1), H(β2)⟩ + b), shipped next to a RecNet model."""

import json
import shutil

import numpy as np
import pytest
import torch

from reccodec.codecs.recnet import engine
from reccodec.codecs.recnet.engine import model_for_sensor, save_tail, shipped_tail
from reccodec.learn.model import DescriptorHead, DescriptorTail
from reccodec.search.retrieve import LatentDB, Query, col_px
from reccodec.sensor import get_sensor


def _tail(seed=0, a=12.0, b=-6.0):
    torch.manual_seed(seed)
    head = DescriptorHead(256, hidden=32, dim=24)
    with torch.no_grad():
        head.mu.normal_()
        head.sd.uniform_(0.5, 2.0)
    return DescriptorTail(head, a, b).eval()


def _latents(n, seed=1):
    return np.random.default_rng(seed).normal(size=(n, 256, 64)).astype(np.float32)


def test_head_gives_unit_descriptors_and_tail_is_symmetric():
    t = _tail()
    z = torch.from_numpy(_latents(5))
    with torch.inference_mode():
        e = t.embed(z)
        assert e.shape == (5, 24)
        assert torch.allclose(e.norm(dim=1), torch.ones(5), atol=1e-5)
        assert torch.allclose(t.embed(z[:, :, None, :]), e)  # B×C×1×W, as the paper's tail takes
        c = t(z, z.flip(0))
        assert torch.allclose(c, t(z.flip(0), z))
        assert torch.allclose(t(z, z), torch.sigmoid(torch.tensor(12.0 - 6.0)).expand(5), atol=1e-5)
        assert ((c > 0) & (c < 1)).all()


@pytest.fixture()
def model(tmp_path, monkeypatch):
    """The shipped model with a descriptor tail file as its newest tail."""
    m = model_for_sensor(get_sensor("kitti-hdl64"))
    for p in engine.WEIGHTS_DIR.iterdir():
        if not p.name.startswith("tail-"):
            shutil.copy(p, tmp_path / p.name)
    t = _tail()
    path = save_tail(t, m, "tail-test-desc", {"kind": "descriptor", "head": {"hidden": 32, "dim": 24, "kernel": 3}},
                     tmp_path)
    monkeypatch.setattr(engine, "WEIGHTS_DIR", tmp_path)
    m.use_tail(None)
    m.use_tail("latest")
    yield m, t, path
    m.use_tail(None)
    m.use_tail("latest")


def test_descriptor_tail_file_loads(model):
    m, t, path = model
    tid, arrays, meta = shipped_tail(m)
    assert tid == "tail-test-desc" and meta["kind"] == "descriptor" and path.name.startswith(tid)
    assert isinstance(m.net.tail, DescriptorTail) and m.tail_id == "tail-test-desc"
    z = torch.from_numpy(_latents(3))
    with torch.inference_mode():  # weights round to float16 in the file
        assert torch.allclose(m.net.tail.embed(z), t.embed(z), atol=2e-2)


def _query(m, z):
    offs = np.arange(len(z)) * (m.net.input_hw[1] // len(z))
    return Query(z, offs, m.net.input_hw[1], col_px(m.net))


def test_database_scores_by_calibrated_cosine(model):
    m, _, _ = model
    lat = _latents(40)
    db = LatentDB.from_latents(m, lat)
    assert db.learned
    rng = np.random.default_rng(5)
    z = np.stack([lat[7] + 0.05 * rng.normal(size=lat[7].shape), lat[3]]).astype(np.float32)
    q = _query(m, z)
    tail = m.net.tail
    with torch.inference_mode():
        e = tail.embed(torch.from_numpy(db.latents.astype(np.float32))).numpy()
        eq = tail.embed(torch.from_numpy(z)).numpy()
    cos = (eq @ e.T).max(axis=0)
    pf, per = db.prefilter(q)
    assert np.abs(pf - cos).max() < 2e-2  # int8 rows of float16 descriptors
    s = db.score(q, prefilter=5)
    sel = np.flatnonzero(~np.isnan(s.score))
    assert len(sel) == 5 and {3, 7} <= set(sel.tolist())
    with torch.inference_mode():
        want = tail.score(torch.from_numpy(cos[sel].astype(np.float32))).numpy()
    assert np.abs(s.score[sel] - want).max() < 5e-3
    best = db.search(q, k=2)
    assert {b.index for b in best} == {3, 7}
    assert best[0].score >= best[1].score


def test_learned_database_skips_the_coarse_pass(model, monkeypatch):
    m, _, _ = model
    db = LatentDB.from_latents(m, _latents(30))
    db.coarse_keep = 4
    monkeypatch.setattr(LatentDB, "coarse_top", lambda *a, **k: pytest.fail("coarse pass on a learned descriptor"))
    q = _query(m, _latents(1, seed=9))
    assert len(db.search(q, k=3, prefilter=2)) == 3


def test_live_database_matches(model, tmp_path):
    from reccodec.serve.livedb import LiveLatentDB

    m, _, _ = model
    lat = _latents(25)
    ref = LatentDB.from_latents(m, lat)
    live = LiveLatentDB(m, spill_dir=str(tmp_path))
    try:
        for z in lat:
            live.add(z)
        q = _query(m, _latents(2, seed=4))
        a, b = ref.score(q, prefilter=6), live.score(q, prefilter=6)
        assert np.array_equal(np.isnan(a.score), np.isnan(b.score))
        ok = ~np.isnan(a.score)
        assert np.abs(a.score[ok] - b.score[ok]).max() < 5e-3
    finally:
        live.close()


def test_shipped_descriptor_tail_on_real_scans():
    """The shipped tail on the real KITTI fixtures (never trained on): each scan, turned by 0/90/180°,
    moved 0.5 m and thinned by 20 %, scores ĉ ≥ 0.75 (the paper's ≈ 3 m operating point) against itself
    with the right yaw, and below 0.5 (well under that operating point) against the other two places."""
    from conftest import FIXTURES
    from test_retrieve import _rot, _yaw_err

    from reccodec.search.retrieve import query_from_points

    m = model_for_sensor(get_sensor("kitti-hdl64"))
    m.use_tail("latest")
    assert isinstance(m.net.tail, DescriptorTail) and m.tail_id.startswith("tail-recnet-kitti-v1-")
    pts = [np.fromfile(FIXTURES / f"kitti00_{n:06d}.bin", np.float32).reshape(-1, 4)[:, :3] for n in (0, 90, 199)]
    db = LatentDB.from_latents(m, np.stack([query_from_points(m, p, rolls=1).latents[0] for p in pts]))
    for i, p in enumerate(pts):
        for deg in (0.0, 90.0, 180.0):
            s = db.score(query_from_points(m, _rot(p, deg, t=(0.5, 0.2, 0.0), drop=0.2, seed=1)), prefilter=0)
            assert s.score[i] >= 0.75
            assert np.delete(s.score, i).max() < 0.5
            assert _yaw_err(s.yaw_deg[i], -deg) <= 12.0


def test_train_head_resumes_exports_and_scores_as_queries(tmp_path):
    """A few steps on a tiny drive (three places, each revisited turned): the checkpoint resumes,
    the export loads as the model's descriptor tail, and the training scores are the query's."""
    from test_placerec import _pose, _pts, _rot, _write_kitti

    from reccodec.learn.train_head import HeadConfig, drive_scores, export_head, load_drive, train_head

    base = [_pts(n) for n in (0, 90, 199)]
    scans = base + [np.hstack([_rot(p, -deg), p[:, 3:]]) for p, deg in zip(base, (180, 0, 90))]
    poses = [_pose(0, 0), _pose(200, 0), _pose(400, 0), _pose(0.5, 180), _pose(200.5, 0), _pose(400.5, 90)]
    _write_kitti(tmp_path / "drive", scans, poses, [0, 1, 2, 40, 41, 42])
    m = model_for_sensor(get_sensor("kitti-hdl64"))
    m.use_tail(None)
    try:
        root, cache, out = str(tmp_path / "drive"), str(tmp_path / "cache"), str(tmp_path / "h.pt")
        cfg = dict(steps=4, batch=4, rand=2, hidden=16, dim=16, mine_every=2, val_every=2)
        logs = []
        train_head(HeadConfig([root], [root], out, cache, **cfg), m, progress=logs.append)
        ck = torch.load(out, weights_only=False)
        assert ck["step"] == 4 and [e["step"] for e in ck["log"]] == [2, 4]
        cfg["steps"] = 6
        train_head(HeadConfig([root], [root], out, cache, **cfg), m, progress=logs.append)
        assert "resumed at step 4" in logs and torch.load(out, weights_only=False)["step"] == 6
        path = export_head(out, m, "tail-test-head", [root], cache, tmp_path)
        assert path.parent == tmp_path and path.name.startswith("tail-test-head-")
        meta = json.loads(str(np.load(path)["__meta__"]))
        assert meta["kind"] == "descriptor" and meta["config"]["drives"] == ["drive"] and str(tmp_path) not in str(meta)
        assert all(np.isfinite(meta["calib"]))
        # training scores = the database's learned prefilter of each scan's rolls
        head = DescriptorHead(256, 16, 16)
        head.load_state_dict(torch.load(out, weights_only=False)["head"])
        head.eval()
        d = load_drive(root, m, cache)
        S = drive_scores(head, d)
        tail = DescriptorTail(head).eval()
        m.net.tail = tail
        db = LatentDB.from_latents(m, d["db"])
        for i in range(len(S)):
            q = Query(d["rolls"][i].astype(np.float32), np.rint(np.arange(8) * 112.5).astype(np.int64), 900, col_px(m.net))
            np.testing.assert_allclose(db.exact_prefilter(q, np.arange(len(S)))[0], S[i], atol=2e-3)
    finally:
        m.use_tail(None)
        m.use_tail("latest")

"""Scan Context and the place-recognition protocols (metrics on known score matrices)."""

import json

import numpy as np
import pytest

from conftest import FIXTURES

from reccodec.eval.placerec import evaluate_matrix, known_pairs, pr_curve, protocol_mask, roc_auc, segments
from reccodec.eval.scancontext import (RINGS, SECTORS, ScanContextDB, ring_key, scan_context, sc_distance,
                                  sc_distance_matrix)


def _pts(n):
    return np.fromfile(FIXTURES / f"kitti00_{n:06d}.bin", dtype=np.float32).reshape(-1, 4)


def _rot(pts, deg):
    a = np.radians(deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return (pts[:, :3].astype(np.float64) @ R.T).astype(np.float32)


# --------------------------------------------------------------------------- Scan Context
def test_scan_context_shape_and_values():
    p = _pts(0)
    sc = scan_context(p)
    assert sc.shape == (RINGS, SECTORS) == (20, 60) and sc.dtype == np.float32
    assert (sc != 0).mean() > 0.3  # many cells see a return
    assert sc.max() <= p[:, 2].max() + 2.0 + 1e-4
    assert ring_key(sc).shape == (20,)
    # points beyond 80 m are ignored
    far = np.array([[100.0, 0.0, 5.0]], np.float32)
    assert np.array_equal(scan_context(np.vstack([p[:, :3], far])), sc)
    assert not scan_context(np.zeros((0, 3))).any()


@pytest.mark.parametrize("k", [0, 7, 30, -13])
def test_scan_context_shift_invariance(k):
    p = _pts(90)
    a = scan_context(p)
    b = scan_context(_rot(p, 6.0 * k))  # points turned by k sectors
    assert np.mean(np.roll(a, k, axis=1) == b) > 0.98  # (a few points sit on sector edges)
    dist, shift = sc_distance(b, a)
    assert dist < 0.02 and shift == k % SECTORS
    # distinct places are far apart
    assert sc_distance(a, scan_context(_pts(199)))[0] > 0.2


def test_scan_context_db_ring_key_and_yaw():
    descs = [scan_context(_pts(n)) for n in (0, 90, 199)]
    db = ScanContextDB(np.stack(descs))
    q = scan_context(_rot(_pts(90), 90.0))  # points turned +90°: the sensor turned −90°
    for rc in (None, 2):
        (i, d, yaw), *_ = db.search(q, k=3, ring_candidates=rc)
        assert i == 1 and d < 0.05 and abs(yaw + 90.0) < 1e-6
    D, S = sc_distance_matrix(np.stack(descs), np.stack(descs))
    assert D.shape == (3, 3) and np.allclose(np.diag(D), 0, atol=1e-5)


def test_sc_distance_matrix_matches_brute_force():
    rng = np.random.default_rng(0)
    A = np.abs(rng.normal(size=(3, RINGS, SECTORS))).astype(np.float32)
    B = np.abs(rng.normal(size=(4, RINGS, SECTORS))).astype(np.float32)
    A[:, :, rng.random(SECTORS) < 0.2] = 0  # empty columns
    B[1, :, 5:20] = 0
    D, S = sc_distance_matrix(A, B)

    def brute(a, b):
        best = (np.inf, 0)
        for s in range(SECTORS):
            rb = np.roll(b, s, axis=1)
            na, nb = np.linalg.norm(a, axis=0), np.linalg.norm(rb, axis=0)
            ok = (na > 0) & (nb > 0)
            d = 1 - ((a * rb).sum(0)[ok] / (na * nb)[ok]).mean()
            if d < best[0] - 1e-9:
                best = (d, s)
        return best

    for i in range(3):
        for j in range(4):
            d, s = brute(A[i], B[j])
            assert D[i, j] == pytest.approx(d, abs=1e-5) and S[i, j] == s


# --------------------------------------------------------------------------- protocol metrics
def _synthetic():
    """4 queries × 200 candidates. q0: top-1 right (0.9); q1: top-1 at 50 m (0.8), right one
    2nd (0.5); q2: top-1 right (0.6); q3: no revisit, top-1 at 10 m (0.7)."""
    M = 200
    S = np.full((4, M), 0.1)
    D = np.full((4, M), 100.0)
    S[0, 3], D[0, 3] = 0.9, 1.0
    S[1, 4], D[1, 4] = 0.8, 50.0
    S[1, 5], D[1, 5] = 0.5, 2.0
    S[2, 6], D[2, 6] = 0.6, 2.5
    S[3, 7], D[3, 7] = 0.7, 10.0
    return S, D, np.ones((4, M), bool)


def test_metrics_paper_style():
    S, D, V = _synthetic()
    m = evaluate_matrix(S, D, V)
    assert m["n_queries"] == 4 and m["n_revisit"] == 3
    assert m["r1"] == pytest.approx(2 / 3)
    assert m["r1pct"] == pytest.approx(1.0)  # 1 % of 200 = top 2: q1's right match is 2nd
    # thresholds 0.9: P 1, R 1/3; 0.8: 1/2, 1/3; 0.7: 1/3, 1/3; 0.6: 2/4, 2/3 -> F1 4/7
    assert m["f1max"] == pytest.approx(4 / 7)
    assert m["f1max_threshold"] == pytest.approx(0.6)
    assert m["pr"]["threshold"] == pytest.approx([0.9, 0.8, 0.7, 0.6])
    assert m["pr"]["precision"] == pytest.approx([1, 1 / 2, 1 / 3, 2 / 4])
    assert m["pr"]["recall"] == pytest.approx([1 / 3, 1 / 3, 1 / 3, 2 / 3])


def test_metrics_logg3d_style():
    S, D, V = _synthetic()
    m = evaluate_matrix(S, D, V, neg=20.0, logg3d=True, threshold=0.75)
    # q3's top-1 at 10 m is neither TP nor FP; 0.6: TP 2, FP 1, FN 0 -> P 2/3, R 1, F1 0.8
    assert m["f1max"] == pytest.approx(0.8)
    at = m["at_threshold"]  # ĉ ≥ 0.75: q0 TP, q1 FP, q2 FN
    assert (at["tp"], at["fp"]) == (1, 1)
    assert at["precision"] == pytest.approx(0.5) and at["recall"] == pytest.approx(0.5)


def test_metrics_masks_and_empty():
    S, D, V = _synthetic()
    V = V.copy()
    V[0] = False  # q0 has no candidates: not a query
    V[1, 4] = False  # hide q1's wrong top-1
    m = evaluate_matrix(S, D, V)
    assert m["n_queries"] == 3 and m["n_revisit"] == 2 and m["r1"] == pytest.approx(1.0)
    none = evaluate_matrix(S, D, np.zeros_like(V))
    assert none["n_queries"] == 0 and none["f1max"] is None and none["r1"] is None and "note" in none
    far = evaluate_matrix(S, np.full_like(D, 100.0), V)
    assert far["n_revisit"] == 0 and far["r1"] is None and far["f1max"] is None
    assert pr_curve([], [], [])["f1max"] is None


def test_protocol_masks():
    t = np.arange(0, 300, 10.0)  # 30 scans, 10 s apart
    f = np.arange(0, 3000, 100)
    paper = protocol_mask("paper", t, f)
    assert not paper[:17].any() and paper[17:, :17].all() and not paper[:, 17:].any()
    lg = protocol_mask("logg3d", t, f)
    assert lg[10, 7] and not lg[10, 8] and not lg[2].any()
    ot = protocol_mask("ot", t, f, exclude_frames=250)
    assert ot[10, 7] and not ot[10, 8]
    with pytest.raises(Exception):
        protocol_mask("nope", t, f)


def test_auc_and_pairs():
    assert roc_auc([0.9, 0.8], [0.1, 0.2]) == 1.0
    assert roc_auc([0.1], [0.9]) == 0.0
    assert roc_auc([0.5], [0.5]) == 0.5
    assert roc_auc([], [0.5]) is None
    frames = np.array([0, 1, 2, 3, 50, 51])
    assert segments(frames).tolist() == [0, 0, 0, 0, 1, 1]
    pos = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [100, 0, 0], [101, 0, 0]], float)
    P, N, cross, D = known_pairs(pos, frames)
    assert P == [(1, 0), (2, 1), (3, 2), (5, 4)]
    assert len(N) == 8 and all(cross)


# --------------------------------------------------------------------------- eval-pr end to end
def _write_kitti(root, scans, poses, times):
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for i, p in enumerate(scans):
        np.asarray(p, np.float32).tofile(seq / "velodyne" / f"{i:06d}.bin")
    (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    (seq / "times.txt").write_text("".join(f"{t:.6f}\n" for t in times))
    (root / "poses").mkdir()
    (root / "poses" / "00.txt").write_text("".join(" ".join(f"{v:.9f}" for v in T[:3].ravel()) + "\n" for T in poses))


def _pose(x, yaw_deg):
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[0, 3] = x
    return T


def test_eval_pr_cli_on_tiny_drive(tmp_path):
    import torch  # noqa: F401
    from click.testing import CliRunner

    from reccodec.cli.evalpr_cmd import evalpr_cmd

    base = {n: _pts(n) for n in (0, 90, 199)}
    rng = np.random.default_rng(0)

    def revisit(p, deg):  # the scanner turned by deg, moved 0.5 m, 10 % points lost
        q = _rot(p, -deg) + np.float32([0.3, 0.4, 0.0])
        return np.hstack([q, p[:, 3:]])[rng.random(len(p)) > 0.1]

    scans = [base[0], base[90], base[199], revisit(base[0], 180), revisit(base[90], 0), revisit(base[199], 90)]
    poses = [_pose(0, 0), _pose(200, 0), _pose(400, 0), _pose(0.5, 180), _pose(200.5, 0), _pose(400.5, 90)]
    _write_kitti(tmp_path / "kitti", scans, poses, [0, 1, 2, 40, 41, 42])
    out = tmp_path / "out"
    r = CliRunner().invoke(evalpr_cmd, [str(tmp_path / "kitti"), "--out", str(out), "-q", "--map-seconds", "10",
                                        "--exclude-frames", "2"])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "placerec.json").read_text())
    for p in ("paper", "logg3d", "ot"):
        e = rep["protocols"][p]
        assert e["n_queries"] == 3 and e["n_revisit"] == 3
        for name in ("recnet", "scancontext"):
            assert e[name]["r1"] == 1.0 and e[name]["f1max"] == 1.0
        assert e["recnet"]["yaw_error_deg_median"] <= 12.0
    assert (out / "pr_paper.png").stat().st_size > 1000
    assert rep["pairs"]["n_pos"] == 0 and "note" in rep["pairs"]  # no consecutive scans within 3 m
    assert "F1max" in r.output and "recnet" in r.output
    # the latent cache is reused
    r2 = CliRunner().invoke(evalpr_cmd, [str(tmp_path / "kitti"), "--out", str(out), "-q", "--json",
                                         "--protocol", "ot", "--exclude-frames", "2"])
    assert r2.exit_code == 0 and list(json.loads(r2.stdout)["protocols"]) == ["ot"]
    bad = CliRunner().invoke(evalpr_cmd, [str(tmp_path / "nowhere")])
    assert bad.exit_code == 1 and "no such directory" in bad.output

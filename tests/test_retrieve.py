"""Latent retrieval: header-only database, yaw search, the ``query`` command."""

import io
import json

import numpy as np
import pytest

from conftest import FIXTURES

from reccodec import api  # noqa: E402
from reccodec import container  # noqa: E402
from reccodec.codecs.recnet.engine import model_for_sensor  # noqa: E402
from reccodec.search.retrieve import LatentDB, best_shift, query_from_points, query_from_rec  # noqa: E402
from reccodec.sensor import get_sensor  # noqa: E402

SCANS = {n: FIXTURES / f"kitti00_{n:06d}.bin" for n in (0, 90, 199)}


def _pts(n):
    return np.fromfile(SCANS[n], dtype=np.float32).reshape(-1, 4)[:, :3]


def _rot(pts, deg, t=(0.0, 0.0, 0.0), drop=0.0, seed=0):
    a = np.radians(deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], np.float32)
    out = pts @ R.T + np.asarray(t, np.float32)
    if drop:
        keep = np.random.default_rng(seed).random(len(out)) >= drop
        out = out[keep]
    return out.astype(np.float32)


def _pose(x, y=0.0, yaw_deg=0.0):
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[0, 3], T[1, 3] = x, y
    return T


def _yaw_err(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.fixture(scope="module")
def model():
    return model_for_sensor(get_sensor("kitti-hdl64"))


@pytest.fixture(scope="module")
def db_dir(tmp_path_factory):
    """Range-codec .rec files of the three fixtures (with poses), yaw-rotated distractors, and a
    recnet-codec archive whose poses live only in its index."""
    d = tmp_path_factory.mktemp("db")
    files = {}
    for n, x in ((0, 0.0), (90, 80.0), (199, 300.0)):
        data = api.compress(_pts(n), codec="range", sensor="kitti-hdl64", meta={"pose": _pose(x).ravel().tolist()})
        p = d / f"scan{n:03d}.rec"
        p.write_bytes(data)
        files[n] = p
    buf = io.BytesIO()
    w = container.ArchiveWriter(buf, meta={"sequence": "t"})
    for k, (n, deg) in enumerate(((90, 180.0), (199, 180.0), (90, 90.0), (199, -90.0))):
        fr, _ = container.unpack_frame(api.compress(_rot(_pts(n), deg), codec="recnet", sensor="kitti-hdl64"))
        w.add(fr.header, fr.payload, {"pose": _pose(1000.0 + 50 * k).ravel().tolist(), "timestamp": float(k)})
    w.close()
    (d / "sub").mkdir()
    (d / "sub" / "distractors.rec").write_bytes(buf.getvalue())
    return d, files


def test_db_reads_headers_only(db_dir, monkeypatch):
    d, _ = db_dir
    import reccodec.api.decode
    import reccodec.codecs.range.predictive
    import reccodec.codecs.recnet.engine

    def boom(*a, **k):
        raise AssertionError("geometry decoded")

    monkeypatch.setattr(reccodec.codecs.range.predictive, "decode_image", boom)
    monkeypatch.setattr(reccodec.api.decode, "decompress", boom)
    monkeypatch.setattr(api, "decompress", boom)
    monkeypatch.setattr(reccodec.codecs.recnet.engine.ShippedModel, "decode", boom)

    counted = {"n": 0}
    real_open = open

    class Counting(io.FileIO):
        def read(self, n=-1):
            b = super().read(n)
            counted["n"] += len(b)
            return b

    def counting_open(path, mode="r", *a, **k):
        if mode == "rb":
            return io.BufferedReader(Counting(path, "rb"), buffer_size=64)
        return real_open(path, mode, *a, **k)

    monkeypatch.setattr(container, "open", counting_open, raising=False)
    db = LatentDB.from_paths([d])
    assert len(db) == 7 and not db.errors and not db.skipped
    assert db.latents.shape == (7, 256, 64)
    # range payloads (the geometry) are never read; recnet payloads are the latents
    total = range_payload = 0
    for p in sorted(d.rglob("*.rec")):
        with container.RecFile.open(p) as rf:
            total += rf.size
            range_payload += sum(f.payload_length for f in rf.frames if f.header["codec"] == "range")
    assert range_payload > 20000
    assert counted["n"] <= total - range_payload + 4096
    # poses from headers and from the archive index
    arch = [e for e in db.entries if e.archive]
    assert len(arch) == 4 and all(e.pose is not None for e in arch)
    assert [e.timestamp for e in arch] == [0.0, 1.0, 2.0, 3.0]
    single = {e.path: e for e in db.entries if not e.archive}
    assert single[str(d / "scan090.rec")].pose[0, 3] == pytest.approx(80.0)


def test_best_shift_recovers_linear_shift():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(3, 32, 64)).astype(np.float32)
    q = np.zeros_like(d)
    ts = np.array([0, 5, -7])
    for i, t in enumerate(ts):  # q[:, j] = d[:, j - t]
        q[i] = np.roll(d[i], t, axis=1)
    assert best_shift(q, d, 9).tolist() == ts.tolist()


@pytest.mark.parametrize("deg", [180.0, 90.0])
def test_rotated_revisit_found_with_yaw(db_dir, model, deg):
    """A revisit turned by ``deg`` (points rotated by +deg about z, moved 0.5 m, 20 % dropped)
    finds its scan top-1 among the other fixtures and their rotated copies; yaw ≈ −deg."""
    d, files = db_dir
    db = LatentDB.from_paths([d])
    q = query_from_points(model, _rot(_pts(0), deg, t=(0.5, 0.2, 0.0), drop=0.2, seed=1))
    res = db.search(q, k=3)
    top = res[0]
    assert top.entry.path == str(files[0])
    assert _yaw_err(top.yaw_deg, -deg) <= 12.0
    assert top.score > res[1].score
    assert len(db.search(q, k=7, prefilter=2)) == 7  # at least k are reranked
    # full scoring agrees with the prefilter here
    full = db.search(q, k=1, prefilter=0)[0]
    assert full.entry.path == str(files[0])


def test_single_roll_misses_opposite_revisit(db_dir, model):
    """Without the roll search the opposite-direction scan is no longer the best match by far
    (the latent columns are not circular in yaw)."""
    d, files = db_dir
    db = LatentDB.from_paths([d])
    # the latent alone (place=None): a place code would find it at any roll
    rolled = db.search(query_from_points(model, _rot(_pts(0), 180.0), rolls=8, place=None), k=1)[0]
    single = db.search(query_from_points(model, _rot(_pts(0), 180.0), rolls=1, place=None), k=7)
    s_single = {m.entry.label: m.score for m in single}[str(files[0])]
    assert rolled.score > s_single + 0.1


def test_query_from_rec_uses_stored_latent_and_pose(db_dir, model):
    d, files = db_dir
    q, m = query_from_rec(files[90], rolls=4)
    assert m.sha256 == model.sha256 and q.latents.shape == (4, 256, 64)
    assert q.pose[0, 3] == pytest.approx(80.0)
    db = LatentDB.from_paths([d], m, exclude={(q.path, q.frame)})
    assert len(db) == 6
    res = db.search(q, k=2)
    assert res[0].distance_m is not None  # both poses known


def test_db_skips_frames_without_latent(tmp_path, model):
    (tmp_path / "a.rec").write_bytes(api.compress(_pts(90), codec="range", sensor="kitti-hdl64", latent=False))
    (tmp_path / "bad.rec").write_bytes(b"\x89REC garbage")
    db = LatentDB.from_paths([tmp_path])
    assert len(db) == 0 and len(db.skipped) == 1 and len(db.errors) == 1


# --------------------------------------------------------------------------- CLI
def test_cli_query_json(db_dir):
    from click.testing import CliRunner

    from reccodec.cli.query_cmd import query_cmd

    d, files = db_dir
    r = CliRunner().invoke(query_cmd, [str(SCANS[90]), "--db", str(d), "-k", "3", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["database"]["frames"] == 7 and len(out["results"]) == 3
    # the top 3 are scan 90 and its copies turned by 180 and 90 deg (archive frames 0 and 2),
    # each with the query's heading relative to it
    expect = {(str(files[90]), 0): 0.0, (str(d / "sub" / "distractors.rec"), 0): 180.0,
              (str(d / "sub" / "distractors.rec"), 2): 90.0}
    assert {(x["path"], x["frame"]) for x in out["results"]} == set(expect)
    for x in out["results"]:
        assert _yaw_err(x["yaw_deg"], expect[(x["path"], x["frame"])]) <= 12.0
        assert x["distance_m"] is None  # the point-file query has no pose
    assert [x["rank"] for x in out["results"]] == [1, 2, 3]
    assert out["results"][0]["score"] >= out["results"][1]["score"] >= out["results"][2]["score"]

    # a .rec query with a pose: itself is excluded, distances are reported
    r = CliRunner().invoke(query_cmd, [str(files[0]), "--db", str(d), "--json", "-k", "7"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert all(x["path"] != str(files[0]) for x in out["results"]) and len(out["results"]) == 6
    assert {x["distance_m"] for x in out["results"] if x["frame"] == 0 and x["path"].endswith("scan090.rec")} == {80.0}

    # a recnet archive frame as the query (its latent is the payload; rolls from its decoded image)
    arch = d / "sub" / "distractors.rec"
    r = CliRunner().invoke(query_cmd, [str(arch), "--frame", "2", "--db", str(d), "--json", "-k", "2"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    got = {(x["path"], x["frame"]): x["yaw_deg"] for x in out["results"]}
    assert (str(arch), 2) not in got
    top = out["results"][0]
    assert (top["path"], top["frame"]) in {(str(files[90]), 0), (str(arch), 0)}  # a copy of scan 90
    if (top["path"], top["frame"]) == (str(files[90]), 0):  # scan 90 turned by -90 deg relative to the query
        assert _yaw_err(top["yaw_deg"], -90.0) <= 12.0

    r = CliRunner().invoke(query_cmd, [str(files[0]), "--db", str(d), "-k", "2"])
    assert r.exit_code == 0 and len(r.stdout.strip().splitlines()) == 3


def test_cli_query_errors(tmp_path, db_dir):
    from click.testing import CliRunner

    from reccodec.cli.query_cmd import query_cmd

    d, _ = db_dir
    r = CliRunner().invoke(query_cmd, [str(tmp_path / "missing.bin"), "--db", str(d)])
    assert r.exit_code == 1 and "no such file" in r.output and len(r.output.strip().splitlines()) == 1
    bad = tmp_path / "bad.rec"
    bad.write_bytes(b"\x89REC" + b"\0" * 30)
    r = CliRunner().invoke(query_cmd, [str(bad), "--db", str(d)])
    assert r.exit_code == 1 and "Traceback" not in r.output
    r = CliRunner().invoke(query_cmd, [str(SCANS[0]), "--db", str(tmp_path / "nothing")])
    assert r.exit_code == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    r = CliRunner().invoke(query_cmd, [str(SCANS[0]), "--db", str(empty)])
    assert r.exit_code == 1 and "no searchable scans" in r.output

"""The place code (a quantized Scan Context in every frame's header) and the search that fuses it with the latent."""

import numpy as np
import pytest

from conftest import FIXTURES
from test_retrieve import _rot, _yaw_err

from reccodec import api
from reccodec.codecs.recnet.engine import model_for_sensor
from reccodec.errors import CodecError
from reccodec.search import place
from reccodec.search.retrieve import LatentDB, query_from_points, query_from_rec
from reccodec.search.scancontext import shift_to_yaw
from reccodec.sensor import get_sensor


def _scan(n):
    return np.fromfile(FIXTURES / f"kitti00_{n:06d}.bin", np.float32).reshape(-1, 4)[:, :3].copy()


def test_place_code_round_trips_and_turns_with_the_scan():
    p = _scan(90)
    code = place.place_code(p)
    assert code.shape == (20, 60) and code.dtype == np.int8 and (code != 0).mean() > 0.3
    h = place.unpack_place(place.pack_place(code))
    assert np.array_equal(np.rint(h / place.STEP).astype(np.int8), code)
    # turning the points by +90° moves them 15 sectors up; the best shift reports the query's yaw as −90°
    turned = place.place_code(_rot(p, 90.0)).astype(np.float32) * place.STEP
    sim, shift = place.place_similarity(turned, h[None])
    assert sim[0] > 0.95 and _yaw_err(float(shift_to_yaw(shift[0])), -90.0) <= 6.0
    other = place.place_similarity(turned, (place.place_code(_scan(199)).astype(np.float32) * place.STEP)[None])[0]
    assert other[0] < sim[0] - 0.2


def test_place_code_ignores_non_finite_and_far_points():
    p = _scan(0)
    junk = np.array([[np.nan, 1, 1], [1, np.inf, 1], [1, 1, np.nan], [500.0, 0, 3], [0, 0, 9]], np.float32)
    assert np.array_equal(place.place_code(np.concatenate([p, junk])), place.place_code(p))
    assert not place.place_code(np.zeros((0, 3), np.float32)).any()


@pytest.mark.parametrize("bad", [
    {"kind": "other"},
    {"encoding": "raw"},
    {"shape": [10, 60]},
    {"data": b"\x28\xb5\x2f\xfd garbage"},
    {"data": None},
    {"step": -1.0},
])
def test_unpack_place_rejects_malformed_maps(bad):
    m = dict(place.pack_place(place.place_code(_scan(0))), **bad)
    with pytest.raises(CodecError):
        place.unpack_place(m)


def test_every_frame_carries_a_place_code():
    p = _scan(0)
    # no RecNet model fits a VLP-16
    rdata, r = api.compress(p, codec="range", sensor="vlp16", max_error=0.05, return_info=True)
    assert "place" in r.header and "latent" not in r.header
    assert rdata == api.compress(p, codec="range", sensor="vlp16", max_error=0.05)  # deterministic
    kdata, k = api.compress(p, codec="range", sensor="kitti-hdl64", return_info=True)
    assert "place" in k.header and "latent" in k.header
    assert np.array_equal(place.unpack_place(k.header["place"]), place.unpack_place(r.header["place"]))
    _, n = api.compress(p, codec="range", sensor="kitti-hdl64", latent=False, return_info=True)
    assert "place" not in n.header and "latent" not in n.header
    assert 200 < len(kdata) - len(api.compress(p, codec="range", sensor="kitti-hdl64", latent=False))


def test_fused_search_finds_turned_revisits_of_real_scans():
    """Each real fixture scan turned by 0/90/180°, moved 0.5 m and thinned by 20 %: ĉ ≥ 0.75 against
    itself with the yaw within a sector (6°), below 0.5 against the other two places."""
    m = model_for_sensor(get_sensor("kitti-hdl64"))
    m.use_tail("latest")
    pts = [_scan(n) for n in (0, 90, 199)]
    lat = np.stack([query_from_points(m, p, rolls=1).latents[0] for p in pts])
    places = np.stack([place.place_code(p).astype(np.float32) * place.STEP for p in pts])
    db = LatentDB.from_latents(m, lat, places=places)
    assert db.has_places and not LatentDB.from_latents(m, lat).has_places
    for i, p in enumerate(pts):
        for deg in (0.0, 90.0, 180.0):
            q = query_from_points(m, _rot(p, deg, t=(0.5, 0.2, 0.0), drop=0.2, seed=1))
            assert q.place is not None
            s = db.score(q, prefilter=1)  # the place code's ring keys bring in the rest
            assert not np.isnan(s.score).any()
            assert s.score[i] >= 0.75
            assert np.delete(s.score, i).max() < 0.5
            assert _yaw_err(s.yaw_deg[i], -deg) <= 6.0


def test_search_reads_place_codes_from_files(tmp_path):
    paths = []
    for n in (0, 90, 199):
        f = tmp_path / f"{n}.rec"
        f.write_bytes(api.compress(_scan(n), codec="range", sensor="kitti-hdl64", max_error=0.05))
        paths.append(f)
    db = LatentDB.from_paths([tmp_path])
    assert len(db) == 3 and db.has_places
    from click.testing import CliRunner

    from reccodec.cli import main

    info = CliRunner().invoke(main, ["info", str(paths[1])], catch_exceptions=False)
    assert info.exit_code == 0 and "place code  scancontext, " in info.output
    q, _ = query_from_rec(paths[1], rolls=8)
    assert q.place is not None
    best = db.search(q, k=1)[0]
    assert best.entry.path == str(paths[1]) and best.score >= 0.9 and abs(best.yaw_deg) <= 3.0
    # one entry without a place code: the search falls back to the latent alone
    (tmp_path / "x.rec").write_bytes(api.compress(_rot(_scan(0), 30.0), codec="range", sensor="kitti-hdl64",
                                                  max_error=0.05))
    db2 = LatentDB.from_paths([tmp_path])
    assert db2.has_places
    from reccodec import container

    hdr = dict(api.decompress((tmp_path / "x.rec").read_bytes()).header)
    hdr.pop("place")
    with container.RecFile.open(tmp_path / "x.rec") as rf:
        payload = rf.read_frame(0).payload
    (tmp_path / "x.rec").write_bytes(container.pack_frame(hdr, payload))
    db3 = LatentDB.from_paths([tmp_path])
    assert len(db3) == 4 and not db3.has_places
    assert db3.search(q, k=1)[0].entry.path == str(paths[1])


@pytest.fixture(scope="module")
def vlp16_archive(tmp_path_factory):
    """A simulated VLP-16 drive (no RecNet model fits the sensor) as one points archive."""
    from click.testing import CliRunner

    from reccodec.cli import main

    d = tmp_path_factory.mktemp("v16")
    r = CliRunner().invoke(main, ["sim", "--out", str(d / "sim"), "--scans", "40", "--seed", "5", "--sensor", "vlp16",
                                  "-q"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    scans = d / "sim" / "sequences" / "00" / "velodyne"
    r = CliRunner().invoke(main, ["compress", "-r", str(scans), "-o", str(d / "v16.rec"), "-q"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return d / "v16.rec", scans


def test_place_codes_alone_search_a_sensor_without_a_model(vlp16_archive):
    """Frames without a latent (VLP-16) are searched by their place codes: a turned copy of a scan finds
    it with its yaw, a frame of the archive finds its neighbour, and the JSON is strict."""
    import json

    from click.testing import CliRunner

    from reccodec.cli import main

    rec, scans = vlp16_archive
    pts = np.fromfile(scans / "000020.bin", np.float32).reshape(-1, 4)
    q = rec.parent / "turned.bin"
    t = _rot(pts[:, :3], 90.0, t=(0.3, 0.0, 0.0), drop=0.2, seed=2)
    np.concatenate([t, np.zeros((len(t), 1), np.float32)], axis=1).astype(np.float32).tofile(q)
    r = CliRunner().invoke(main, ["query", str(q), "--db", str(rec), "--json", "-k", "3"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert out["model"] is None and out["database"]["frames"] == 40
    best = out["results"][0]
    assert best["frame"] == 20 and best["score"] >= 0.75 and _yaw_err(best["yaw_deg"], -90.0) <= 6.0
    r = CliRunner().invoke(main, ["query", str(rec), "--frame", "20", "--db", str(rec), "--json", "-k", "1"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    best = json.loads(r.stdout)["results"][0]
    assert best["frame"] in (19, 21) and best["distance_m"] < 1.5


def test_place_db_skips_frames_without_a_place_code(tmp_path):
    from reccodec.search.fused import PlaceDB, place_query

    (tmp_path / "a.rec").write_bytes(api.compress(_scan(0), codec="range", sensor="vlp16", max_error=0.05))
    (tmp_path / "b.rec").write_bytes(api.compress(_scan(90), codec="range", sensor="vlp16", latent=False))
    (tmp_path / "c.rec").write_bytes(b"\x89REC garbage")
    db = PlaceDB.from_paths([tmp_path])
    assert len(db) == 1 and len(db.skipped) == 1 and len(db.errors) == 1
    m = db.search(place_query(place.place_heights(_rot(_scan(0), 45.0))), k=3)
    assert len(m) == 1 and m[0].score >= 0.75 and _yaw_err(m[0].yaw_deg, -45.0) <= 6.0


def test_a_128_row_sensor_carries_a_reprojected_latent_that_retrieves(tmp_path):
    """No model is trained for an OS1-128, but its scans re-projected into the HDL-64E model's grid
    retrieve (docs/MODEL_CARD.md), so its frames carry that latent beside the place code."""
    from reccodec import sim

    scene = sim.build_scene(3)
    traj = sim.plan_trajectory(scene.layout, 300, 3)
    s = sim.Simulator(scene, "os1-128", nthreads=2)
    scans = {}
    for k in (0, 150, 299):
        scans[k] = s.scan(traj.poses[k], np.random.default_rng(k))[:, :3]
        data, r = api.compress(scans[k], codec="range", sensor="os1-128", max_error=0.05, return_info=True)
        assert r.header["model"]["id"] == "recnet-kitti-v1" and "place" in r.header
        (tmp_path / f"{k}.rec").write_bytes(data)
    db = LatentDB.from_paths([tmp_path])
    assert len(db) == 3 and db.has_places and db.model.id == "recnet-kitti-v1"
    for k, p in scans.items():
        q = query_from_points(db.model, _rot(p, 180.0, t=(0.4, 0.0, 0.0), drop=0.2, seed=k))
        best = db.search(q, k=1)[0]
        assert best.entry.path == str(tmp_path / f"{k}.rec") and best.score >= 0.75
        assert _yaw_err(best.yaw_deg, 180.0) <= 6.0


def test_a_query_without_latent_searches_every_frame_by_place_code(vlp16_archive, tmp_path):
    """Multi-robot maps: a VLP-16 frame (no latent) queried against a folder that also holds HDL-64E
    frames (with latents) is ranked by place code against all of them."""
    import json

    from click.testing import CliRunner

    from reccodec.cli import main

    rec, scans = vlp16_archive
    d = tmp_path / "map"
    d.mkdir()
    (d / "v16.rec").write_bytes(rec.read_bytes())
    (d / "kitti.rec").write_bytes(api.compress(_scan(0), codec="range", sensor="kitti-hdl64", max_error=0.05))
    q = tmp_path / "q.rec"
    pts = np.fromfile(scans / "000010.bin", np.float32).reshape(-1, 4)[:, :3]
    q.write_bytes(api.compress(_rot(pts, 45.0), codec="range", sensor="vlp16", max_error=0.05))
    r = CliRunner().invoke(main, ["query", str(q), "--db", str(d), "--json", "-k", "41"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["database"]["frames"] == 41  # the 40 VLP-16 frames and the HDL-64E one
    best = out["results"][0]
    assert best["frame"] == 10 and best["path"].endswith("v16.rec") and _yaw_err(best["yaw_deg"], -45.0) <= 6.0

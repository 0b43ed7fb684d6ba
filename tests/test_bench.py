"""Benchmark baselines (round trips) and the ``bench`` command (outputs, schema, determinism)."""

import json
import shutil
import sys

import numpy as np
import pytest
import zstandard
from click.testing import CliRunner
from scipy.spatial import cKDTree

from reccodec.eval import baselines
from reccodec.eval.baselines import IMAGE_STEP, BenchCodec, bench_codecs, bench_names
from reccodec.eval.bench import SCHEMA_VERSION, TIMING_FIELDS, collect_inputs
from reccodec.cli.bench_cmd import bench_cmd
from reccodec.codecs import _REGISTRY, codec_ids
from reccodec.codecs.base import ImageCodec
from reccodec.projection import project, unproject
from reccodec.sensor import get_sensor

SENSOR = get_sensor("kitti-hdl64")


def _range_available() -> bool:
    try:
        from reccodec.codecs import get_codec

        get_codec("range")
        return True
    except Exception:
        return False


@pytest.fixture(scope="module")
def xyz(kitti_path):
    return np.fromfile(kitti_path, dtype=np.float32).reshape(-1, 4)[:, :3].copy()


@pytest.fixture(scope="module")
def decoded(xyz):
    """{codec name: (codec, bytes, decoded points)} for every available baseline but recnet."""
    names = [f for f in bench_names() if not f.startswith("recnet")]
    out = {}
    for c in bench_codecs(names, note=lambda m: None):
        data = c.encode(xyz)
        out[c.name] = (c, data, c.decode(data))
    return out


def _ranges(p):
    return np.linalg.norm(np.asarray(p, dtype=np.float64), axis=1)


# --------------------------------------------------------------------------- baselines
def test_every_baseline_round_trips(decoded):
    assert {"zstd19", "coldelta-zstd", "raw-zstd"} <= set(decoded)
    for name, (c, data, pts) in decoded.items():
        assert isinstance(c, BenchCodec) and c.family and c.name == name and isinstance(c.params, dict)
        assert isinstance(data, bytes) and len(data) > 0
        assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 1000, name
        assert np.isfinite(pts).all(), name


def test_range_baselines_within_bound_of_projected(xyz, decoded):
    assert _range_available()
    proj = unproject(project(xyz, SENSOR).range, SENSOR)
    for e in baselines.RANGE_MAX_ERRORS:
        _, _, pts = decoded[f"range-e{e:g}"]
        assert pts.shape == proj.shape  # same occupied pixels, same order
        assert np.abs(_ranges(pts) - _ranges(proj)).max() <= e + 1e-4


def test_points_baselines_keep_every_point_within_bound(xyz, decoded):
    from scipy.spatial import cKDTree

    for e in baselines.POINTS_MAX_ERRORS:
        _, _, pts = decoded[f"points-e{e:g}"]
        assert len(pts) == len(xyz)
        assert cKDTree(xyz).query(pts)[0].max() <= e and cKDTree(pts).query(xyz)[0].max() <= e


def test_lossless_image_codecs_agree(xyz, decoded):
    proj = unproject(project(xyz, SENSOR).range, SENSOR)
    names = [n for n in ("png16", "jpegxl", "zstd19", "coldelta-zstd") if n in decoded]
    assert len(names) >= 2
    first = decoded[names[0]][2]
    for n in names[1:]:
        np.testing.assert_array_equal(decoded[n][2], first)
    assert first.shape == proj.shape
    assert np.abs(_ranges(first) - _ranges(proj)).max() <= IMAGE_STEP / 2 + 1e-4


def test_voxel_draco_raw_plausible(xyz, decoded):
    tree = cKDTree(xyz)
    for v in baselines.VOXEL_SIZES:
        pts = decoded[f"voxel-{v:g}"][2]
        assert len(pts) < len(xyz)
        assert tree.query(pts)[0].max() <= v * np.sqrt(3) + 1e-4  # a centroid stays in its voxel
    extent = float((xyz.max(0) - xyz.min(0)).max())
    for b in baselines.DRACO_BITS:
        pts = decoded[f"draco-q{b}"][2]
        assert len(pts) == len(xyz)
        assert tree.query(pts)[0].max() <= np.sqrt(3) * extent / (2**b - 1) + 1e-4
    np.testing.assert_array_equal(decoded["raw-zstd"][2], xyz)


def test_selection_by_family_name_and_pattern():
    got = [c.name for c in bench_codecs(["voxel-0.75", "draco-*", "zstd19"], note=lambda m: None)]
    assert "zstd19" in got
    assert set(got) <= {"voxel-0.75", "draco-q8", "draco-q11", "draco-q14", "zstd19"}
    with pytest.raises(ValueError):
        bench_codecs(["no-such-codec"])


def test_missing_library_is_skipped_with_note(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "DracoPy", None)  # makes `import DracoPy` fail
    monkeypatch.setitem(sys.modules, "imagecodecs", None)
    got = bench_codecs(["draco", "png16", "jpegxl", "zstd19"])
    assert [c.name for c in got] == ["zstd19"]
    err = capsys.readouterr().err
    assert "draco: skipped" in err and "png16: skipped" in err and "jpegxl: skipped" in err


# --------------------------------------------------------------------------- inputs
def test_collect_inputs_recursive_sorted(tmp_path, kitti_path):
    velo = tmp_path / "sequences" / "00" / "velodyne"
    velo.mkdir(parents=True)
    for n in ("000002.bin", "000001.bin"):
        shutil.copy(kitti_path, velo / n)
    (tmp_path / "sequences" / "00" / "calib.txt").write_text("P0: 0\n")
    got = collect_inputs([tmp_path / "sequences", velo / "000001.bin"])
    assert [p.rsplit("/", 1)[-1] for p in got] == ["000001.bin", "000002.bin"]
    with pytest.raises(FileNotFoundError):
        collect_inputs([tmp_path / "missing"])


# --------------------------------------------------------------------------- command
SUBSET = "range-e0.01,voxel-0.75,png16,coldelta-zstd,draco-q11"


def _bench(args):
    return CliRunner().invoke(bench_cmd, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory, kitti_path):
    outs = []
    for i in range(2):
        out = tmp_path_factory.mktemp(f"bench{i}")
        res = _bench([kitti_path, "--out", out, "--no-ssim", "--codecs", SUBSET, "--repeats", "1"])
        assert res.exit_code == 0, res.stderr
        outs.append((out, res))
    return outs


def test_bench_writes_outputs(two_runs):
    out, res = two_runs[0]
    doc = json.loads((out / "results.json").read_text())
    assert doc["version"] == SCHEMA_VERSION
    assert "records" in doc["schema"] and "vs_projected" in doc["schema"]["records"]
    names = [r["codec"] for r in doc["records"]]
    expect = [n for n in SUBSET.split(",") if n != "range-e0.01" or _range_available()]
    assert names == expect  # one record per codec for the single scan
    for r in doc["records"]:
        for key in ("bytes", "bits_per_point", "encode_ms", "decode_ms", "n_input", "n_decoded"):
            assert key in r
        assert r["vs_original"]["n_ref"] == r["n_input"]
        assert r["vs_projected"]["n_ref"] == r["n_projected"]
        assert r["vs_original"]["geom_sim"] is None  # --no-ssim
        assert 0 < r["vs_original"]["corr_ref_to_test"] <= 1
    assert [s["codec"] for s in doc["summary"]] == names
    md = (out / "results.md").read_text()
    assert "vs original" in md and "vs projected" in md and "Bandwidth" in md and "Table II" in md
    assert "| voxel-0.75 |" in md and "4541" in md
    for png in ("rd_chamfer.png", "rd_d1_psnr.png", "rd_corr.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "not available" in res.stderr  # Table II note (and recnet, unless registered)


def _strip_timing(o):
    if isinstance(o, dict):
        return {k: _strip_timing(v) for k, v in o.items() if k not in TIMING_FIELDS}
    if isinstance(o, list):
        return [_strip_timing(v) for v in o]
    return o


def test_bench_deterministic(two_runs):
    docs = [json.loads((out / "results.json").read_text()) for out, _ in two_runs]
    assert _strip_timing(docs[0]) == _strip_timing(docs[1])


def test_bench_bad_codec_name(tmp_path, kitti_path):
    res = CliRunner().invoke(bench_cmd, [str(kitti_path), "--out", str(tmp_path), "--codecs", "nope"])
    assert res.exit_code == 2 and "nope" in res.stderr


def test_bench_skips_missing_library(tmp_path, kitti_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "DracoPy", None)
    res = _bench([kitti_path, "--out", tmp_path, "--no-ssim", "--codecs", "draco-q8,zstd19", "--repeats", "1"])
    assert res.exit_code == 0, res.stderr
    assert "draco: skipped" in res.stderr
    doc = json.loads((tmp_path / "results.json").read_text())
    assert [r["codec"] for r in doc["records"]] == ["zstd19"]
    assert any("draco" in n for n in doc["config"]["notes"])


# --------------------------------------------------------------------------- learned codec hook
class FakeRecnet(ImageCodec):
    """Stands in for the learned codec: coarse range quantization (step from latent_bits)."""

    codec_id = "recnet"
    options = ("latent_bits", "model")

    def __init__(self, latent_bits=16, model="default"):
        self.step = 0.02 if int(latent_bits) == 16 else 0.2
        self.model = model

    def encode_image(self, image):
        q = np.where(image.range > 0, np.rint(image.range / self.step) + 1, 0).astype("<u2")
        return {"step": self.step}, zstandard.ZstdCompressor(level=3).compress(q.tobytes())

    def decode_image(self, params, payload, sensor):
        q = np.frombuffer(zstandard.ZstdDecompressor().decompress(payload), dtype="<u2").reshape(sensor.shape)
        return np.where(q > 0, (q.astype(np.float32) - 1) * params["step"], 0).astype(np.float32)


def loss_variants():
    """The Table II hook the bench looks up in the recnet codec's module."""
    return {"mse": {"model": "mse"}, "mse_grad": {"model": "mse_grad"}}


def test_recnet_included_when_registered(tmp_path, kitti_path, monkeypatch):
    monkeypatch.setitem(_REGISTRY, "recnet", FakeRecnet)
    assert "recnet" in codec_ids()
    res = _bench([kitti_path, "--out", tmp_path, "--no-ssim", "--codecs", "recnet,recnet-loss,voxel-0.75", "--repeats", "1"])
    assert res.exit_code == 0, res.stderr
    doc = json.loads((tmp_path / "results.json").read_text())
    names = [r["codec"] for r in doc["records"]]
    assert names[:5] == ["recnet-f16", "recnet-int8", "recnet-int4", "recnet-mse", "recnet-mse-grad"]
    assert doc["config"]["table2_variants"] is True
    md = (tmp_path / "results.md").read_text()
    row = next(l for l in md.splitlines() if l.startswith("| L_MSE + L_grad |"))
    assert row.split("|")[2].strip() != "–"  # Corr@0.5m filled


class BrokenRecnet(FakeRecnet):
    def encode_image(self, image):
        from reccodec.errors import CodecError

        raise CodecError("no trained model for this sensor")


def test_recnet_without_model_is_skipped(tmp_path, kitti_path, monkeypatch):
    monkeypatch.setitem(_REGISTRY, "recnet", BrokenRecnet)
    res = _bench([kitti_path, "--out", tmp_path, "--no-ssim", "--codecs", "recnet,zstd19", "--repeats", "1"])
    assert res.exit_code == 0, res.stderr
    assert "recnet-f16: skipped (CodecError: no trained model" in res.stderr
    doc = json.loads((tmp_path / "results.json").read_text())
    assert [r["codec"] for r in doc["records"]] == ["zstd19"]
    assert [c["codec"] for c in doc["config"]["codecs"]] == ["zstd19"]


def test_recnet_prior_family_builds_the_default_file_codec(xyz):
    notes = []
    (c,) = bench_codecs(["recnet-r3"], sensor=SENSOR, note=notes.append)
    assert notes == [] and c.family == "recnet-prior" and c.options == {"rate": 3}
    pts = c.decode(c.encode(xyz))
    assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 0.3 * len(xyz)

"""The latent prior (factorized entropy model + calibrated validity) behind the default recnet file."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import FIXTURES, GOLDEN

from reccodec import api, container
from reccodec.cli import main
from reccodec.codecs.recnet.engine import model_for_sensor
from reccodec.errors import CodecError
from reccodec.eval.metrics import chamfer, correspondence, d1_psnr
from reccodec.codecs.recnet.prior import RATES, available_priors, load_prior, prior_for_model
from reccodec.projection import project
from reccodec.sensor import get_sensor

K = get_sensor("kitti-hdl64")
HELD_OUT = FIXTURES / "kitti00_000090.bin"  # never used to train the model or fit the prior


@pytest.fixture(scope="module")
def pts():
    return np.fromfile(HELD_OUT, np.float32).reshape(-1, 4)[:, :3]


@pytest.fixture(scope="module")
def model():
    return model_for_sensor(K)


@pytest.fixture(scope="module")
def prior(model):
    pr = prior_for_model(model)
    assert pr is not None, "no latent prior shipped for the RecNet model"
    return pr


@pytest.fixture(scope="module")
def latent(model, pts):
    return model.encode(project(pts, K).range)


def test_prior_shipped_hashed_and_tied_to_its_model(prior, model):
    pid, prefix, path = next(p for p in available_priors() if p[0] == prior.id)
    assert prior.sha256.startswith(prefix) and path.stat().st_size < 200_000
    assert prior.model_sha256 == model.sha256 and set(prior.tables) == set(RATES)
    assert prior.valid_logit.shape == (K.height,) and np.isfinite(prior.valid_logit).all()
    with pytest.raises(CodecError, match="installed one"):
        load_prior(prior.id, "0" * 64)
    with pytest.raises(CodecError, match="not installed"):
        load_prior("prior-nope")


@pytest.mark.parametrize("rate", RATES)
def test_round_trip_is_the_quantized_latent(prior, latent, rate):
    data = prior.encode(latent, rate)
    z = prior.decode(data, rate, latent.shape)
    assert z.shape == latent.shape and z.dtype == np.float32
    assert np.array_equal(z, prior.dequantize(prior.quantize(latent, rate), rate))
    step = prior.tables[rate].step[:, None]
    assert np.all(np.abs(z - latent) <= 0.5 * step * (1 + 1e-5))
    assert abs(8 * len(data) - prior.bits(latent, rate)) < 64 + 0.02 * prior.bits(latent, rate)  # ANS ≈ the model's estimate


def test_sizes_fall_with_rate_and_escapes_survive(prior, latent):
    sizes = [len(prior.encode(latent, r)) for r in RATES]
    assert sizes == sorted(sizes) and sizes[0] < sizes[-1] / 2
    z = latent.copy()
    z[3, 5], z[7, 0], z[9, 63] = 1e3, -50.0, 40.0  # far outside every table
    for r in (1, 5):
        got = prior.decode(prior.encode(z, r), r, z.shape)
        assert np.array_equal(got, prior.dequantize(prior.quantize(z, r), r))


def test_default_file_small_and_good_on_held_out_scan(pts, prior):
    data = api.compress(pts, codec="recnet", sensor=K)
    c = api.decompress(data)
    dec, hdr = c.xyz, c.header
    p = hdr["codec_params"]
    assert p["coding"] == "prior" and p["prior"] == {"id": prior.id, "sha256": prior.sha256} and p["rate"] == 3
    assert hdr["latent"] == {"in_payload": True}
    assert len(data) <= 6000
    # thresholds a little under the figures in docs/MODEL_CARD.md for this scan
    assert correspondence(pts, dec, 0.5) > 0.62
    assert chamfer(pts, dec) < 0.65
    assert d1_psnr(pts, dec) > 32.5
    assert len(dec) < 1.25 * np.count_nonzero(project(pts, K).range)


def test_calibrated_threshold_is_applied(pts, model, prior, latent):
    c = api.decompress(api.compress(pts, codec="recnet", sensor=K))
    dec, hdr = c.xyz, c.header
    z = prior.decode(container.unpack_frame(api.compress(pts, codec="recnet", sensor=K))[0].payload, 3, latent.shape)
    assert len(dec) == np.count_nonzero(model.decode(z, prior.valid_logit))
    assert np.count_nonzero(model.decode(z, prior.valid_logit)) != np.count_nonzero(model.decode(z))


def test_old_int8_file_still_decodes():
    """A file written before the prior existed (8-bit latents + zstd, threshold 0)."""
    data = (GOLDEN / "recnet_int8_v1.rec").read_bytes()
    want = json.loads((GOLDEN / "recnet_int8_v1.json").read_text())["recnet_int8_v1.rec"]
    c = api.decompress(data)
    points, hdr = c.xyz, c.header
    assert "coding" not in hdr["codec_params"] and hdr["codec_params"]["dtype"] == "i1"
    assert abs(len(points) - want["points"]) <= 0.001 * want["points"]


def test_latent_bits_keeps_the_old_packing(pts):
    hdr = api.compress(pts, codec="recnet", sensor=K, latent_bits=8, return_info=True)[1].header
    assert hdr["codec_params"]["dtype"] == "i1" and "coding" not in hdr["codec_params"]
    with pytest.raises(CodecError, match="cannot be combined"):
        api.compress(pts, codec="recnet", sensor=K, latent_bits=8, rate=2)
    with pytest.raises(CodecError, match="--rate"):
        api.compress(pts, codec="recnet", sensor=K, rate=9)


def test_corrupt_prior_frames_are_clear_errors(pts):
    frame, _ = container.unpack_frame(api.compress(pts, codec="recnet", sensor=K))
    cases = [
        (dict(frame.header["codec_params"], rate=4), frame.payload),  # wrong tables: garbage or trailing data
        (dict(frame.header["codec_params"], rate="3"), frame.payload),
        (dict(frame.header["codec_params"], shape=[256]), frame.payload),
        (dict(frame.header["codec_params"], prior={"id": "prior-nope", "sha256": "0" * 64}), frame.payload),
        (frame.header["codec_params"], frame.payload[:-8]),
        (frame.header["codec_params"], frame.payload[:7]),
    ]
    for params, payload in cases:
        h = dict(frame.header, codec_params=params)
        with pytest.raises(CodecError):
            api.decompress(container.pack_frame(h, payload))


def test_cli_rate(tmp_path):
    src = tmp_path / "scan.bin"
    src.write_bytes(HELD_OUT.read_bytes())
    sizes = {}
    for rate in ("1", "5"):
        out = tmp_path / f"r{rate}.rec"
        r = CliRunner().invoke(main, ["compress", str(src), "--rate", rate, "-o", str(out), "-q"])
        assert r.exit_code == 0, r.stderr
        sizes[rate] = out.stat().st_size
    assert sizes["1"] < sizes["5"]
    r = CliRunner().invoke(main, ["compress", str(src), "--rate", "2", "--latent-bits", "8", "-o", str(tmp_path / "x.rec")])
    assert r.exit_code != 0 and "cannot be combined" in r.stderr and "Traceback" not in r.stderr


def _golden_prior_frame(prior) -> bytes:
    """A recnet frame whose latent is a fixed synthetic array: pins the prior coding's bytes
    without depending on the float encoder."""
    from reccodec.codecs.recnet.prior import pack_prior_latent

    rng = np.random.default_rng(12)
    z = (np.cumsum(rng.normal(size=(256, 64)), axis=1) * 0.3).astype(np.float32)
    z[5, 7] = 40.0  # one escape
    params, payload = pack_prior_latent(z, prior, 3)
    sens = {"name": "kitti-hdl64", "fov_up": 3.0, "fov_down": -25.0, "height": 64, "width": 900}
    from reccodec.codecs.recnet.engine import load_model

    m = load_model("recnet-kitti-v1")
    header = {"codec": "recnet", "codec_params": params, "sensor": sens, "points": 0,
              "model": {"id": m.id, "sha256": m.sha256}, "latent": {"in_payload": True}}
    return container.pack_frame(header, payload), z


def test_prior_golden_vector(regen_golden):
    prior = load_prior("prior-recnet-kitti-v1-a")
    data, z = _golden_prior_frame(prior)
    path = GOLDEN / "recnet_prior_v1.rec"
    if regen_golden:
        path.write_bytes(data)
    assert path.read_bytes() == data, "prior coding changed; add a new prior id or regenerate"
    frame, _ = container.unpack_frame(path.read_bytes())
    from reccodec.codecs.recnet.pack import unpack_latent

    got = unpack_latent(frame.header["codec_params"], frame.payload)
    assert np.array_equal(got, prior.dequantize(prior.quantize(z, 3), 3))

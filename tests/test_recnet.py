"""The shipped RecNet model and the `recnet` codec, on a held-out real KITTI scan."""

import json
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from reccodec import api
from reccodec.cli import main
from reccodec.codecs.recnet.engine import available_models, load_model, model_for_sensor
from reccodec.errors import CodecError
from reccodec.eval.metrics import correspondence
from reccodec.learn.model import build_model
from reccodec.projection import project, unproject
from reccodec.sensor import get_sensor

K = get_sensor("kitti-hdl64")


@pytest.fixture(scope="module")
def held_out(request):
    from pathlib import Path

    p = Path(__file__).resolve().parents[1] / "fixtures" / "kitti00_000090.bin"  # never trained on
    return p, np.fromfile(p, np.float32).reshape(-1, 4)


def test_shapes_table1():
    m = build_model("kitti").eval()
    with torch.no_grad():
        z = m.encode(torch.zeros(1, 1, 64, 900))
        r, logit = m.decode(z)
        c = m.similarity(z, z)
    assert z.shape == (1, 256, 1, 64) and r.shape == (1, 64, 900) and logit.shape == (1, 64, 900)
    assert 0.0 <= float(c) <= 1.0
    convs = [l for l in m.encoder.net if isinstance(l, torch.nn.Conv2d)]
    deconvs = [l for l in m.decoder.net if isinstance(l, torch.nn.ConvTranspose2d)]
    assert len(convs) == 10 and len(deconvs) == 10


def test_mini_variant_shapes():
    m = build_model("mini").eval()
    with torch.no_grad():
        z = m.encode(torch.zeros(2, 1, 32, 450))
        r, _ = m.decode(z)
    assert z.shape == (2, 128, 1, 32) and r.shape == (2, 32, 450)
    assert len([l for l in m.encoder.net if isinstance(l, torch.nn.Conv2d)]) == 8
    fine = build_model("mini-fine").eval()  # twice the latent columns: 5.6 deg of azimuth each
    with torch.no_grad():
        z = fine.encode(torch.zeros(2, 1, 32, 450))
        r, logit = fine.decode(z)
    assert z.shape == (2, 128, 1, 64) and r.shape == logit.shape == (2, 32, 450)


def test_weights_shipped_small_and_hashed():
    models = available_models()
    assert models, "no RecNet weights shipped in reccodec/weights/"
    mid, prefix, path = models[0]
    assert path.stat().st_size < 6e6
    sm = load_model(mid)
    assert sm.sha256.startswith(prefix) and sm.matches(K)


def test_recnet_round_trip_quality(held_out):
    path, pts = held_out
    data = api.compress(pts[:, :3], codec="recnet", sensor="kitti-hdl64")
    c = api.decompress(data)
    dec, hdr = c.xyz, c.header
    assert hdr["model"]["sha256"] == model_for_sensor(K).sha256
    proj = unproject(project(pts, K).range, K)
    # held-out real scan: plausibly rebuilt (thresholds below the measured figures in MODEL_CARD.md)
    assert correspondence(proj, dec, 0.5) > 0.6
    assert correspondence(dec, proj, 0.5) > 0.55
    assert 0.5 * len(proj) < len(dec) < 1.5 * len(proj)
    assert len(data) < 13_600


def test_deterministic_bytes(held_out):
    _, pts = held_out
    a = api.compress(pts[:, :3], codec="recnet", sensor="kitti-hdl64")
    b = api.compress(pts[:, :3], codec="recnet", sensor="kitti-hdl64")
    assert a == b


def test_latent_bits_sizes(held_out):
    _, pts = held_out
    sizes = {b: len(api.compress(pts[:, :3], codec="recnet", sensor=K, latent_bits=b)) for b in (16, 8, 4)}
    assert sizes[16] > sizes[8] > sizes[4]
    with pytest.raises(CodecError):
        api.compress(pts[:, :3], codec="recnet", sensor=K, latent_bits=5)


def test_every_rec_carries_latent(held_out):
    _, pts = held_out
    hdr = api.compress(pts[:, :3], codec="range", sensor=K, return_info=True)[1].header
    assert hdr["latent"]["coding"] == "prior" and hdr["latent"]["rate"] == 3 and len(hdr["latent"]["data"]) > 1000
    assert hdr["model"]["id"] == model_for_sensor(K).id
    assert "latent" not in api.compress(pts[:, :3], codec="range", sensor=K, latent=False, return_info=True)[1].header


def test_other_sensors_refuse_recnet_clearly():
    pts = np.random.default_rng(0).uniform(-20, 20, (5000, 3)).astype(np.float32)
    for name in ("os1-128", "hdl32", "vlp16"):
        with pytest.raises(CodecError, match="no trained RecNet model.*--codec range"):
            api.compress(pts, codec="recnet", sensor=name)
        # the range codec still works; only the 128-row sensor gets a (re-projected) latent
        hdr = api.compress(pts, codec="range", sensor=name, return_info=True)[1].header
        assert ("latent" in hdr) == (name == "os1-128")


def test_wrong_model_is_a_clear_error(held_out):
    _, pts = held_out
    data = api.compress(pts[:, :3], codec="recnet", sensor=K)
    from reccodec import container

    frame, _ = container.unpack_frame(data)
    frame.header["model"]["sha256"] = "0" * 64
    bad = container.pack_frame(frame.header, frame.payload)
    with pytest.raises(CodecError, match="installed one"):
        api.decompress(bad)
    frame.header["model"]["id"] = "recnet-nope-v9"
    with pytest.raises(CodecError, match="not installed"):
        api.decompress(container.pack_frame(frame.header, frame.payload))


def test_model_option_and_model_path(tmp_path, held_out, monkeypatch):
    """A model on $RECCODEC_MODEL_PATH is found by id (``model=``), files made with it decode while
    it is installed, and the shipped model stays the default; the Table II hook needs both variants."""
    from reccodec.codecs.recnet import codec as rc
    from reccodec.codecs.recnet.engine import MODEL_PATH_ENV

    _, pts = held_out
    assert rc.loss_variants() is None  # not shipped
    _, sha, path = available_models()[0]
    shutil.copy(path, tmp_path / f"{rc.TABLE2_MODELS['mse']}-{sha}.npz")
    monkeypatch.setenv(MODEL_PATH_ENV, str(tmp_path))
    assert rc.loss_variants() is None  # one of the two
    shutil.copy(path, tmp_path / f"{rc.TABLE2_MODELS['mse_grad']}-{sha}.npz")
    v = rc.loss_variants()
    assert v == {k: {"model": mid, "latent_bits": 8} for k, mid in rc.TABLE2_MODELS.items()}
    assert model_for_sensor(K).id == "recnet-kitti-v1"
    data, res = api.compress(pts[:, :3], codec="recnet", sensor=K, return_info=True, **v["mse"])
    assert res.header["model"]["id"] == rc.TABLE2_MODELS["mse"]
    back = api.decompress(data).xyz
    assert len(back) > 30000
    out = tmp_path / "cli.rec"
    r = CliRunner().invoke(main, ["compress", "-q", "-f", "--codec", "recnet", "--model", rc.TABLE2_MODELS["mse"],
                                  "--latent-bits", "8", str(held_out[0]), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert api.decompress(out.read_bytes()).header["model"]["id"] == rc.TABLE2_MODELS["mse"]
    r = CliRunner().invoke(main, ["compress", "-q", "-f", "--codec", "points", "--model", "x", str(held_out[0]),
                                  "-o", str(tmp_path / "p.rec")])
    assert r.exit_code != 0 and "--model" in r.output
    monkeypatch.delenv(MODEL_PATH_ENV)
    with pytest.raises(CodecError, match="not installed"):
        api.decompress(data)
    with pytest.raises(CodecError, match="not installed"):
        api.compress(pts[:, :3], codec="recnet", sensor=K, model="recnet-nope-v9")
    with pytest.raises(CodecError, match="not trained for sensor"):
        api.compress(pts[:, :3], codec="recnet", sensor="os1-64", model="recnet-kitti-v1")


def test_cli_default_flow(tmp_path, held_out):
    path, _ = held_out
    src = tmp_path / "scan.bin"
    shutil.copy(path, src)
    r = CliRunner().invoke(main, ["compress", str(src), "--codec", "recnet", "-q"])
    assert r.exit_code == 0, r.stderr
    info = json.loads(CliRunner().invoke(main, ["info", str(tmp_path / "scan.rec"), "--json"]).stdout)
    assert info["codec"] == "recnet" and info["model"]["id"].startswith("recnet-kitti")
    assert info["latent"] is not None
    r = CliRunner().invoke(main, ["decompress", str(tmp_path / "scan.rec"), "-o", str(tmp_path / "out.ply")])
    assert r.exit_code == 0, r.stderr


def test_compress_and_decompress_do_not_import_torch(tmp_path, held_out):
    """The numpy inference engine keeps start-up light: no torch on the codec path."""
    import subprocess
    import sys

    path, _ = held_out
    code = (
        "import sys, numpy as np\n"
        "from reccodec import api\n"
        f"pts = np.fromfile({str(path)!r}, np.float32).reshape(-1, 4)\n"
        "data = api.compress(pts[:, :3], codec='recnet', sensor='kitti-hdl64')\n"
        "api.decompress(data)\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


def test_numpy_engine_matches_torch_model(held_out):
    _, pts = held_out
    sm = model_for_sensor(K)
    img = project(pts, K).range
    z = sm.encode(img)
    from reccodec.learn.model import normalize_range

    with torch.no_grad():
        zt = sm.net.encode(normalize_range(torch.from_numpy(img)[None, None]))[0, :, 0, :].numpy()
    assert np.abs(z - zt).max() < 1e-3 * max(1.0, np.abs(zt).max())
    r = sm.decode(z)
    with torch.no_grad():
        pr, logit = sm.net.decode(torch.from_numpy(zt)[None, :, None, :])
    assert np.mean((r > 0) == (logit[0].numpy() > 0)) > 0.999

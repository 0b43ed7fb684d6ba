"""The 32-row ``mini`` variant (the paper's LTU OS1-32 model, 32×450 → 128×32) through the
training, export and numpy-engine path, on a tiny simulated OS1-32 drive."""

import numpy as np
import pytest
import torch

from reccodec import api, sim
from reccodec.codecs.recnet import engine
from reccodec.errors import CodecError
from reccodec.learn.model import normalize_range
from reccodec.learn.train import TrainConfig, export_weights, train
from reccodec.projection import project
from reccodec.sensor import get_sensor

OS = get_sensor("os1-32")


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("os132")
    sim.write_sequence(str(root), n_scans=3, seed=2, sensor="os1-32", sequence="05", nthreads=1)
    return root


def test_mini_trains_exports_and_runs_in_the_numpy_engine(drive, tmp_path, monkeypatch):
    ck = tmp_path / "mini.pt"
    cfg = TrainConfig(data=[str(drive)], out=str(ck), sensor="os1-32", variant="mini", steps=2, batch=2,
                      threads=1, holdout="05:2", val_every=1000)
    res = train(cfg)
    assert res["steps"] == 2 and res["train_scans"] == 2 and res["val_scans"] == 1
    assert set(res["history"][-1]) >= {"corr_proj_to_rec", "chamfer"}  # validation ran on the held-out frame
    path = export_weights(str(ck), "recnet-os1-32-test", out_dir=tmp_path)
    assert path.name.startswith("recnet-os1-32-test-") and path.suffix == ".npz"
    monkeypatch.setattr(engine, "WEIGHTS_DIR", tmp_path)
    monkeypatch.setattr(engine, "_CACHE", {})
    sm = engine.model_for_sensor(OS)
    assert sm.id == "recnet-os1-32-test" and sm.variant == "mini" and sm.latent_shape == (128, 32)
    assert sm.sha256.startswith(path.stem.rsplit("-", 1)[1])
    with pytest.raises(CodecError, match="no trained RecNet model"):
        engine.model_for_sensor(get_sensor("kitti-hdl64"))
    pts = np.fromfile(drive / "sequences" / "05" / "velodyne" / "000002.bin", np.float32).reshape(-1, 4)
    img = project(pts[:, :3], OS).range
    z = sm.encode(img)
    with torch.no_grad():
        zt = sm.net.encode(normalize_range(torch.from_numpy(img)[None, None]))[0, :, 0, :].numpy()
    assert z.shape == (128, 32) and np.abs(z - zt).max() < 1e-3 * max(1.0, np.abs(zt).max())
    r = sm.decode(z)
    with torch.no_grad():
        _, logit = sm.net.decode(torch.from_numpy(zt)[None, :, None, :])
    assert r.shape == (32, 450) and np.mean((r > 0) == (logit[0].numpy() > 0)) > 0.999
    # the codec and the descriptor pick the model up for the 32-row grid (no prior: the plain packing)
    data, out = api.compress(pts[:, :3], codec="recnet", sensor="os1-32", return_info=True)
    assert out.header["model"]["id"] == "recnet-os1-32-test"
    cloud = api.decompress(data)
    dec, header = cloud.xyz, cloud.header
    assert header["codec"] == "recnet" and len(dec) == int(np.count_nonzero(r > 0))


def test_mse_only_variant_is_recorded(drive, tmp_path):
    """--grad-weight 0 (the paper's L_MSE-only Table II variant) reaches the checkpoint and the export."""
    import json

    import torch

    ck = tmp_path / "mse.pt"
    cfg = TrainConfig(data=[str(drive)], out=str(ck), sensor="os1-32", variant="mini", steps=1, batch=2,
                      threads=1, holdout="05:2", val_every=1000, grad_weight=0.0)
    train(cfg)
    assert torch.load(ck, weights_only=False)["grad_weight"] == 0.0
    path = export_weights(str(ck), "recnet-os1-32-mse", out_dir=str(tmp_path / "models"))
    with np.load(path) as z:
        assert json.loads(str(z["__meta__"]))["grad_weight"] == 0.0

"""Retrained similarity tails shipped next to a RecNet model (the encoder and every file stay the same)."""

import copy
import shutil

import numpy as np
import pytest
import torch

from reccodec.codecs.recnet import engine
from reccodec.codecs.recnet.engine import model_for_sensor, save_tail, shipped_tail
from reccodec.errors import CodecError
from reccodec.sensor import get_sensor


@pytest.fixture()
def model():
    m = model_for_sensor(get_sensor("kitti-hdl64"))
    m.use_tail(None)
    yield m
    m.use_tail(None)
    m.use_tail("latest")


@pytest.fixture()
def weights(tmp_path, monkeypatch, model):
    """A weights folder holding the shipped files plus a perturbed tail for the model."""
    for p in engine.WEIGHTS_DIR.iterdir():
        shutil.copy(p, tmp_path / p.name)
    tail = copy.deepcopy(model.net.tail)
    with torch.no_grad():
        for p in tail.parameters():
            p.mul_(1.5)
    path = save_tail(tail, model, "tail-test-zz", {"note": "test"}, tmp_path)
    monkeypatch.setattr(engine, "WEIGHTS_DIR", tmp_path)
    return path


def _scores(model, seed=3):
    rng = np.random.default_rng(seed)
    a = torch.from_numpy(rng.normal(size=(4, 256, 1, 64)).astype(np.float32))
    b = torch.from_numpy(rng.normal(size=(4, 256, 1, 64)).astype(np.float32))
    with torch.inference_mode():
        return model.net.tail(a, b).numpy()


def test_newest_tail_for_the_model_is_used(model, weights):
    own = _scores(model)
    assert model.tail_id == model.id
    model.use_tail("latest")
    assert model.tail_id == "tail-test-zz" and weights.name.startswith("tail-test-zz-")
    tid, arrays, _ = shipped_tail(model)
    ref = model.net.tail.state_dict()
    assert tid == "tail-test-zz" and set(arrays) == set(ref)
    assert all(arrays[k].dtype == np.float16 and arrays[k].shape == tuple(ref[k].shape) for k in ref if ref[k].is_floating_point())
    assert not np.allclose(_scores(model), own)
    enc = engine.load_model(model.id).engine.legs["encoder"][0][1]
    assert np.array_equal(enc, model.engine.legs["encoder"][0][1])  # the codec path is untouched


def test_tail_for_another_model_is_ignored(model, weights, monkeypatch):
    monkeypatch.setattr(model, "sha256", "0" * 64)
    assert shipped_tail(model) is None


def test_corrupt_tail_file_is_refused(model, weights):
    data = bytearray(weights.read_bytes())
    data[-10] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CodecError, match="corrupt"):
        shipped_tail(model)

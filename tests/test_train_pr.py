"""Tail retrieval training scores candidates exactly as a query does."""

import numpy as np
import torch

from conftest import FIXTURES

from reccodec.codecs.recnet.engine import model_for_sensor
from reccodec.learn.train_pr import _aligned, mine
from reccodec.projection import project
from reccodec.search.retrieve import LatentDB, Query, encode_query
from reccodec.sensor import get_sensor


def test_training_alignment_matches_query_time():
    m = model_for_sensor(get_sensor("kitti-hdl64"))
    m.use_tail(None)
    imgs = []
    for n in (0, 90, 199):
        pts = np.fromfile(FIXTURES / f"kitti00_{n:06d}.bin", np.float32).reshape(-1, 4)[:, :3]
        img = project(pts, m.sensor).range
        imgs += [img, np.roll(img, 300, axis=1)]  # a yaw-rotated revisit of every scan
    qs = [encode_query(m, img, 8) for img in imgs]
    drive = {"db": np.stack([q.latents[0] for q in qs]), "rolls": np.stack([q.latents.astype(np.float16) for q in qs]),
             "offs": np.stack([q.rolls_px for q in qs]),
             "pos": np.array([[0, 0, 0], [1, 0, 0], [80, 0, 0], [81, 0, 0], [300, 0, 0], [301, 0, 0]], float),
             "times": np.arange(6) * 20.0}
    db, mined = mine(drive, m, k=3, min_gap=10.0)
    assert len(mined) == 6
    ref = LatentDB.from_latents(m, drive["db"])
    for i, idx, d, q, per in mined:
        assert i not in idx and (d <= 3.0).any()  # the rotated twin is always a candidate
        a, b = _aligned(db, q, idx, per)
        with torch.inference_mode():
            got = m.net.tail(torch.from_numpy(a)[:, :, None, :], torch.from_numpy(b)[:, :, None, :]).numpy()
        q32 = Query(q.latents.astype(np.float32), q.rolls_px, q.width, q.col_px)  # queries hold float32 latents
        want = ref.tail_scores(q32, idx, per)[0]
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)

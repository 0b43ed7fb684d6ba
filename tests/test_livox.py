"""Solid-state sensors with a non-repetitive (rosette) scan pattern: the simulator's presets,
the points codec on their clouds, and the sensor fit finding no rings in them."""

import dataclasses

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree

import reccodec
from reccodec import sim
from reccodec.errors import SensorError
from reccodec.learn.datasets import KittiSequence
from reccodec.sensor import estimate_sensor, estimate_table, get_sensor
from reccodec.sensor.presets import PATTERN_SPECS


@pytest.fixture(scope="module")
def scene():
    return sim.build_scene(1)


@pytest.fixture(scope="module")
def avia_scan(scene):
    """One Avia-like frame of a fifth of the rays (the pattern is the same, the test faster)."""
    bm = dataclasses.replace(sim.beam_model("livox-avia"), rays=48000)
    traj = sim.plan_trajectory(scene.layout, 3, 1)
    s = sim.Simulator(scene, bm, nthreads=1)
    return s.scan(traj.poses[1], np.random.default_rng(5), traj.poses[0], traj.poses[2])


def test_presets_are_patterns_not_lasers():
    names = {p["name"] for p in PATTERN_SPECS}
    assert {"livox-avia", "livox-mid40"} <= names
    for n in ("livox-avia", "avia", "livox-mid40"):
        bm = sim.beam_model(n)
        assert isinstance(bm, sim.PatternModel) and bm.pattern == "rosette"
    avia = sim.beam_model("livox-avia")
    assert 100_000 <= avia.rays <= 240_000 and avia.rate_hz == 10.0 and min(avia.fov) > 60
    # no range-image geometry: asking for it says why
    with pytest.raises(SensorError, match="no laser rings"):
        get_sensor("livox-avia")


def test_rosette_pattern_does_not_repeat():
    bm = sim.beam_model("livox-mid40")
    d0, slot = bm.directions(0.0)
    d1, _ = bm.directions(0.1)  # the next frame
    assert d0.shape == (bm.rays, 3) and np.allclose(np.linalg.norm(d0, axis=1), 1.0)
    assert slot.min() == 0 and slot.max() == bm.slots - 1 and np.all(np.diff(slot) >= 0)
    az = np.degrees(np.arctan2(d0[:, 1], d0[:, 0]))
    el = np.degrees(np.arcsin(d0[:, 2]))
    assert abs(az).max() <= 0.5 * bm.fov[0] + 1e-6 and abs(el).max() <= 0.5 * bm.fov[1] + 1e-6
    assert abs(az).max() > 0.45 * bm.fov[0]
    # the frames' rays differ: few of the next frame's rays within 0.01 deg of this frame's
    near = cKDTree(d0).query(d1[::50])[0] < np.radians(0.01)
    assert near.mean() < 0.5
    # no rings: the elevations fill the FOV rather than sitting on a few values
    h = np.histogram(el, bins=77, range=(-0.5 * bm.fov[1], 0.5 * bm.fov[1]))[0]
    assert np.count_nonzero(h) == 77


def test_sim_writes_livox_frames(tmp_path):
    from reccodec.cli.sim_cmd import sim as sim_cmd

    out = tmp_path / "livox"
    r = CliRunner().invoke(sim_cmd, ["--out", str(out), "--scans", "2", "--seed", "1", "--sensor", "livox-mid40",
                                     "-q", "-T", "1"])
    assert r.exit_code == 0, r.output
    assert "wrote 2 scans (livox-mid40" in r.output
    ds = KittiSequence(str(out))
    assert len(ds) == 2
    p = ds[1].points
    assert 20_000 < len(p) <= 100_000 and p.shape[1] == 4
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    assert np.all(np.abs(az) < 0.5 * 38.4 + 2.0)  # forward-looking only


def test_fit_refuses_rings_and_points_codec_keeps_the_bound(avia_scan):
    q = avia_scan
    assert len(q) > 20_000
    xyz = q[:, :3]
    assert estimate_table(xyz) is None
    s = estimate_sensor(xyz)
    assert s.lasers is None and "no laser rings" in s.description
    data, info = reccodec.compress(q, codec="points", latent=False, return_info=True)
    assert info.header["codec_params"]["ring_coded"] == 0
    back = reccodec.decompress(data)
    assert len(back.xyz) == len(q)
    err = cKDTree(back.xyz.astype(np.float64)).query(xyz.astype(np.float64))[0]
    assert err.max() <= 0.01 + 1e-6
    # every point back, each within the bound of its own input point (the codec reorders)
    assert np.allclose(np.sort(back.intensity), np.sort(q[:, 3]), atol=1e-2)

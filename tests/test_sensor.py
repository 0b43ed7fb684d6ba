from pathlib import Path

import numpy as np
import pytest

from reccodec.errors import SensorError
from reccodec.projection import pixel_directions
from reccodec.sensor import PRESETS, Sensor, estimate_sensor, get_sensor


def test_required_presets():
    k = get_sensor("kitti-hdl64")
    assert (k.fov_up, k.fov_down, k.height, k.width) == (3.0, -25.0, 64, 900)
    assert any(s.height == 64 and s.width >= 2048 for s in PRESETS.values())
    h32 = get_sensor("hdl32")
    assert (h32.fov_up, h32.fov_down, h32.height) == (10.67, -30.67, 32)
    assert get_sensor("os1-32").shape == (32, 450)
    assert get_sensor("os1-128").height == 128
    assert get_sensor("vlp16").height == 16


def test_unknown_sensor_lists_choices():
    with pytest.raises(SensorError, match="unknown sensor 'nope'.*kitti-hdl64"):
        get_sensor("nope")


def test_bad_sensor_fields():
    with pytest.raises(SensorError):
        Sensor("x", -5.0, 3.0, 64, 900)
    with pytest.raises(SensorError):
        Sensor("x", 3.0, -25.0, 0, 900)
    with pytest.raises(SensorError):
        Sensor.from_dict({"fov_up": 3.0})


def test_dict_round_trip():
    s = get_sensor("os1-128")
    assert Sensor.from_dict(s.to_dict()) == s


def test_auto_on_real_kitti(kitti_points):
    s = estimate_sensor(kitti_points)
    assert s.height == 64 and s.width == 900
    assert abs(s.fov_up - 3.0) < 1.0 and abs(s.fov_down + 25.0) < 1.0
    assert "64 rings" in s.description


def _synthetic_rings(sensor: Sensor, rng):
    """One point per pixel centre at random ranges: a perfect sensor of this geometry."""
    d = pixel_directions(sensor).reshape(-1, 3)
    r = rng.uniform(5, 50, len(d))[:, None]
    return d * r


@pytest.mark.parametrize("name", ["hdl32", "os1-128", "vlp16", "os1-32"])
def test_auto_recovers_row_count(name):
    s = get_sensor(name)
    pts = _synthetic_rings(s, np.random.default_rng(0))
    est = estimate_sensor(pts)
    assert est.height == s.height
    assert abs(est.fov_up - s.fov_up) < 2.0 and abs(est.fov_down - s.fov_down) < 2.0


def test_auto_needs_points():
    with pytest.raises(SensorError):
        estimate_sensor(np.zeros((5, 3)))


FIXTURE_SCANS = sorted((Path(__file__).resolve().parents[1] / "fixtures").glob("kitti00_*.bin"))


@pytest.mark.parametrize("path", FIXTURE_SCANS, ids=lambda p: p.name)
def test_fit_quality_on_the_kitti_fixtures(path):
    from reccodec.sensor import fit_lasers

    xyz = np.fromfile(path, np.float32).reshape(-1, 4)[:, :3]
    # file order: the first look snaps to the preset, and the full fit keeps nearly every point
    s = estimate_sensor(xyz)
    assert s.name == "kitti-hdl64" and "rings of preset kitti-hdl64" in s.description
    full = fit_lasers(xyz)
    assert full.method == "firing order" and 62 <= full.rings <= 66 and full.share > 0.96
    # shuffled: the elevation histogram's peaks (no ring ids, no firing order)
    shuffled = xyz[np.random.default_rng(0).permutation(len(xyz))]
    fit = fit_lasers(shuffled)
    assert fit.method == "clustering" and 45 <= fit.rings <= 90 and fit.share > 0.45, fit.summary()
    assert estimate_sensor(shuffled).height == 64

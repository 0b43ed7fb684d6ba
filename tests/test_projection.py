import numpy as np
import pytest

from reccodec.projection import pixel_directions, project, unproject
from reccodec.sensor import get_sensor

K = get_sensor("kitti-hdl64")


def test_eq1_pixel_of_known_points():
    # yaw 0 -> u = W/2; yaw +90° -> u = W/4; elevation f_up - tiny -> row 0; f_down + tiny -> last row
    pts = np.array(
        [
            [10.0, 0.0, 0.0],
            [0.0, 10.0, 0.0],
            [10 * np.cos(np.radians(2.99)), 0.0, 10 * np.sin(np.radians(2.99))],
            [10 * np.cos(np.radians(-24.99)), 0.0, 10 * np.sin(np.radians(-24.99))],
        ]
    )
    ri = project(pts, K)
    v0 = int((1 - (0 + 25) / 28) * 64)
    assert ri.index[v0, 450] == 0
    assert ri.index[v0, 225] == 1
    assert ri.index[0, 450] == 2
    assert ri.index[63, 450] == 3
    assert ri.stats.kept == 4


def test_nearest_point_wins():
    d = np.array([1.0, 0.2, -0.1])
    d /= np.linalg.norm(d)
    pts = np.stack([d * 20, d * 5, d * 12])
    ri = project(pts, K)
    assert ri.stats.kept == 1 and ri.stats.occluded == 2
    assert ri.range[ri.mask][0] == pytest.approx(5.0, abs=1e-5)
    assert ri.index[ri.mask][0] == 1


def test_drops_are_counted():
    pts = np.array(
        [
            [np.nan, 0, 0],
            [np.inf, 1, 1],
            [0, 0, 0],
            [0.0, 0.0, 10.0],  # straight up: outside +3/-25
            [10.0, 0.0, 0.0],
        ]
    )
    st = project(pts, K).stats
    assert (st.nonfinite, st.zero_range, st.out_of_fov, st.kept) == (2, 1, 1, 1)
    assert st.input == 5 and st.dropped == 4


def test_max_range_counted():
    s = get_sensor({"name": "t", "fov_up": 3, "fov_down": -25, "height": 64, "width": 900, "max_range": 50.0})
    st = project(np.array([[60.0, 0, 0], [40.0, 0, 0.0]]), s).stats
    assert st.beyond_max_range == 1 and st.kept == 1


def test_inverse_hits_pixel_centres(kitti_points):
    ri = project(kitti_points, K)
    pts = unproject(ri.range, K)
    assert len(pts) == ri.stats.kept
    back = project(pts, K)
    # every reconstructed point falls back in its own pixel with its own range
    assert np.array_equal(back.mask, ri.mask)
    assert np.allclose(back.range[ri.mask], ri.range[ri.mask], atol=1e-4)


def test_real_scan_kept_and_ranges(kitti_points):
    ri = project(kitti_points, K)
    st = ri.stats
    assert st.input == len(kitti_points)
    assert st.kept + st.occluded + st.dropped == st.input
    assert 40_000 < st.kept < 50_000
    r = np.linalg.norm(kitti_points[:, :3].astype(np.float64), axis=1)
    idx = ri.index[ri.mask]
    assert np.allclose(ri.range[ri.mask], r[idx], atol=1e-5)


def test_directions_unit():
    d = pixel_directions(get_sensor("os1-32"))
    assert d.shape == (32, 450, 3)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)

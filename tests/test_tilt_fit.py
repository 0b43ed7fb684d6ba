"""A spinning sensor mounted tilted (NCLT's HDL-32E) is fitted as a rotation plus a laser table:
the table's tilt takes the cloud to the sensor's frame, where the points lie on its rings."""

import numpy as np
import pytest

import reccodec
from reccodec import sim
from reccodec.sensor import LaserTable, Sensor, estimate_sensor, estimate_table, tilt_matrix
from reccodec.sensor.lasers import rotate
from reccodec.sensor.quick import rotation_tilt


@pytest.fixture(scope="module")
def hdl32_scan():
    scene = sim.build_scene(1)
    traj = sim.plan_trajectory(scene.layout, 3, 1)
    s = sim.Simulator(scene, "hdl32", nthreads=1)
    return s.scan(traj.poses[1], np.random.default_rng(2), traj.poses[0], traj.poses[2])


def _tilted(q, roll, pitch):
    out = q.copy()
    out[:, :3] = rotate(q[:, :3], tilt_matrix((roll, pitch))).astype(np.float32)
    return out


def _ring_coded(q, table):
    """Bytes and the share of points the points codec codes on rings, for ``q`` coded against
    ``table`` (None: the codec's own choice)."""
    sensor = None if table is None else Sensor("custom", 60.0, -60.0, len(table), 1024, lasers=table)
    data, info = reccodec.compress(q, codec="points", latent=False, return_info=True,
                                   **({} if sensor is None else {"sensor": sensor}))
    return len(data), info.header["codec_params"]["ring_coded"] / len(q)


def _axis_error(tilt, roll, pitch):
    """Degrees between the fitted spin axis and the true one."""
    R = tilt_matrix(tilt) @ tilt_matrix((roll, pitch))  # cloud→sensor after sensor→cloud
    return float(np.degrees(np.arccos(min(1.0, abs(R[2, 2])))))


def test_rotation_tilt_inverts_tilt_matrix():
    for t in ((3.0, -7.0), (-12.0, 9.5), (0.0, 15.0)):
        assert np.allclose(rotation_tilt(tilt_matrix(t)), t, atol=1e-9)
    # a yaw in front changes nothing: only the spin axis counts
    yaw = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.allclose(tilt_matrix(rotation_tilt(yaw @ tilt_matrix((4.0, 5.0))))[2], tilt_matrix((4.0, 5.0))[2])


@pytest.mark.parametrize("case", [("kitti", 10.0, -7.0, False), ("kitti", 5.0, 12.0, True),
                                  ("hdl32", 8.0, -6.0, False), ("hdl32", 0.0, 15.0, True)])
def test_tilted_scan_fits_rotation_and_rings(case, hdl32_scan):
    name, roll, pitch, shuffle = case
    if name == "kitti":
        q = np.fromfile(__import__("pathlib").Path(__file__).resolve().parents[1] / "fixtures" / "kitti00_000000.bin",
                        np.float32).reshape(-1, 4)
    else:
        q = hdl32_scan
    if shuffle:
        q = q[np.random.default_rng(0).permutation(len(q))]
    t = _tilted(q, roll, pitch)
    table = estimate_table(t[:, :3])
    assert table is not None and table.tilt is not None
    assert _axis_error(table.tilt, roll, pitch) < 0.15
    assert len(table) == (64 if name == "kitti" else 32)  # the preset's lasers, tilted
    sensor = estimate_sensor(t[:, :3])
    assert sensor.laser_rows and sensor.lasers.tilt is not None
    # in the fitted frame most points lie on a ring, as many as on the untilted scan
    a = table.assign(t[:, :3])
    g = table.spacing()
    on = np.mean((a.row >= 0) & (np.abs(a.residual) <= 0.35 * g[np.maximum(a.row, 0)]))
    straight = estimate_table(q[:, :3])
    a0 = straight.assign(q[:, :3])
    g0 = straight.spacing()
    on0 = np.mean((a0.row >= 0) & (np.abs(a0.residual) <= 0.35 * g0[np.maximum(a0.row, 0)]))
    assert on >= 0.98 * on0 and (on >= 0.9 or name == "kitti"), (on, on0)
    # coded in the fitted frame (the rotation taken off, as a payload carrying it would), the
    # scan costs what the untilted one does, with at least 90 % of its points on rings
    flat = LaserTable(table.elevations, table.offsets, table.azimuth_step, None)
    back = t.copy()
    back[:, :3] = rotate(t[:, :3], tilt_matrix(table.tilt)).astype(np.float32)
    b_back, share_back = _ring_coded(back, flat)
    b_straight, share_straight = _ring_coded(q, None)
    assert b_back <= 1.1 * b_straight, (b_back, b_straight)
    assert share_back >= min(0.9, 0.95 * share_straight), (share_back, share_straight)

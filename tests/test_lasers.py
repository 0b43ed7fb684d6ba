"""The laser model: tables, presets, --sensor auto's fit (ring field, firing order, clustering),
tilt, strays, and the one-row-per-laser projection of fitted sensors."""

import numpy as np
import pytest

from reccodec.errors import SensorError
from reccodec.projection import project, unproject
from reccodec.sensor import (PRESETS, LaserTable, Sensor, estimate_sensor, fit_lasers, get_sensor,
                             tilt_matrix)

# A 128-beam sensor with non-uniform beams over -25..+15 deg: sparse at the ends, 0.14 deg
# apart around the horizon.
NONUNIFORM_128 = tuple(np.round(np.r_[np.linspace(15, 5, 10, endpoint=False), np.linspace(5, -6, 80, endpoint=False),
                                      np.linspace(-6, -25, 38)], 4).tolist())


def spin(elevations, columns=1800, offsets=None, seed=0, dropout=0.1):
    """A spinning scan in firing order (ring after ring, each ring a turn from straight ahead):
    walls at 8..40 m and a ground plane 1.7 m below; returns (xyz, ring)."""
    rng = np.random.default_rng(seed)
    e = np.radians(np.asarray(elevations, float))
    o = np.zeros(len(e)) if offsets is None else np.asarray(offsets, float)
    az = np.arange(columns) * 2 * np.pi / columns
    wall = 8 + 32 * (0.5 + 0.5 * np.sin(3 * az + 1.0)) ** 2
    pts, rings = [], []
    for k, (ek, ok) in enumerate(zip(e, o)):
        rho = wall.copy()
        down = np.tan(ek) < 0
        if down:
            rho = np.minimum(rho, (1.7 + ok) / -np.tan(ek))
        keep = rng.random(columns) > dropout
        r = rho[keep] * (1 + 0.0005 * rng.standard_normal(keep.sum()))
        a = az[keep]
        pts.append(np.stack([r * np.cos(a), r * np.sin(a), r * np.tan(ek) + ok], axis=1))
        rings.append(np.full(keep.sum(), k))
    return np.concatenate(pts).astype(np.float32), np.concatenate(rings)


def strays(n, rng, lo=4.0, hi=6.0):
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(lo, hi, n))
    r = rng.uniform(5, 50, n)
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1).astype(np.float32)


# --------------------------------------------------------------------------- tables and presets

def test_table_validation_and_round_trip():
    t = LaserTable((2.0, 0.0, -2.0), (0.1, 0.1, 0.0), 0.2, (1.0, -2.0))
    assert LaserTable.from_dict(t.to_dict()) == t
    assert t.edges == (3.0, -3.0) and t.columns == 1800
    with pytest.raises(SensorError):
        LaserTable((0.0, 1.0))  # not top first
    with pytest.raises(SensorError):
        LaserTable((1.0, 0.0), (0.1,))
    with pytest.raises(SensorError):
        LaserTable.from_dict({"elevations": "x"})


def test_assign_uses_offsets():
    t = LaserTable((0.0, -1.0), (0.2, 0.0), 0.2)
    # a return of the upper laser (origin 0.2 m up, horizontal) at 5 m appears at +2.3 deg
    a = t.assign(np.array([[5.0, 0.0, 0.2], [50.0, 0.0, 50 * np.tan(np.radians(-1.0))], [5.0, 0.0, 3.0]]))
    assert a.row.tolist() == [0, 1, -1]
    assert abs(a.residual[0]) < 1e-6 and abs(a.range[0] - 5.0) < 1e-9


def test_presets_carry_tables():
    v = get_sensor("vlp16").lasers
    assert v.elevations == tuple(float(x) for x in range(15, -16, -2))
    h = get_sensor("hdl32").lasers
    assert len(h) == 32 and h.elevations[0] == 10.67 and h.elevations[-1] == -30.67
    assert np.allclose(-np.diff(h.elevations), 4 / 3, atol=2e-3)
    for name in ("os1-32", "os1-64", "os1-128"):
        t = PRESETS[name].lasers
        assert len(t) == PRESETS[name].height and np.allclose(np.diff(t.elevations), np.diff(t.elevations)[0])
    k = get_sensor("kitti-hdl64").lasers
    assert len(k) == 64 and k.offsets is not None and k is get_sensor("hdl64").lasers


def test_preset_header_dict_unchanged():
    for s in PRESETS.values():
        d = s.to_dict()
        assert list(d) == ["name", "fov_up", "fov_down", "height", "width"]
        assert Sensor.from_dict(d) == s and Sensor.from_dict(d).lasers is s.lasers
        assert "lasers" in s.to_dict(lasers=True)
    # unknown keys are ignored; an explicit table is kept
    d = dict(get_sensor("vlp16").to_dict(lasers=True), future_key=1)
    assert Sensor.from_dict(d) == get_sensor("vlp16")
    with pytest.raises(SensorError):
        Sensor.from_dict(dict(get_sensor("vlp16").to_dict(), projection="cubic"))


# --------------------------------------------------------------------------- the fit

@pytest.fixture(scope="module")
def kitti(kitti_path):
    return np.fromfile(kitti_path, dtype=np.float32).reshape(-1, 4)[:, :3]


def test_kitti_firing_order(kitti):
    fit = fit_lasers(kitti)
    assert fit.method == "firing order" and 62 <= fit.rings <= 66 and fit.share > 0.97
    assert 1.5 < fit.table.elevations[0] < 2.5 and fit.table.offsets is not None
    assert 0.16 < fit.table.azimuth_step < 0.19
    s = estimate_sensor(kitti)
    assert s.name == "kitti-hdl64" and s.shape == (64, 900) and not s.laser_rows
    assert "64 rings of preset kitti-hdl64" in s.description and "% of them on a ring" in s.description


def test_first_look_on_a_subsample_agrees_with_the_full_fit(kitti):
    # estimate_sensor tries the presets on every k-th point in file order first; it must pick
    # what the full fit picks, and leave sensors no preset matches to the full fit
    first = fit_lasers(kitti, stride=15)
    full = fit_lasers(kitti)
    assert "fitted on 1 in 15 points" in first.notes and first.rings == full.rings
    d = np.abs(np.subtract(first.table.elevations, full.table.elevations))
    assert np.median(d) < 0.02 and d.max() < 0.2  # degrees; laser spacing ~0.4
    assert abs(first.table.azimuth_step - full.table.azimuth_step) < 0.01  # scaled back to one firing
    assert np.count_nonzero(first.row >= 0) < 0.1 * len(kitti)
    s = estimate_sensor(kitti)
    assert s.name == "kitti-hdl64" and "rings of preset kitti-hdl64 in the elevations of 4000" in s.description
    xyz, _ = spin(NONUNIFORM_128, columns=1024)  # 128 beams no preset has: the full fit's table
    s = estimate_sensor(xyz)
    assert s.name == "auto" and s.laser_rows and "128 rings from firing order" in s.description
    # an unordered cloud's first look clusters the elevation histogram of its subsample
    look = fit_lasers(xyz[np.random.default_rng(0).permutation(len(xyz))], stride=4)
    assert look.method == "clustering" and "fitted on 1 in 4 points" in look.notes


@pytest.mark.parametrize("where", ["appended", "interleaved"])
def test_kitti_with_stray_points_above_the_fan(kitti, where):
    rng = np.random.default_rng(3)
    s = strays(int(0.003 * len(kitti)), rng)
    if where == "appended":
        pts = np.concatenate([kitti, s])
        is_stray = np.r_[np.zeros(len(kitti), bool), np.ones(len(s), bool)]
    else:
        at = np.sort(rng.choice(len(kitti), len(s), replace=False))
        pts = np.insert(kitti, at, s, axis=0)
        is_stray = np.insert(np.zeros(len(kitti), bool), at, True)
    assert np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))).max() > 5.5
    fit = fit_lasers(pts)
    assert np.mean(fit.row[is_stray] == -1) > 0.95  # strays stay off the rings
    assert fit.table.elevations[0] < 2.5
    assert estimate_sensor(pts).name == "kitti-hdl64"


def test_hdl32_with_strays_far_below_the_fan():
    xyz, _ = spin(get_sensor("hdl32").lasers.elevations, columns=2048)
    s = strays(int(0.003 * len(xyz)), np.random.default_rng(4), -60.0, -40.0)
    for pts in (np.concatenate([xyz, s]), np.concatenate([xyz, s])[np.random.default_rng(5).permutation(len(xyz) + len(s))]):
        fit = fit_lasers(pts)
        assert fit.rings == 32 and fit.table.elevations[-1] > -31.0, fit.summary()
        assert estimate_sensor(pts).name == "hdl32"


def test_ring_field_wins_and_bad_ring_fields_are_ignored():
    table = get_sensor("vlp16").lasers
    xyz, ring = spin(table.elevations)
    perm = np.random.default_rng(1).permutation(len(xyz))  # order lost: the field still says it
    xyz, ring = xyz[perm], ring[perm]
    fit = fit_lasers(xyz, ring=15 - ring)
    assert fit.method == "ring field" and fit.rings == 16 and fit.share > 0.99
    assert np.allclose(fit.table.elevations, table.elevations, atol=0.02)
    assert (fit.row == ring).mean() > 0.99  # rows are top first whatever the file's numbering
    assert estimate_sensor(xyz, ring=ring).name == "vlp16"
    for bad, note in ((ring + 5000, "out of range"), (ring + 0.5, "out of range"),
                      (np.random.default_rng(2).integers(0, 16, len(ring)), "inconsistent")):
        fit = fit_lasers(xyz, ring=bad)
        assert fit.method == "clustering" and fit.rings == 16, fit.summary()
        assert any(note in n for n in fit.notes)


@pytest.mark.parametrize("name", ["vlp16", "hdl32", "os1-32"])
def test_shuffled_file_by_clustering(name):
    s = get_sensor(name)
    xyz, _ = spin(s.lasers.elevations, columns=1024)
    xyz = xyz[np.random.default_rng(0).permutation(len(xyz))]
    fit = fit_lasers(xyz)
    assert fit.method == "clustering" and fit.rings == len(s.lasers) and fit.share > 0.97
    assert estimate_sensor(xyz).name == name


def test_nonuniform_128_gets_a_row_per_laser():
    xyz, ring = spin(NONUNIFORM_128, columns=1024)
    s = estimate_sensor(xyz)
    assert s.name == "auto" and s.laser_rows and s.height == 128
    assert np.allclose(s.lasers.elevations, NONUNIFORM_128, atol=0.03)
    img = project(xyz, s)
    assert img.stats.out_of_fov == 0
    rows = np.nonzero(img.index >= 0)[0]
    assert np.mean(ring[img.index[img.index >= 0]] == rows) > 0.99
    # eq. (1) with 128 uniform rows over the same FOV merges the dense middle beams
    uniform = Sensor("u", s.fov_up, s.fov_down, 128, s.width)
    assert img.stats.kept > 1.3 * project(xyz, uniform).stats.kept


def test_tilted_32_beam_is_compensated_not_misfitted():
    table = get_sensor("hdl32").lasers
    xyz, ring = spin(table.elevations, columns=2048)
    tilted = xyz @ tilt_matrix((2.0, -4.0))  # the cloud's frame is the sensor's rotated
    for order in ("firing", "shuffled"):
        pts = tilted if order == "firing" else tilted[np.random.default_rng(0).permutation(len(tilted))]
        fit = fit_lasers(pts)
        roll, pitch = fit.table.tilt
        assert abs(roll - 2.0) < 0.3 and abs(pitch + 4.0) < 0.3, fit.summary()
        assert fit.rings == 32 and fit.share > 0.97
        assert abs(fit.table.elevations[0] - 10.67) < 0.3 and abs(fit.table.elevations[-1] + 30.67) < 0.3
    s = estimate_sensor(tilted)
    assert s.laser_rows and s.lasers.tilt is not None  # never snapped to the untilted preset
    img = project(tilted, s)
    back = unproject(img.range, s)
    # decoded points sit in the cloud's (tilted) frame again: compare with nearest inputs
    from scipy.spatial import cKDTree

    d, _ = cKDTree(tilted).query(back)
    assert np.percentile(d, 99) < 0.2


def test_laser_rows_round_trip_in_header_and_codec():
    from reccodec import api

    xyz, _ = spin(NONUNIFORM_128, columns=1024)
    data, res = api.compress(xyz, codec="range", sensor="auto", latent=False, return_info=True)
    h = res.header["sensor"]
    assert h["projection"] == "lasers" and len(h["lasers"]["elevations"]) == 128
    pts = api.decompress(data).xyz
    assert len(pts) == res.stats.kept > 0.9 * len(xyz)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xyz).query(pts)
    assert np.percentile(d, 99) < 0.15  # azimuth quantisation to pixel centres only


def test_degenerate_clouds():
    with pytest.raises(SensorError, match="away from the origin"):
        estimate_sensor(np.zeros((5, 3)))
    few = estimate_sensor(np.array([[10.0, 0.0, 1.0], [0.0, 5.0, -2.0]]))
    assert few.fov_down < np.degrees(np.arctan2(-2, 5)) and few.fov_up > np.degrees(np.arctan2(1, 10))
    same = np.tile([[10.0, 2.0, -1.0]], (500, 1))
    s = estimate_sensor(same)
    assert s.name and s.fov_up > s.fov_down
    rng = np.random.default_rng(0)
    blob = rng.normal(size=(5000, 3)) * 1e6
    blob[::7] = np.nan
    s = estimate_sensor(blob[np.isfinite(blob).all(1)])
    assert -90 <= s.fov_down < s.fov_up <= 90 and not s.laser_rows

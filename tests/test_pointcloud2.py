"""PointCloud2 parsing and packing: layouts, datatypes, padding, byte order, organised clouds."""

from types import SimpleNamespace

import numpy as np
import pytest

from bagdata import lidar_points, make_msg
from reccodec.errors import FormatError
from reccodec.formats.pointcloud2 import pack_pointcloud2, parse_pointcloud2, split_stamp, stamp_ns


def _xyz(c):
    return np.stack([c["x"], c["y"], c["z"]], axis=1)


def test_plain_cloud_fields_stamp_and_frame():
    c = lidar_points(500)
    stamp = 1_700_000_000_123_456_789
    p = parse_pointcloud2(make_msg(c, stamp=stamp, frame_id="os_lidar"))
    assert p.stamp_ns == stamp and p.frame_id == "os_lidar"
    np.testing.assert_array_equal(p.xyz, _xyz(c))
    np.testing.assert_array_equal(p.intensity, c["intensity"])
    np.testing.assert_array_equal(p.attrs["ring"], c["ring"])
    assert p.attrs["ring"].dtype == np.uint16
    np.testing.assert_array_equal(p.attrs["t"], c["t"])
    assert p.nonfinite == 0


@pytest.mark.parametrize("ros1", [False, True])
def test_odd_field_order_padding_and_row_step(ros1):
    c = lidar_points(300, seed=1)
    # ring first, then a gap, z before x, intensity last; 40-byte points and 7 bytes after each row
    layout = [("ring", 0), ("z", 8), ("t", 12), ("x", 20), ("y", 24), ("intensity", 32)]
    p = parse_pointcloud2(make_msg(c, layout=layout, point_step=40, height=3, row_pad=7, ros1=ros1))
    np.testing.assert_array_equal(p.xyz, _xyz(c))
    np.testing.assert_array_equal(p.attrs["ring"], c["ring"])
    np.testing.assert_array_equal(p.intensity, c["intensity"])


def test_big_endian():
    c = lidar_points(200, seed=2)
    msg = make_msg(c, bigendian=True)
    p = parse_pointcloud2(msg)
    np.testing.assert_array_equal(p.xyz, _xyz(c))
    np.testing.assert_array_equal(p.attrs["ring"], c["ring"])
    # the same bytes read as little-endian would be garbage: the flag is honoured
    msg.is_bigendian = False
    assert not np.array_equal(parse_pointcloud2(msg).attrs["ring"], c["ring"])


@pytest.mark.parametrize("dtype", ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"])
def test_every_datatype(dtype):
    vals = np.arange(-5, 5) if dtype[0] != "u" else np.arange(10)
    cols = {"x": vals.astype(dtype), "y": (vals * 2).astype(dtype), "z": np.ones(10, dtype), "intensity": (vals + 7).astype(dtype)}
    p = parse_pointcloud2(make_msg(cols))
    np.testing.assert_array_equal(p.xyz[:, 0], vals.astype(dtype).astype(np.float32))
    np.testing.assert_array_equal(p.xyz[:, 1], (vals * 2).astype(dtype).astype(np.float32))
    np.testing.assert_array_equal(p.intensity, (vals + 7).astype(dtype).astype(np.float32))
    assert p.xyz.dtype == np.float32


def test_organised_cloud_nan_padding_row_major():
    h, w = 4, 50
    c = lidar_points(h * w, seed=3)
    holes = np.zeros(h * w, bool)
    holes[::7] = True
    c["x"][holes] = np.nan
    c["y"][holes[::-1]] = np.inf  # some rows with other non-finite padding
    p = parse_pointcloud2(make_msg(c, height=h))
    keep = np.isfinite(_xyz(c)).all(axis=1)
    assert p.height == h and p.width == w
    assert p.nonfinite == int((~keep).sum()) > 0
    np.testing.assert_array_equal(p.xyz, _xyz(c)[keep])
    np.testing.assert_array_equal(p.attrs["ring"], c["ring"][keep])  # attributes stay aligned
    np.testing.assert_array_equal(p.intensity, c["intensity"][keep])


def test_count_greater_than_one_and_unknown_datatype_skipped():
    c = lidar_points(64, seed=4)
    cols = {"x": c["x"], "rgb": np.arange(64, dtype=np.float32), "y": c["y"], "z": c["z"]}
    msg = make_msg(cols, counts={"rgb": 3})
    p = parse_pointcloud2(msg)
    np.testing.assert_array_equal(p.xyz, _xyz(c))
    msg.fields[1].datatype = 42  # a datatype from the future: its bytes are padding to us
    np.testing.assert_array_equal(parse_pointcloud2(msg).xyz, _xyz(c))


def test_empty_cloud():
    cols = {k: np.zeros(0, np.float32) for k in "xyz"}
    p = parse_pointcloud2(make_msg(cols, point_step=16))
    assert len(p) == 0 and p.xyz.shape == (0, 3)


@pytest.mark.parametrize("break_it, needle", [
    (lambda m: setattr(m, "data", m.data[:-5]), "needs"),
    (lambda m: setattr(m, "row_step", 3), "row_step"),
    (lambda m: setattr(m.fields[0], "offset", 1000), "outside point_step"),
    (lambda m: setattr(m, "fields", m.fields[1:]), "no x field"),
])
def test_malformed_messages_are_one_line_errors(break_it, needle):
    msg = make_msg(lidar_points(20))
    break_it(msg)
    with pytest.raises(FormatError, match=needle) as e:
        parse_pointcloud2(msg)
    assert "\n" not in str(e.value)


def test_pack_roundtrip_layout():
    c = lidar_points(100, seed=5)
    fields, step, data = pack_pointcloud2(_xyz(c), c["intensity"], c["ring"])
    assert [f[0] for f in fields] == ["x", "y", "z", "intensity", "ring"] and step == 20
    assert [f[2] for f in fields] == [7, 7, 7, 7, 4]  # FLOAT32 x4, UINT16 ring
    msg = SimpleNamespace(height=1, width=100, point_step=step, row_step=step * 100, is_bigendian=False, data=data,
                          fields=[SimpleNamespace(name=a, offset=o, datatype=d, count=k) for a, o, d, k in fields])
    p = parse_pointcloud2(msg)
    np.testing.assert_array_equal(p.xyz, _xyz(c))
    np.testing.assert_array_equal(p.attrs["ring"], c["ring"])
    with pytest.raises(FormatError, match="UINT16"):
        pack_pointcloud2(_xyz(c), None, np.full(100, 70000))
    ring = np.arange(100, dtype=np.int16) - 3  # a codec's "no ring" (-1) is written as 65535
    msg.data = pack_pointcloud2(_xyz(c), c["intensity"], ring)[2]
    assert list(parse_pointcloud2(msg).attrs["ring"][:4]) == [65535, 65535, 65535, 0]


def test_stamp_split_is_exact():
    for ns in (0, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789, 2**62 + 12345):
        sec, nsec = split_stamp(ns)
        assert stamp_ns(SimpleNamespace(sec=sec, nanosec=nsec)) == ns and 0 <= nsec < 1_000_000_000

"""Tests for reccodec.formats: round trips, suffix dispatch, malformed input, atomic writes."""

from __future__ import annotations

import os
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from reccodec.errors import FormatError
from reccodec.formats import FORMATS, PointCloud, format_for_path, read_points, write_points
from reccodec.formats import lzf

SCAN = Path(__file__).resolve().parents[1] / "fixtures" / "kitti00_000000.bin"


@pytest.fixture(scope="module")
def scan() -> PointCloud:
    return read_points(SCAN)


@pytest.fixture(scope="module")
def small(scan) -> PointCloud:
    return PointCloud(scan.xyz[::10].copy(), scan.intensity[::10].copy())


def _same(a: PointCloud, b: PointCloud, intensity: bool = True) -> None:
    assert a.xyz.dtype == np.float32 and a.xyz.flags.c_contiguous and a.xyz.shape == b.xyz.shape
    np.testing.assert_array_equal(a.xyz, b.xyz)
    if intensity:
        assert a.intensity is not None and a.intensity.dtype == np.float32
        np.testing.assert_array_equal(a.intensity, b.intensity)


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# --- the fixture scan -------------------------------------------------------------------------


def test_read_kitti_scan(scan):
    assert len(scan) == 124_668
    assert scan.xyz.shape == (124_668, 3) and scan.xyz.dtype == np.float32
    assert scan.intensity.shape == (124_668,)
    raw = np.fromfile(SCAN, dtype="<f4").reshape(-1, 4)
    np.testing.assert_array_equal(scan.xyz, raw[:, :3])
    np.testing.assert_array_equal(scan.intensity, raw[:, 3])


def test_registry_names():
    assert set(FORMATS) == {"bin", "pcd", "ply", "npy", "las"}


# --- round trips ------------------------------------------------------------------------------

FULL = [
    ("a.bin", {}),
    ("a.pcd", {}),
    ("a.pcd", {"pcd_data": "binary"}),
    ("a.pcd", {"pcd_data": "binary_compressed"}),
    ("a.ply", {}),
    ("a.ply", {"ply_format": "binary_little_endian"}),
    ("a.npy", {}),
]
SMALL = [("a.pcd", {"pcd_data": "ascii"}), ("a.ply", {"ply_format": "ascii"})]


@pytest.mark.parametrize("name,opts", FULL)
def test_round_trip_full_scan(tmp_path, scan, name, opts):
    p = tmp_path / name
    write_points(p, scan, **opts)
    _same(read_points(p), scan)
    assert _leftovers(tmp_path) == [name]


@pytest.mark.parametrize("name,opts", SMALL)
def test_round_trip_ascii(tmp_path, small, name, opts):
    p = tmp_path / name
    write_points(p, small, **opts)
    assert b"ascii" in p.read_bytes()[:200]
    _same(read_points(p), small)


@pytest.mark.parametrize("name,opts", FULL + SMALL)
def test_round_trip_without_intensity(tmp_path, small, name, opts):
    p = tmp_path / name
    write_points(p, PointCloud(small.xyz, None), **opts)
    back = read_points(p)
    np.testing.assert_array_equal(back.xyz, small.xyz)
    if name.endswith(".bin"):
        np.testing.assert_array_equal(back.intensity, np.zeros(len(small), np.float32))
    else:
        assert back.intensity is None


@pytest.mark.parametrize("name,opts", FULL + SMALL)
def test_non_finite_points_are_kept(tmp_path, name, opts):
    xyz = np.array([[1, 2, 3], [np.nan, 0, 0], [np.inf, -np.inf, 1], [0.1, 0.2, 0.3]], np.float32)
    cloud = PointCloud(xyz, np.array([0.5, np.nan, 1.0, 0.0], np.float32))
    p = tmp_path / name
    write_points(p, cloud, **opts)
    back = read_points(p)
    assert len(back) == 4
    np.testing.assert_array_equal(back.xyz, xyz)  # NaN == NaN here
    np.testing.assert_array_equal(back.intensity, cloud.intensity)


def test_empty_cloud_round_trip(tmp_path):
    empty = PointCloud(np.zeros((0, 3), np.float32), np.zeros(0, np.float32))
    for name, opts in FULL + SMALL:
        p = tmp_path / name
        write_points(p, empty, **opts)
        assert len(read_points(p)) == 0, (name, opts)


def test_pcd_binary_compressed_is_smaller_and_exact(tmp_path, scan):
    p = tmp_path / "c.pcd"
    write_points(p, scan, pcd_data="binary_compressed")
    data = p.read_bytes()
    assert b"DATA binary_compressed\n" in data
    assert len(data) < 0.95 * len(scan) * 16
    _same(read_points(p), scan)


def test_las_round_trip(tmp_path, small):
    import laspy  # noqa: F401  (a test dependency)
    p = tmp_path / "a.las"
    write_points(p, small)
    back = read_points(p)
    assert back.xyz.dtype == np.float32 and len(back) == len(small)
    assert np.abs(back.xyz - small.xyz).max() <= 0.5e-4 + 1e-5  # default las_scale 1e-4
    np.testing.assert_array_equal(back.intensity, small.intensity)  # float reflectance kept exactly
    write_points(p, small, las_scale=0.01)
    assert np.abs(read_points(p).xyz - small.xyz).max() > 1e-4


def test_las_integer_intensity(tmp_path, small):
    import laspy
    inten = np.arange(len(small), dtype=np.float32) % 4096
    p = tmp_path / "a.las"
    write_points(p, PointCloud(small.xyz, inten))
    las = laspy.read(p)
    assert list(las.point_format.extra_dimension_names) == []
    np.testing.assert_array_equal(np.asarray(las.intensity), inten.astype(np.uint16))
    np.testing.assert_array_equal(read_points(p).intensity, inten)


def test_las_rejects_non_finite(tmp_path):
    import laspy  # noqa: F401  (a test dependency)
    p = tmp_path / "a.las"
    with pytest.raises(FormatError, match="non-finite"):
        write_points(p, PointCloud(np.array([[np.nan, 0, 0]], np.float32), None))
    assert not p.exists()


def test_laz_needs_backend_or_works(tmp_path, small):
    import laspy  # noqa: F401  (a test dependency)
    p = tmp_path / "a.laz"
    try:
        write_points(p, small)
    except FormatError as e:
        assert "LAZ backend" in str(e) and str(p) in str(e)
        assert _leftovers(tmp_path) == []
    else:
        assert np.abs(read_points(p).xyz - small.xyz).max() < 1e-4


def test_missing_laspy_is_a_format_error(tmp_path, small, monkeypatch):
    monkeypatch.setitem(sys.modules, "laspy", None)  # import laspy -> ImportError
    with pytest.raises(FormatError, match="needs the optional laspy package"):
        write_points(tmp_path / "a.las", small)
    (tmp_path / "b.las").write_bytes(b"LASF" + bytes(400))
    with pytest.raises(FormatError, match="reading .las needs the optional laspy package"):
        read_points(tmp_path / "b.las")
    assert _leftovers(tmp_path) == ["b.las"]


# --- suffixes and overrides ---------------------------------------------------------------------


def test_format_for_path():
    assert format_for_path("x/scan.bin") == "bin"
    assert format_for_path("SCAN.PCD") == "pcd"
    assert format_for_path(Path("a.Ply")) == "ply"
    assert format_for_path("a.npy") == "npy"
    assert format_for_path("a.las") == "las" and format_for_path("a.LAZ") == "las"
    assert format_for_path("a.txt", "pcd") == "pcd"
    assert format_for_path("a.bin", "PLY") == "ply"
    assert format_for_path("a.bin", ".npy") == "npy"


def test_unknown_suffix_lists_supported():
    with pytest.raises(FormatError, match=r"\.bin.*\.pcd.*\.ply") as e:
        format_for_path("scan.xyz")
    assert "scan.xyz" in str(e.value)
    with pytest.raises(FormatError, match="no suffix"):
        read_points("scanfile")
    with pytest.raises(FormatError, match="unknown point format"):
        format_for_path("a.bin", "e57")


def test_override_reads_and_writes_other_format(tmp_path, small):
    p = tmp_path / "cloud.dat"
    write_points(p, small, format="pcd")
    assert p.read_bytes().startswith(b"# .PCD")
    _same(read_points(p, format="pcd"), small)
    with pytest.raises(FormatError):
        read_points(p)  # .dat is not a known suffix
    q = tmp_path / "really_pcd.bin"
    write_points(q, small, format="pcd")
    with pytest.raises(FormatError):
        read_points(q, format="ply")


def test_write_options_checked(tmp_path, small):
    with pytest.raises(FormatError, match="pcd_data"):
        write_points(tmp_path / "a.pcd", small, pcd_data="zip")
    with pytest.raises(FormatError, match="unknown write option"):
        write_points(tmp_path / "a.pcd", small, colour="red")
    write_points(tmp_path / "a.bin", small, pcd_data="ascii")  # another format's option: ignored
    assert (tmp_path / "a.bin").stat().st_size == len(small) * 16
    assert _leftovers(tmp_path) == ["a.bin"]


# --- bad input ----------------------------------------------------------------------------------


def test_bin_bad_size(tmp_path):
    p = tmp_path / "bad.bin"
    p.write_bytes(bytes(16 * 5 + 7))
    with pytest.raises(FormatError, match=r"size 87 is not a multiple of 16 bytes \(float32 x4\)") as e:
        read_points(p)
    assert str(p) in str(e.value)


@pytest.mark.parametrize("name", ["nope.bin", "nope.pcd", "nope.ply", "nope.npy", "nope.las"])
def test_missing_file(tmp_path, name):
    with pytest.raises(FormatError, match="no such file"):
        read_points(tmp_path / name)


def test_directory_is_rejected(tmp_path, small):
    d = tmp_path / "dir.pcd"
    d.mkdir()
    with pytest.raises(FormatError, match="directory"):
        read_points(d)
    with pytest.raises(FormatError, match="directory"):
        write_points(d, small)


@pytest.mark.parametrize("name", ["g.pcd", "g.ply", "g.npy", "g.las"])
def test_garbage_is_a_format_error(tmp_path, name):
    if name.endswith(".las"):
        import laspy  # noqa: F401  (a test dependency)
    rng = np.random.default_rng(0)
    p = tmp_path / name
    p.write_bytes(rng.integers(0, 256, 3000, dtype=np.uint8).tobytes())
    with pytest.raises(FormatError):
        read_points(p)
    p.write_bytes(b"")
    with pytest.raises(FormatError):
        read_points(p)


@pytest.mark.parametrize("opts", [{"pcd_data": "binary"}, {"pcd_data": "binary_compressed"}, {"pcd_data": "ascii"}])
def test_truncated_pcd(tmp_path, small, opts):
    p = tmp_path / "t.pcd"
    write_points(p, small, **opts)
    data = p.read_bytes()
    header_end = data.index(b"DATA")
    # (ascii cut inside the last number would still parse, so cut whole values)
    for cut in (header_end - 5, header_end + 30, len(data) - 40):
        p.write_bytes(data[:cut])
        with pytest.raises(FormatError) as e:
            read_points(p)
        assert str(p) in str(e.value)


@pytest.mark.parametrize("opts", [{"ply_format": "binary_little_endian"}, {"ply_format": "ascii"}])
def test_truncated_ply(tmp_path, small, opts):
    p = tmp_path / "t.ply"
    write_points(p, small, **opts)
    data = p.read_bytes()
    for cut in (20, data.index(b"end_header") + 5, len(data) - 40):
        p.write_bytes(data[:cut])
        with pytest.raises(FormatError):
            read_points(p)


@pytest.mark.parametrize("name,opts", FULL + SMALL + [("a.las", {})])
def test_corrupted_files_raise_only_format_error(tmp_path, small, name, opts):
    if name.endswith(".las"):
        import laspy  # noqa: F401  (a test dependency)
    p = tmp_path / name
    write_points(p, PointCloud(small.xyz[:200], small.intensity[:200]), **opts)
    data = p.read_bytes()
    rng = np.random.default_rng(3)
    errors = 0
    for k in range(60):
        b = bytearray(data[: rng.integers(0, len(data))] if k % 2 else data)
        for _ in range(0 if k % 2 else 4):
            b[rng.integers(0, min(len(b), 300))] = rng.integers(0, 256)
        p.write_bytes(bytes(b))
        try:
            back = read_points(p)
        except FormatError:
            errors += 1
        else:
            assert back.xyz.shape == (len(back), 3) and back.xyz.dtype == np.float32
    assert errors >= 20


def _pcd(header: dict, body: bytes) -> bytes:
    lines = ["# test", "VERSION 0.7"] + [f"{k} {v}" for k, v in header.items()]
    return ("\n".join(lines) + "\n").encode() + body


def _odd_points(n: int = 50):
    rng = np.random.default_rng(1)
    xyz = rng.normal(0, 20, (n, 3)).astype(np.float32)
    inten = rng.random(n).astype(np.float32)
    return xyz, inten


def test_pcd_unusual_field_order_and_extra_fields(tmp_path):
    xyz, inten = _odd_points()
    n = len(xyz)
    dt = np.dtype([("rgb", "<u4"), ("z", "<f8"), ("pad", "<u1", (3,)), ("i", "<f4"), ("y", "<f4"),
                   ("ring", "<u2"), ("x", "<f4"), ("t", "<f8")])  # fmt: skip
    a = np.zeros(n, dt)
    a["z"], a["i"], a["y"], a["x"], a["ring"] = xyz[:, 2], inten, xyz[:, 1], xyz[:, 0], 7
    header = {
        "FIELDS": "rgb z _ i y ring x timestamp",
        "SIZE": "4 8 1 4 4 2 4 8",
        "TYPE": "U F U F F U F F",
        "COUNT": "1 1 3 1 1 1 1 1",
        "WIDTH": n // 2,
        "HEIGHT": 2,
        "VIEWPOINT": "1 2 3 1 0 0 0",
        "POINTS": n,
    }
    p = tmp_path / "odd.pcd"
    p.write_bytes(_pcd({**header, "DATA": "binary"}, a.tobytes()))
    back = read_points(p)
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_array_equal(back.intensity, inten)

    # same fields, binary_compressed (fields stored one after another) ...
    raw = b"".join(np.ascontiguousarray(a[name]).tobytes() for name in dt.names)
    comp = lzf.compress(raw)
    p.write_bytes(_pcd({**header, "DATA": "binary_compressed"}, struct.pack("<II", len(comp), len(raw)) + comp))
    np.testing.assert_array_equal(read_points(p).xyz, xyz)
    np.testing.assert_array_equal(read_points(p).intensity, inten)

    # ... and ascii
    rows = [f"{int(r['rgb'])} {float(r['z'])!r} 0 0 0 {float(r['i'])!r} {float(r['y'])!r} 7 {float(r['x'])!r} 0.5"
            for r in a]
    p.write_bytes(_pcd({**header, "DATA": "ascii"}, ("\n".join(rows) + "\n").encode()))
    back = read_points(p)
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_array_equal(back.intensity, inten)


@pytest.mark.parametrize("iname", ["intensity", "reflectance", "i"])
def test_pcd_intensity_names(tmp_path, iname):
    xyz, inten = _odd_points(5)
    a = np.concatenate([inten[:, None], xyz], axis=1).astype("<f4")
    hdr = {"FIELDS": f"{iname} x y z", "SIZE": "4 4 4 4", "TYPE": "F F F F", "WIDTH": 5, "HEIGHT": 1,
           "POINTS": 5, "DATA": "binary"}  # fmt: skip
    p = tmp_path / "n.pcd"
    p.write_bytes(_pcd(hdr, a.tobytes()))
    back = read_points(p)
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_array_equal(back.intensity, inten)


def test_pcd_header_errors(tmp_path):
    base = {"FIELDS": "x y z", "SIZE": "4 4 4", "TYPE": "F F F", "COUNT": "1 1 1", "WIDTH": 2, "HEIGHT": 1,
            "VIEWPOINT": "0 0 0 1 0 0 0", "POINTS": 2, "DATA": "binary"}  # fmt: skip
    body = bytes(24)
    p = tmp_path / "h.pcd"
    p.write_bytes(_pcd(base, body))
    assert len(read_points(p)) == 2
    cases = {
        "does not match POINTS": {**base, "WIDTH": 3},
        "unsupported PCD DATA": {**base, "DATA": "binary_lz4"},
        "no 'z' field": {**base, "FIELDS": "x y w"},
        "SIZE": {**base, "SIZE": "4 4"},
        "unsupported TYPE": {**base, "TYPE": "F F Q"},
        "VIEWPOINT": {**base, "VIEWPOINT": "0 0 0"},
        "truncated PCD data": {**base, "POINTS": 3, "WIDTH": 3},
    }
    for msg, hdr in cases.items():
        p.write_bytes(_pcd(hdr, body))
        with pytest.raises(FormatError, match=msg):
            read_points(p)


def test_pcd_corrupt_compressed_stream(tmp_path, small):
    p = tmp_path / "c.pcd"
    write_points(p, small, pcd_data="binary_compressed")
    data = bytearray(p.read_bytes())
    start = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n") + 8
    data[start] = 0xFF  # back reference before the start of the output
    p.write_bytes(bytes(data))
    with pytest.raises(FormatError, match="corrupt"):
        read_points(p)


def _ply(fmt: str, props: list[str], n: int, body: bytes, extra: str = "") -> bytes:
    head = ["ply", f"format {fmt} 1.0", "comment test", f"element vertex {n}"] + props
    return ("\n".join(head) + "\n" + extra + "end_header\n").encode() + body


@pytest.mark.parametrize("endian", ["<", ">"])
def test_ply_double_xyz_scalar_intensity_and_faces(tmp_path, endian):
    xyz, inten = _odd_points()
    n = len(xyz)
    dt = np.dtype([("nx", endian + "f4"), ("x", endian + "f8"), ("y", endian + "f8"), ("z", endian + "f8"),
                   ("scalar_intensity", endian + "f4"), ("red", "u1")])  # fmt: skip
    a = np.zeros(n, dt)
    a["x"], a["y"], a["z"], a["scalar_intensity"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], inten
    props = ["property float nx", "property double x", "property double y", "property double z",
             "property float scalar_intensity", "property uchar red"]  # fmt: skip
    fmt = "binary_little_endian" if endian == "<" else "binary_big_endian"
    face = "element face 1\nproperty list uchar int vertex_indices\n"
    p = tmp_path / "d.ply"
    p.write_bytes(_ply(fmt, props, n, a.tobytes() + b"\x03" + bytes(12), face))
    back = read_points(p)
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_array_equal(back.intensity, inten)


def test_ply_reflectance_ascii_and_bad_headers(tmp_path):
    xyz, inten = _odd_points(3)
    rows = "".join(f"{r!r} {x!r} {y!r} {z!r}\n" for (x, y, z), r in zip(xyz.tolist(), inten.tolist()))
    props = ["property float reflectance", "property float x", "property float y", "property float z"]
    p = tmp_path / "r.ply"
    p.write_bytes(_ply("ascii", props, 3, rows.encode()))
    back = read_points(p)
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_array_equal(back.intensity, inten)
    p.write_bytes(b"PLY\n" + bytes(50))
    with pytest.raises(FormatError, match="not a PLY file"):
        read_points(p)
    p.write_bytes(_ply("binary_middle_endian", props, 3, bytes(48)))
    with pytest.raises(FormatError, match="unsupported PLY format"):
        read_points(p)
    p.write_bytes(_ply("ascii", props[:3], 3, rows.encode()))
    with pytest.raises(FormatError, match="no 'z' property"):
        read_points(p)


def test_npy_variants(tmp_path):
    xyz, inten = _odd_points()
    p = tmp_path / "a.npy"
    np.save(p, xyz.astype(np.float64))
    back = read_points(p)
    np.testing.assert_array_equal(back.xyz, xyz)
    assert back.intensity is None
    np.save(p, np.concatenate([xyz, inten[:, None]], axis=1).astype(np.float16))
    back = read_points(p)
    np.testing.assert_array_equal(back.xyz, xyz.astype(np.float16).astype(np.float32))
    assert back.intensity is not None
    s = np.zeros(len(xyz), [("intensity", "f8"), ("z", "f4"), ("x", "f4"), ("y", "f8"), ("t", "f8")])
    s["x"], s["y"], s["z"], s["intensity"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], inten
    np.save(p, s)
    back = read_points(p)
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_array_equal(back.intensity, inten)
    np.save(p, np.zeros((4, 5)))
    with pytest.raises(FormatError, match=r"\(N,3\) or \(N,4\)"):
        read_points(p)
    np.save(p, np.array([{"a": 1}], dtype=object))
    with pytest.raises(FormatError):
        read_points(p)


def test_npy_written_layout(tmp_path, small):
    p = tmp_path / "w.npy"
    write_points(p, small)
    a = np.load(p)
    assert a.dtype == np.float32 and a.shape == (len(small), 4)
    write_points(p, PointCloud(small.xyz, None))
    assert np.load(p).shape == (len(small), 3)


def test_bin_written_layout(tmp_path, small):
    p = tmp_path / "w.bin"
    write_points(p, small)
    raw = np.fromfile(p, dtype="<f4").reshape(-1, 4)
    np.testing.assert_array_equal(raw[:, :3], small.xyz)
    np.testing.assert_array_equal(raw[:, 3], small.intensity)


# --- atomic writes ------------------------------------------------------------------------------


def test_wrong_shape_leaves_no_file(tmp_path):
    p = tmp_path / "a.pcd"
    bad = PointCloud(np.zeros((10, 4), np.float32), None)
    with pytest.raises(FormatError, match=r"\(N,3\)"):
        write_points(p, bad)
    with pytest.raises(FormatError, match="intensity"):
        write_points(p, PointCloud(np.zeros((10, 3), np.float32), np.zeros(9, np.float32)))
    assert _leftovers(tmp_path) == []


def test_failure_mid_write_leaves_old_file(tmp_path, small, monkeypatch):
    p = tmp_path / "a.pcd"
    p.write_bytes(b"old")

    def broken(f, cloud, path, **opts):
        f.write(b"partial data")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(FORMATS["pcd"], "write", broken)
    with pytest.raises(FormatError, match="disk on fire"):
        write_points(p, small)
    assert p.read_bytes() == b"old"
    assert _leftovers(tmp_path) == ["a.pcd"]
    with pytest.raises(FormatError):
        write_points(tmp_path / "new.pcd", small)
    assert _leftovers(tmp_path) == ["a.pcd"]


def test_missing_output_dir(tmp_path, small):
    with pytest.raises(FormatError, match="does not exist"):
        write_points(tmp_path / "no" / "a.bin", small)


def test_unwritable_temp_is_a_format_error(tmp_path, small, monkeypatch):
    import tempfile

    def deny(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", deny)
    with pytest.raises(FormatError, match="Permission denied"):
        write_points(tmp_path / "a.bin", small)
    assert _leftovers(tmp_path) == []


def test_written_file_mode_follows_umask(tmp_path, small):
    p = tmp_path / "m.bin"
    write_points(p, small)
    old = os.umask(0o022)
    os.umask(old)
    assert p.stat().st_mode & 0o777 == 0o666 & ~old


# --- LZF ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "data",
    [b"", b"a", b"ab", b"abc", b"aaaa", b"abcabcabcabcabcabc" * 100, bytes(70000), bytes(range(256)) * 40,
     np.random.default_rng(2).integers(0, 256, 10000, dtype=np.uint8).tobytes()],  # fmt: skip
)
def test_lzf_round_trip(data):
    c = lzf.compress(data)
    assert lzf.decompress(c, len(data)) == data
    if len(data) > 1000 and len(set(data)) < 64:
        assert len(c) < len(data) / 4


def test_lzf_known_stream():
    # literal "ab", then back reference: length 4 (ctrl 2<<5), distance 2 (off 1) -> "ababab"
    assert lzf.decompress(b"\x01ab\x40\x01", 6) == b"ababab"
    with pytest.raises(lzf.LZFError):
        lzf.decompress(b"\x01ab\x40\x01", 7)
    with pytest.raises(lzf.LZFError):
        lzf.decompress(b"\x05ab", 6)

"""End-to-end CLI behaviour: zstd habits, exit codes and every bad-input case."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from reccodec.cli import main
from reccodec.projection import project
from reccodec.sensor import get_sensor


def run(*args, input=None):
    return CliRunner().invoke(main, [str(a) for a in args], input=input, catch_exceptions=False)


def one_error_line(res):
    lines = [l for l in res.stderr.splitlines() if l.strip()]
    assert "Traceback" not in res.stderr
    assert len(lines) == 1, res.stderr
    return lines[0]


@pytest.fixture
def scan(tmp_path, kitti_path):
    p = tmp_path / "scan.bin"
    shutil.copy(kitti_path, p)
    return p


@pytest.fixture
def rec(scan):
    res = run("compress", scan, "--codec", "range", "--sensor", "kitti-hdl64", "-q")
    assert res.exit_code == 0, res.stderr
    return scan.with_suffix(".rec")


def files(d):
    return sorted(p.name for p in d.iterdir())


# --------------------------------------------------------------------------- round trip
def test_range_round_trip_within_bound(scan, tmp_path):
    res = run("compress", scan, "--codec", "range", "--max-error", "0.01", "--sensor", "kitti-hdl64")
    assert res.exit_code == 0, res.stderr
    rec = tmp_path / "scan.rec"
    assert rec.exists() and scan.exists()  # source kept by default
    out = tmp_path / "back.bin"
    res = run("decompress", rec, "-o", out)
    assert res.exit_code == 0, res.stderr
    back = np.fromfile(out, np.float32).reshape(-1, 4)
    orig = np.fromfile(scan, np.float32).reshape(-1, 4)
    ri = project(orig, get_sensor("kitti-hdl64"))
    assert len(back) == ri.stats.kept
    # every decoded point falls in its own pixel, within 1 cm of the projected range
    rb = project(back, get_sensor("kitti-hdl64"))
    assert np.array_equal(rb.mask, ri.mask)
    err = np.abs(rb.range[ri.mask].astype(np.float64) - ri.range[ri.mask])
    assert err.max() <= 0.01
    assert os.path.getsize(rec) < 40_000  # far smaller than the 2 MB source


def test_info_json_keys(rec):
    res = run("info", rec, "--json")
    assert res.exit_code == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["codec"] == "range"
    assert {k: d["sensor"][k] for k in ("fov_up", "fov_down", "height", "width")} == {
        "fov_up": 3.0, "fov_down": -25.0, "height": 64, "width": 900}
    assert d["points"] == 124668
    assert d["file_bytes"] == os.path.getsize(rec)
    assert 0 < d["payload_bytes"] < d["file_bytes"]
    assert d["checksum"] == "ok" and d["ratio"] > 40
    assert d["source"]["format"] == "bin"


def test_info_human(rec):
    res = run("info", rec)
    assert res.exit_code == 0 and "checksum    ok" in res.stdout and "64x900" in res.stdout


def test_test_command(rec, tmp_path):
    before = files(tmp_path)
    res = run("test", rec)
    assert res.exit_code == 0 and "OK" in res.stderr
    assert files(tmp_path) == before


def test_deterministic_bytes(scan, tmp_path):
    a = tmp_path / "a.rec"
    b = tmp_path / "b.rec"
    assert run("compress", scan, "-o", a, "-q").exit_code == 0
    assert run("compress", scan, "-o", b, "-q").exit_code == 0
    assert a.read_bytes() == b.read_bytes()


def test_default_names_and_formats(scan, tmp_path):
    pcd = tmp_path / "cloud.pcd"
    assert run("decompress", run_compress(scan, tmp_path), "-o", pcd).exit_code == 0
    assert run("compress", pcd, "-q").exit_code == 0
    assert (tmp_path / "cloud.rec").exists()
    os.unlink(pcd)
    res = run("decompress", tmp_path / "cloud.rec")
    assert res.exit_code == 0, res.stderr
    assert pcd.exists()  # the original suffix by default
    assert pcd.read_bytes()[:1] == b"#" or b"VERSION" in pcd.read_bytes()[:200]


def run_compress(scan, d):
    out = d / "first.rec"
    assert run("compress", scan, "-o", out, "-q").exit_code == 0
    return out


def test_sensor_auto_says_what_it_chose(scan):
    res = run("compress", scan)
    assert res.exit_code == 0
    assert "sensor auto" in res.stderr and "kitti-hdl64" in res.stderr


def test_never_overwrite_without_force(scan, rec):
    mtime = rec.stat().st_mtime_ns
    res = run("compress", scan)
    assert res.exit_code == 1
    assert "already exists" in one_error_line(res)
    assert rec.stat().st_mtime_ns == mtime
    assert run("compress", scan, "-f", "-q").exit_code == 0


@pytest.mark.parametrize("opts", [["--codec", "points"], []])  # the default codec is points
def test_rm_deletes_source_after_verified_write(scan, opts):
    res = run("compress", scan, *opts, "--rm", "-q")
    assert res.exit_code == 0
    assert not scan.exists() and scan.with_suffix(".rec").exists()


def test_keep_and_rm_conflict(scan):
    res = run("compress", scan, "-k", "--rm", "--codec", "points")
    assert res.exit_code == 2 and "contradict" in res.stderr and scan.exists()
    assert not scan.with_suffix(".rec").exists()


@pytest.mark.parametrize("opts", [["--codec", "recnet"], ["--rate", "1"], ["--codec", "range"],
                                  ["--codec", "points", "--no-intensity"],
                                  ["--codec", "points", "--intensity-bits", "4"]])
def test_rm_refuses_a_codec_that_loses_points_or_intensity(scan, opts):
    size = scan.stat().st_size
    res = run("compress", scan, "--rm", "-q", *opts)
    assert res.exit_code == 1 and "--rm would lose data" in one_error_line(res)
    assert scan.stat().st_size == size and not scan.with_suffix(".rec").exists()


def test_output_that_is_the_input_is_refused_even_with_force(scan, tmp_path):
    data = scan.read_bytes()
    link = tmp_path / "link.bin"
    link.symlink_to(scan)
    for out in (scan, tmp_path / "." / scan.name, link):
        res = run("compress", scan, "--codec", "points", "-f", "-o", out)
        assert res.exit_code == 1 and "is the input file" in one_error_line(res)
    assert scan.read_bytes() == data
    rec = tmp_path / "scan.rec"
    assert run("compress", scan, "--codec", "points", "-q").exit_code == 0
    res = run("decompress", rec, "-f", "-o", rec, "--format", "bin")
    assert res.exit_code == 1 and "is the input file" in one_error_line(res)


def test_output_errors_name_the_output_before_encoding(scan, tmp_path):
    res = run("compress", scan, "-o", tmp_path / "nodir" / "x.rec")
    assert res.exit_code == 1 and "nodir/x.rec: cannot write, directory" in one_error_line(res)
    (tmp_path / "adir").mkdir()
    res = run("compress", scan, "-f", "-o", tmp_path / "adir")
    assert res.exit_code == 1 and "adir: is a directory" in one_error_line(res)


def test_stdout_and_stdin(scan, tmp_path):
    res = run("compress", scan, "-c")
    assert res.exit_code == 0
    data = res.stdout_bytes
    assert data[:4] == b"\x89REC"
    assert not (tmp_path / "scan.rec").exists()
    res = run("decompress", "-", "-o", tmp_path / "x.npy", input=data)
    assert res.exit_code == 0, res.stderr
    assert np.load(tmp_path / "x.npy").shape[1] >= 3
    res = run("compress", "-", "--format", "bin", "-c", input=scan.read_bytes())
    assert res.exit_code == 0
    from reccodec import api

    ca, cb = api.decompress(res.stdout_bytes), api.decompress(data)
    a, ha, b, hb = ca.xyz, ca.header, cb.xyz, cb.header
    assert np.array_equal(a, b) and ha["source"]["name"] == "-" and hb["source"]["name"] == "scan.bin"


def test_output_needs_single_input(scan, tmp_path):
    other = tmp_path / "other.bin"
    shutil.copy(scan, other)
    res = run("compress", scan, other, "-o", tmp_path / "x.rec")
    assert res.exit_code != 0
    assert not (tmp_path / "x.rec").exists()


def test_recursive(tmp_path, kitti_path):
    d = tmp_path / "drive" / "sub"
    d.mkdir(parents=True)
    shutil.copy(kitti_path, d / "a.bin")
    shutil.copy(kitti_path, tmp_path / "drive" / "b.bin")
    res = run("compress", tmp_path / "drive")
    assert res.exit_code == 1 and "use -r" in res.stderr
    res = run("compress", "-r", tmp_path / "drive", "-q")
    assert res.exit_code == 0
    assert (d / "a.rec").exists() and (tmp_path / "drive" / "b.rec").exists()
    res = run("test", d / "a.rec", tmp_path / "drive" / "b.rec")
    assert res.exit_code == 0


def test_multi_file_continues_past_bad_file(scan, tmp_path):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 17)
    good2 = tmp_path / "good2.bin"
    shutil.copy(scan, good2)
    res = run("compress", bad, scan, good2, "-q")
    assert res.exit_code == 1
    assert (tmp_path / "scan.rec").exists() and (tmp_path / "good2.rec").exists()
    assert not (tmp_path / "bad.rec").exists()


# --------------------------------------------------------------------------- bad input
def no_partial(d, before):
    after = files(d)
    assert after == before, f"unexpected files: {set(after) - set(before)}"


def test_missing_file(tmp_path):
    res = run("compress", tmp_path / "nope.bin")
    assert res.exit_code == 1
    assert "no such file" in one_error_line(res)
    no_partial(tmp_path, [])
    res = run("decompress", tmp_path / "nope.rec")
    assert res.exit_code == 1 and "no such file" in one_error_line(res)


def test_unknown_suffix(tmp_path):
    p = tmp_path / "scan.xyzw"
    p.write_bytes(b"1 2 3\n")
    res = run("compress", p)
    assert res.exit_code == 1
    assert "xyzw" in one_error_line(res) or "unsupported" in one_error_line(res).lower()
    no_partial(tmp_path, ["scan.xyzw"])


def test_bin_not_multiple_of_16(tmp_path):
    p = tmp_path / "scan.bin"
    p.write_bytes(b"\0" * 100)
    res = run("compress", p)
    assert res.exit_code == 1
    assert "multiple of 16" in one_error_line(res)
    no_partial(tmp_path, ["scan.bin"])


def test_nan_inf_points_dropped_and_counted(tmp_path, kitti_points):
    pts = kitti_points.copy()
    pts[:7, 0] = np.nan
    pts[7:10, 2] = np.inf
    p = tmp_path / "scan.bin"
    pts.tofile(p)
    res = run("compress", p, "--sensor", "kitti-hdl64", "-q")
    assert res.exit_code == 2
    assert "dropped 10 non-finite" in one_error_line(res)
    info = json.loads(run("info", tmp_path / "scan.rec", "--json").stdout)
    assert info["stats"]["nonfinite"] == 10 and info["points"] == len(pts)
    assert run("test", tmp_path / "scan.rec").exit_code == 0


def test_empty_cloud_gives_valid_empty_rec(tmp_path):
    p = tmp_path / "empty.bin"
    p.write_bytes(b"")
    res = run("compress", p, "-q")
    assert res.exit_code == 2
    assert "empty cloud" in one_error_line(res)
    rec = tmp_path / "empty.rec"
    assert run("test", rec).exit_code == 0
    out = tmp_path / "out.bin"
    assert run("decompress", rec, "-o", out, "-q").exit_code == 0
    assert out.stat().st_size == 0


def test_truncated_rec(rec, tmp_path):
    data = rec.read_bytes()
    for n in (0, 3, 10, 25, len(data) // 2, len(data) - 1):
        t = tmp_path / "t.rec"
        t.write_bytes(data[:n])
        before = files(tmp_path)
        for cmd in ("decompress", "test", "info"):
            res = run(cmd, t)
            assert res.exit_code == 1, (cmd, n)
            one_error_line(res)
        no_partial(tmp_path, before)


def test_flipped_bytes_rec(rec, tmp_path):
    data = rec.read_bytes()
    rng = np.random.default_rng(7)
    positions = list(range(0, 64)) + list(rng.integers(0, len(data), 150)) + [len(data) - 1]
    t = tmp_path / "f.rec"
    for pos in positions:
        b = bytearray(data)
        b[pos] ^= 0x01 << int(rng.integers(0, 8))
        t.write_bytes(bytes(b))
        before = files(tmp_path)
        res = run("decompress", t, "-o", tmp_path / "out.bin")
        assert res.exit_code == 1, pos
        one_error_line(res)
        no_partial(tmp_path, before)
        assert run("test", t).exit_code == 1


def test_bad_magic_and_future_version(rec, tmp_path):
    data = bytearray(rec.read_bytes())
    t = tmp_path / "m.rec"
    t.write_bytes(b"PK\x03\x04" + bytes(data[4:]))
    res = run("decompress", t)
    assert res.exit_code == 1 and "magic" in one_error_line(res)
    data[4] = 9
    t.write_bytes(bytes(data))
    res = run("decompress", t)
    assert res.exit_code == 1 and "major version 9" in one_error_line(res)
    no_partial(tmp_path, ["m.rec", "scan.bin", "scan.rec"])


def test_unknown_sensor_and_codec(scan, tmp_path):
    res = run("compress", scan, "--sensor", "hdl-999")
    assert res.exit_code == 1 and "unknown sensor" in one_error_line(res)
    res = run("compress", scan, "--codec", "nope")
    assert res.exit_code == 1 and "unknown codec" in one_error_line(res)
    res = run("compress", scan, "--max-error", "-1")
    assert res.exit_code == 1 and "max-error" in one_error_line(res)
    assert files(tmp_path) == ["scan.bin"]


def test_console_script_real_process(scan, tmp_path):
    """The installed `reccodec` entry point: real exit codes, no traceback."""
    exe = shutil.which("reccodec")
    cmd = [exe] if exe else [sys.executable, "-c", "from reccodec.cli import main; main()"]
    p = subprocess.run(cmd + ["compress", str(tmp_path / "missing.bin")], capture_output=True, text=True)
    assert p.returncode == 1 and "Traceback" not in p.stderr and p.stderr.count("\n") == 1
    p = subprocess.run(cmd + ["compress", str(scan), "-q"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


def test_written_rec_gets_the_umask_mode(tmp_path, kitti_path):
    out = tmp_path / "scan.rec"
    mask = os.umask(0o022)
    os.umask(mask)
    r = run("compress", kitti_path, "-o", str(out), "--codec", "range", "--no-latent", "-q")
    assert r.exit_code == 0, r.stderr
    assert (out.stat().st_mode & 0o777) == 0o666 & ~mask  # not mkstemp's 0600


def test_fields_a_reader_leaves_out_are_named(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (500, 3)).astype(np.float32)
    rows = "\n".join(f"{x:.4f} {y:.4f} {z:.4f} 4.2e6 0.5 {t:.3f}" for (x, y, z), t in zip(pts, np.linspace(0, 0.1, 500)))
    pcd = tmp_path / "c.pcd"
    pcd.write_text("VERSION .7\nFIELDS x y z rgb intensity t\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\nCOUNT 1 1 1 1 1 1\n"
                   "WIDTH 500\nHEIGHT 1\nPOINTS 500\nDATA ascii\n" + rows + "\n")
    res = run("compress", pcd, "--codec", "points", "--sensor", "kitti-hdl64")
    assert res.exit_code == 0, res.stderr
    assert "fields rgb, t not kept" in res.stderr

"""Inputs that must not pass silently: point files holding more points than their header declares,
and archive member names (same base name in two folders, names that would leave the output folder)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from reccodec import batch as archive
from reccodec.cli import main
from reccodec.container import RecFile
from reccodec.errors import FormatError
from reccodec.formats import PointCloud, read_points, write_points

ROOT = Path(__file__).resolve().parents[1]
SCANS = sorted((ROOT / "fixtures").glob("kitti00_*.bin"))
FAST = ["--codec", "range", "--sensor", "kitti-hdl64", "--no-latent", "-q"]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def _cloud(n: int, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    return PointCloud(rng.normal(0, 20, (n, 3)).astype(np.float32), rng.random(n).astype(np.float32))


def _understated(path: Path, opts: dict, n: int = 1200, says: int = 1000) -> None:
    """A file of ``n`` points whose header declares ``says``."""
    write_points(path, _cloud(n), **opts)
    data = path.read_bytes()
    head_end = data.index(b"end_header\n") if path.suffix == ".ply" else data.index(b"\nDATA ")
    head = data[:head_end].replace(str(n).encode(), str(says).encode())
    path.write_bytes(head + data[head_end:])


# --------------------------------------------------------------------------- more points than declared
CASES = [("scan.pcd", {"pcd_data": "binary"}), ("scan.pcd", {"pcd_data": "ascii"}),
         ("scan.pcd", {"pcd_data": "binary_compressed"}), ("scan.ply", {"ply_format": "binary_little_endian"}),
         ("scan.ply", {"ply_format": "ascii"})]  # fmt: skip


@pytest.mark.parametrize("name,opts", CASES)
def test_more_points_than_the_header_declares_is_refused_with_the_counts(tmp_path, name, opts):
    p = tmp_path / name
    _understated(p, opts)
    with pytest.raises(FormatError) as e:
        read_points(p)
    msg = str(e.value)
    assert msg == f"{p}: header declares 1000 points but the data holds 1200; refusing rather than dropping 200"
    assert "\n" not in msg


@pytest.mark.parametrize("name,opts", [c for c in CASES if "ascii" not in str(c[1].values())])
def test_trailing_bytes_short_of_a_point_are_refused_unless_padding(tmp_path, name, opts):
    p = tmp_path / name
    write_points(p, _cloud(1000), **opts)
    data = p.read_bytes()
    p.write_bytes(data + b"\n")  # a stray line break holds no point
    assert len(read_points(p)) == 1000
    p.write_bytes(data + b"\x01\x02\x03\x04\x05")
    with pytest.raises(FormatError, match="refusing") as e:
        read_points(p)
    assert "1000 points" in str(e.value) and "5 bytes" in str(e.value)


def test_ply_extra_bytes_after_other_elements_are_refused(tmp_path):
    c = _cloud(10)
    a = np.concatenate([c.xyz, c.intensity[:, None]], axis=1).astype("<f4")
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nproperty float y\n"
            "property float z\nproperty float intensity\nelement marker 2\nproperty uchar m\nend_header\n")
    p = tmp_path / "m.ply"
    p.write_bytes(head.encode() + a.tobytes() + b"\x01\x02")
    assert len(read_points(p)) == 10
    p.write_bytes(head.encode() + a.tobytes() + b"\x01\x02" + a[:3].tobytes())
    with pytest.raises(FormatError, match="48 bytes follow the 10 points"):
        read_points(p)


def test_ply_ascii_extra_lines_after_faces_are_refused(tmp_path):
    head = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n")
    body = "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    p = tmp_path / "f.ply"
    p.write_bytes((head + body).encode())
    assert len(read_points(p)) == 3
    p.write_bytes((head + body + "5 5 5\n").encode())
    with pytest.raises(FormatError, match=r"declares 4 element lines \(3 points\) but the data holds 5"):
        read_points(p)


def test_cli_reports_the_counts_in_one_line(tmp_path):
    p = tmp_path / "scan.pcd"
    _understated(p, {"pcd_data": "binary"})
    res = run("compress", p, "-o", tmp_path / "scan.rec", "-q")
    assert res.exit_code != 0 and not (tmp_path / "scan.rec").exists()
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert "header declares 1000 points but the data holds 1200" in lines[0]


# --------------------------------------------------------------------------- names relative to the -r root
def _two_folders(root: Path) -> Path:
    for k, d in enumerate(("a", "b")):
        (root / "in" / d).mkdir(parents=True)
        (root / "in" / d / "000.bin").write_bytes(SCANS[k].read_bytes())
    return root / "in"


def test_collect_inputs_names_relative_to_the_root(tmp_path):
    src = _two_folders(tmp_path)
    items, _ = archive.collect_inputs([str(src)])
    assert [it.name for it in items] == ["a/000.bin", "b/000.bin"]
    assert [it.frame for it in items] == [0, 1]  # one number twice: frames by position
    items, _ = archive.collect_inputs([str(src / "a"), str(src / "b")])  # two roots: told apart by their names
    assert [it.name for it in items] == ["a/000.bin", "b/000.bin"]
    items, _ = archive.collect_inputs([str(src / "a" / "000.bin")])  # a single file keeps its base name
    assert [it.name for it in items] == ["000.bin"]


def test_same_name_in_two_folders_gives_two_entries_that_extract_apart(tmp_path):
    src = _two_folders(tmp_path)
    rec = tmp_path / "drive.rec"
    res = run("compress", "-r", src, "-o", rec, *FAST)
    assert res.exit_code == 0, res.stderr
    with RecFile.open(rec) as ar:
        assert [e["name"] for e in ar.entries] == ["a/000.bin", "b/000.bin"]
        kept = [e["kept"] for e in ar.entries]
    res = run("list", rec)
    assert res.exit_code == 0 and "a/000.bin" in res.stdout and "b/000.bin" in res.stdout
    out = tmp_path / "out"
    res = run("decompress", rec, "-o", out, "-q")
    assert res.exit_code == 0, res.stderr
    got = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert got == [os.path.join("a", "000.bin"), os.path.join("b", "000.bin")]
    for k, d in enumerate(("a", "b")):
        assert len(np.fromfile(out / d / "000.bin", np.float32).reshape(-1, 4)) == kept[k]
    assert (out / "a" / "000.bin").read_bytes() != (out / "b" / "000.bin").read_bytes()


class _Report:
    def __init__(self):
        self.warnings, self.errors = [], []

    def info(self, msg):
        pass

    def warn(self, msg):
        self.warnings.append(msg)

    def error(self, msg):
        self.errors.append(msg)


@pytest.mark.parametrize("bad", ["../evil.bin", "/tmp/evil.bin", "a/../../evil.bin", "a//b.bin", "a\\..\\evil.bin"])
def test_names_that_would_leave_the_output_folder_are_not_used(tmp_path, bad):
    src = tmp_path / "000.bin"
    src.write_bytes(SCANS[0].read_bytes())
    cfg = archive.EncodeConfig(codec="range", sensor="kitti-hdl64", latent=False)
    cfg.sensor = archive.resolve_sensor([archive.Item(str(src), bad, 7)], cfg)
    rec = tmp_path / "x.rec"
    archive.create_archive([archive.Item(str(src), bad, 7)], str(rec), cfg)
    with RecFile.open(rec) as ar:
        assert ar.entries[0]["name"] == bad
    out = tmp_path / "deep" / "out"
    rep = _Report()
    n, failed = archive.extract(str(rec), str(out), report=rep)
    assert (n, failed) == (1, [])
    assert [p.name for p in out.iterdir()] == ["000000.bin"]
    assert sorted(p.name for p in (tmp_path / "deep").iterdir()) == ["out"]
    assert not (tmp_path / "evil.bin").exists() and not Path("/tmp/evil.bin").exists()
    assert len(rep.warnings) == 1 and repr(bad) in rep.warnings[0] and "000000.bin" in rep.warnings[0]


def test_old_archives_with_plain_names_extract_as_before(tmp_path):
    golden = ROOT / "fixtures" / "golden" / "archive_range_v1.rec"
    out = tmp_path / "out"
    n, bad = archive.extract(str(golden), str(out))
    assert (n, bad) == (3, [])
    assert sorted(p.name for p in out.iterdir()) == ["000000.bin", "000090.bin", "000199.bin"]
    assert all(p.is_file() for p in out.iterdir())


def test_a_link_inside_the_output_folder_does_not_lead_out(tmp_path):
    src = _two_folders(tmp_path)
    rec = tmp_path / "drive.rec"
    assert run("compress", "-r", src, "-o", rec, *FAST).exit_code == 0
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    os.symlink(elsewhere, out / "a")
    rep = _Report()
    n, bad = archive.extract(str(rec), str(out), report=rep)
    assert (n, bad) == (1, [0]) and "outside" in rep.errors[0]
    assert list(elsewhere.iterdir()) == [] and (out / "b" / "000.bin").is_file()

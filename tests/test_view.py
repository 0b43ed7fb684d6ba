"""`reccodec view`: pictures of a frame and of an archive (written, not blank, of the expected size),
the default output name, no overwrite without -f, --open without a viewer, and bad input as one
line with a non-zero exit and no file left behind."""

from __future__ import annotations

import importlib
import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import reccodec
from reccodec.cli import main

ROOT = Path(__file__).resolve().parents[1]
SCANS = sorted((ROOT / "fixtures").glob("kitti00_*.bin"))
FAST = reccodec.CompressOptions(codec="range", sensor="kitti-hdl64", latent=False)  # no search descriptors
PLACES = reccodec.CompressOptions(codec="range", sensor="hdl32")  # place codes only (no model fits): no torch


def run(*args):
    res = CliRunner().invoke(main, ["view", *map(str, args)], catch_exceptions=False)
    assert "Traceback" not in res.stderr
    return res


def one_error_line(res) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code != 0, res.stderr
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("reccodec: ")
    return lines[0]


def png_check(path: Path, size: tuple[int, int]) -> None:
    """A PNG of ``size`` pixels that is not blank: spread-out pixel values and many colours."""
    from PIL import Image

    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    img = Image.open(io.BytesIO(data)).convert("RGB")
    assert img.size == size
    px = np.asarray(img, dtype=np.float32)
    assert px.std() > 20.0
    assert len(np.unique(px.reshape(-1, 3), axis=0)) > 200
    assert (px.mean(axis=2) < 250).mean() > 0.05  # more than a white page with a title and axes


def leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.suffix in (".png", ".tmp") or p.name.startswith("."))


@pytest.fixture(scope="module")
def frame_rec(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("frame") / "scan.rec"
    p.write_bytes(reccodec.compress(reccodec.read_points(SCANS[0]), options=FAST))
    return p


def _poses(n: int) -> list[np.ndarray]:
    out = []
    for i in range(n):
        P = np.eye(4)
        P[0, 3] = 2.0 * i
        out.append(P)
    return out


@pytest.fixture(scope="module")
def archive_rec(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("drive") / "drive.rec"
    with reccodec.open(p, "w", options=PLACES) as w:
        for scan, pose in zip(SCANS, _poses(len(SCANS))):
            w.append(reccodec.read_points(scan), pose=pose)
    return p


@pytest.fixture(scope="module")
def unposed_rec(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("unposed") / "drive.rec"
    with reccodec.open(p, "w", options=FAST) as w:
        for scan in SCANS[:2]:
            w.append(reccodec.read_points(scan))
    return p


# --------------------------------------------------------------------------- pictures
def test_a_frame_picture_is_written_and_readable(frame_rec, tmp_path):
    out = tmp_path / "f.png"
    res = run(frame_rec, "-o", out)
    assert res.exit_code == 0, res.stderr
    png_check(out, (1000, 1100))
    assert "->" in res.stderr and str(out) in res.stderr
    assert leftovers(tmp_path) == ["f.png"]


def test_an_archive_picture_shows_map_trajectory_and_loops(archive_rec, tmp_path):
    out = tmp_path / "a.png"
    res = run(archive_rec, "-o", out, "--loop-gap", "1", "--loop-score", "0", "-q")
    assert res.exit_code == 0, res.stderr
    from PIL import Image

    w, h = Image.open(out).size
    assert w == 1000 and 500 <= h <= 1400
    png_check(out, (w, h))
    assert res.stderr == ""  # -q


def test_archive_statistics_and_loops(archive_rec):
    from reccodec.eval.view import png_bytes, view_archive

    stats: dict = {}
    with reccodec.open(archive_rec) as a:
        fig = view_archive(a, "drive", gap=1, min_score=0.0, stats=stats)
    assert stats["frames_merged"] == len(SCANS) and stats["map_points"] > 1000
    assert stats["queries"] == len(SCANS) and stats["loops"] == len(SCANS)  # every frame's best other frame
    assert "loop search: 3 frames queried" in fig.get_suptitle()
    assert png_bytes(fig)[:4] == b"\x89PNG"
    with reccodec.open(archive_rec) as a:
        fig = view_archive(a, max_queries=0, stats=stats)
    assert stats["queries"] == 0 and "loop search: off" in fig.get_suptitle()


def test_an_archive_without_search_descriptors_is_drawn_without_loops(tmp_path):
    from reccodec.eval.view import view_archive

    p = tmp_path / "bare.rec"
    with reccodec.open(p, "w", options=FAST) as w:
        for scan, pose in zip(SCANS[:2], _poses(2)):
            w.append(reccodec.read_points(scan), pose=pose)
    stats: dict = {}
    with reccodec.open(p) as a:
        fig = view_archive(a, gap=1, stats=stats)
    assert stats["loops"] == 0 and "neither a latent" in stats["loop_error"]
    assert "loop search failed" in fig.get_suptitle()


def test_an_archive_without_poses_says_so_and_shows_its_first_frame(unposed_rec, tmp_path):
    out = tmp_path / "u.png"
    res = run(unposed_rec, "-o", out)
    assert res.exit_code == 0, res.stderr
    png_check(out, (1000, 960))
    from reccodec.eval.view import view_archive

    with reccodec.open(unposed_rec) as a:
        assert "no poses" in view_archive(a).get_suptitle()


def test_a_cloud_without_sensor_or_intensity_uses_the_preset_and_height():
    from reccodec.eval.view import view_frame

    rng = np.random.default_rng(0)
    xyz = rng.uniform(-30, 30, (5000, 3)).astype(np.float32)
    fig = view_frame(reccodec.Cloud(xyz), "random")
    text = fig.get_suptitle()
    assert "random" in text and "kitti-hdl64" in text and "preset" in text and "5,000 points" in text
    labels = [a.get_ylabel() for a in fig.get_axes()]
    assert any("height" in lb for lb in labels) and any("range" in lb for lb in labels)


def test_import_stays_light():
    code = "import sys, reccodec, reccodec.eval.view, reccodec.cli; assert 'matplotlib' not in sys.modules"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


# --------------------------------------------------------------------------- output names
def test_the_default_output_replaces_rec_with_png(frame_rec, tmp_path):
    src = tmp_path / "scan.rec"
    src.write_bytes(frame_rec.read_bytes())
    res = run(src)
    assert res.exit_code == 0, res.stderr
    assert (tmp_path / "scan.png").is_file() and not (tmp_path / "scan.rec.png").exists()
    from reccodec.cli.view_cmd import default_output

    assert default_output("a/b.REC") == "a/b.png" and default_output("x.bin") == "x.bin.png"


def test_no_overwrite_without_force(frame_rec, tmp_path):
    out = tmp_path / "f.png"
    out.write_bytes(b"keep")
    line = one_error_line(run(frame_rec, "-o", out))
    assert "already exists; use -f to overwrite" in line
    assert out.read_bytes() == b"keep"
    assert leftovers(tmp_path) == ["f.png"]
    res = run(frame_rec, "-o", out, "-f")
    assert res.exit_code == 0, res.stderr
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_the_input_is_never_the_output(frame_rec, tmp_path):
    src = tmp_path / "scan.rec"
    src.write_bytes(frame_rec.read_bytes())
    assert "is the input file" in one_error_line(run(src, "-o", src, "-f"))
    assert src.read_bytes() == frame_rec.read_bytes()


def test_open_without_a_viewer_warns_in_one_line(frame_rec, tmp_path, monkeypatch):
    view_cmd = importlib.import_module("reccodec.cli.view_cmd")  # the module (reccodec.cli.view_cmd is also the command)

    monkeypatch.setattr(view_cmd, "viewer_command", lambda path: None)
    monkeypatch.setattr(view_cmd.sys, "platform", "linux")
    res = run(frame_rec, "-o", tmp_path / "f.png", "--open", "-q")
    assert res.exit_code == 0
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("reccodec: warning: ")
    assert "no system viewer" in res.stderr and (tmp_path / "f.png").is_file()


def test_open_starts_the_viewer(frame_rec, tmp_path, monkeypatch):
    view_cmd = importlib.import_module("reccodec.cli.view_cmd")  # the module (reccodec.cli.view_cmd is also the command)

    started = []
    monkeypatch.setattr(view_cmd.sys, "platform", "linux")
    monkeypatch.setattr(view_cmd, "viewer_command", lambda path: ["viewer", path])
    monkeypatch.setattr(view_cmd.subprocess, "Popen", lambda cmd, **kw: started.append(cmd))
    res = run(frame_rec, "-o", tmp_path / "f.png", "--open", "-q")
    assert res.exit_code == 0 and res.stderr == ""
    assert started == [["viewer", str(tmp_path / "f.png")]]


# --------------------------------------------------------------------------- bad input
def _bad_inputs(frame_rec: Path, archive_rec: Path, d: Path) -> dict:
    data, arch = frame_rec.read_bytes(), archive_rec.read_bytes()
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    aflip = bytearray(arch)
    aflip[len(arch) // 2] ^= 0xFF
    files = {
        "missing": (d / "missing.rec", None, "no such file"),
        "points file": (d / "scan.bin", SCANS[0].read_bytes(), "not a .rec"),
        "text": (d / "text.rec", b"hello\n", "truncated"),
        "empty": (d / "empty.rec", b"", "empty"),
        "corrupt": (d / "corrupt.rec", bytes(flipped), "checksum"),
        "truncated": (d / "cut.rec", data[: len(data) // 2], "truncated"),
        "corrupt archive": (d / "acorrupt.rec", bytes(aflip), "checksum"),
        "archive without index": (d / "acut.rec", arch[:-200], "without an index"),
    }
    for p, content, _ in files.values():
        if content is not None:
            p.write_bytes(content)
    return files


@pytest.mark.parametrize("case", ["missing", "points file", "text", "empty", "corrupt", "truncated",
                                  "corrupt archive", "archive without index"])
def test_bad_input_is_one_line_and_leaves_nothing(frame_rec, archive_rec, tmp_path, case):
    path, _, why = _bad_inputs(frame_rec, archive_rec, tmp_path)[case]
    before = set(os.listdir(tmp_path))
    line = one_error_line(run(path))
    assert path.name in line and why in line, line
    assert set(os.listdir(tmp_path)) == before  # no picture, no temp file


def test_bad_input_errors_match_decompress(frame_rec, archive_rec, tmp_path):
    files = _bad_inputs(frame_rec, archive_rec, tmp_path)
    for case in ("missing", "points file", "corrupt", "truncated", "corrupt archive"):
        path = files[case][0]
        dec = CliRunner().invoke(main, ["decompress", str(path), "-o", str(tmp_path / "out")], catch_exceptions=False)
        view = run(path)
        assert view.stderr.splitlines()[0] == dec.stderr.splitlines()[0], case


def test_options_are_checked(frame_rec, tmp_path):
    res = run(frame_rec, "-o", tmp_path / "f.png", "--voxel", "0")
    assert res.exit_code == 2 and "--voxel" in res.stderr
    assert not (tmp_path / "f.png").exists()

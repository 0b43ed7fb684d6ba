"""The library's front door: reccodec.compress / decompress / open / read_points / Encoder, and the README example."""

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import reccodec

ROOT = Path(__file__).resolve().parents[1]
SCAN = ROOT / "fixtures" / "kitti00_000090.bin"


def _kitti():
    return np.fromfile(SCAN, np.float32).reshape(-1, 4)


def test_import_is_light_and_names_are_lazy():
    code = ("import sys, reccodec; names = ['compress', 'decompress', 'open', 'read_points', 'write_points', "
            "'Encoder', 'Decoder', 'Cloud', 'CompressOptions', 'verify']; "
            "assert all(n in dir(reccodec) for n in names); print('torch' in sys.modules, 'open3d' in sys.modules, "
            "'reccodec.codecs' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False", "False"]
    with pytest.raises(AttributeError):
        reccodec.no_such_name


def test_random_cloud_round_trip():
    code = ("import reccodec, numpy as np; c = reccodec.decompress(reccodec.compress(np.random.rand(1000, 3))); "
            "print(len(c.xyz))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "1000"


def test_default_is_points_every_point_within_1cm_with_intensity():
    scan = _kitti()
    data, info = reccodec.compress(scan, return_info=True)
    assert isinstance(data, bytes) and info.codec == "points" and info.size == len(data)
    assert "points" in (info.choice or "") or "every point" in (info.choice or "")
    c = reccodec.decompress(data)
    assert isinstance(c, reccodec.Cloud) and c.codec == "points" and len(c) == len(scan)
    from scipy.spatial import cKDTree

    d, j = cKDTree(c.xyz.astype(np.float64)).query(scan[:, :3].astype(np.float64))
    assert d.max() <= 0.01 + 1e-6
    assert np.array_equal(np.sort(c.intensity), np.sort(scan[:, 3]))
    assert "latent" in c.header and "place" in c.header  # descriptors embedded as before
    assert reccodec.compress(scan) == data  # deterministic


def test_options_pick_the_codec_and_travel_as_one_value():
    scan = _kitti()[:, :3]
    assert reccodec.decompress(reccodec.compress(scan, codec="recnet")).codec == "recnet"
    assert reccodec.decompress(reccodec.compress(scan, rate=1)).codec == "recnet"
    c3 = reccodec.decompress(reccodec.compress(scan, level=3))
    assert c3.codec == "points" and c3.header["codec_params"]["level"] == 3  # points has zstd-style levels
    assert reccodec.decompress(reccodec.compress(scan, codec="range", level=3)).codec == "range"
    with pytest.raises(reccodec.RecError, match="1..9"):
        reccodec.compress(scan, level=10)
    opts = reccodec.CompressOptions(codec="range", max_error=0.05, latent=False)
    a = reccodec.compress(scan, options=opts)
    assert a == reccodec.compress(scan, codec="range", max_error=0.05, latent=False)
    assert "latent" not in reccodec.decompress(a).header
    with pytest.raises(TypeError, match="no_such"):
        reccodec.compress(scan, no_such=1)
    with pytest.raises(reccodec.RecError, match="rate"):
        reccodec.compress(scan, sensor="vlp16", rate=2)  # no model for this sensor


def test_inputs_path_cloud_and_n4_array_agree(tmp_path):
    scan = _kitti()
    from_path = reccodec.compress(str(SCAN))
    from_array = reccodec.compress(scan)  # N×4: the fourth column is intensity
    cloud = reccodec.read_points(SCAN)
    from_cloud = reccodec.compress(cloud)
    assert reccodec.decompress(from_path).header["points"] == len(scan)
    assert from_array == from_cloud
    assert reccodec.decompress(from_path).intensity is not None


def test_write_points_round_trip(tmp_path):
    c = reccodec.decompress(reccodec.compress(_kitti()))
    reccodec.write_points(tmp_path / "x.pcd", c)
    back = reccodec.read_points(tmp_path / "x.pcd")
    assert np.array_equal(back.xyz, c.xyz) and np.array_equal(back.intensity, c.intensity)


def test_trailing_bytes_after_a_single_frame(tmp_path):
    data = reccodec.compress(np.random.rand(200, 3))
    with pytest.raises(reccodec.RecError, match="trailing bytes after the frame"):
        reccodec.decompress(data + b"xyz")
    p = tmp_path / "t.rec"
    p.write_bytes(data + b"\0" * 40)
    with pytest.raises(reccodec.RecError, match="trailing bytes after the frame"):
        reccodec.open(p)
    with pytest.raises(reccodec.RecError, match="trailing bytes after the frame"):
        reccodec.open(p, recover=True)
    from click.testing import CliRunner

    from reccodec.cli import main

    r = CliRunner().invoke(main, ["decompress", str(p), "-o", str(tmp_path / "t.bin")])
    assert r.exit_code != 0 and "trailing bytes after the frame" in r.output and "archive" not in r.output
    assert "Traceback" not in r.output and not (tmp_path / "t.bin").exists()


def test_archive_writer_reader_search_merge(tmp_path):
    scans = [np.fromfile(ROOT / "fixtures" / f"kitti00_{i:06d}.bin", np.float32).reshape(-1, 4) for i in (0, 90, 199)]
    path = tmp_path / "drive.rec"
    poses = [np.eye(4) for _ in scans]
    for i, P in enumerate(poses):
        P[0, 3] = 10.0 * i
    with reccodec.open(path, "w") as w:
        for i, (s, P) in enumerate(zip(scans, poses)):
            assert w.append(s, pose=P, stamp=0.1 * i) == i
        assert not path.exists()  # written to a part file, renamed at the end
    with reccodec.open(path) as a:
        assert len(a) == 3 and [len(c) for c in a] == [len(s) for s in scans]
        assert np.allclose(a.poses[2], poses[2]) and np.allclose(a.timestamps, [0.0, 0.1, 0.2])
        assert a[-1].pose is not None and a[1].stamp == pytest.approx(0.1)
        assert {m.index for m in a.search(0, k=5)} == {1, 2}  # the query frame is left out
        assert a.search(0, k=5, exclude_self=False)[0].index == 0
        assert a.search(scans[1][:, :3], k=1)[0].index == 1
        m = a.merge(voxel=1.0)
        assert 1000 < len(m) < sum(map(len, scans)) and m.xyz[:, 0].max() > 20
    with pytest.raises(ValueError):
        with reccodec.open(tmp_path / "bad.rec", "w") as w:
            w.append(scans[0])
            raise ValueError("stop")
    assert not (tmp_path / "bad.rec").exists() and not (tmp_path / "bad.rec.part").exists()


def test_encoder_fits_the_sensor_once():
    scans = [np.fromfile(ROOT / "fixtures" / f"kitti00_{i:06d}.bin", np.float32).reshape(-1, 4) for i in (0, 90)]
    enc = reccodec.Encoder(codec="points")
    a = enc.compress(scans[0])
    assert enc.sensor is not None
    b, info = enc.compress(scans[1], return_info=True)
    assert info.sensor == enc.sensor
    dec = reccodec.Decoder()
    assert len(dec.decompress(a)) == len(scans[0]) and len(dec.decompress(b)) == len(scans[1])
    # the stream's state is its sensor and the laser table its first frame refitted
    assert "table" in enc.carry and b == reccodec.compress(scans[1], sensor=enc.sensor, **enc.carry)


def test_readme_library_example_runs_as_written(tmp_path):
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Library"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert 6 <= len(code.strip().splitlines()) <= 14
    os.symlink(ROOT / "fixtures", tmp_path / "fixtures")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "points back (points)" in r.stdout
    assert (tmp_path / "scan.pcd").exists()

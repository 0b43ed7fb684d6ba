"""Multi-frame archives: build (serial, process pool, Dask), list, extract, merge, resume, faults.

The golden vector ``fixtures/golden/archive_range_v1.rec`` pins the archive index layout;
``pytest tests/test_archive.py --regen-golden`` rewrites it after a deliberate change.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from reccodec import api
from reccodec import batch as archive
from reccodec.cli import main
from reccodec.cli.archive_cmd import list_cmd
from reccodec.container import RecFile
from reccodec.errors import RecError
from reccodec.learn.datasets import KittiSequence

# KITTI odometry 00's velodyne -> left camera transform (calib.txt's Tr line)
KITTI00_CALIB = (
    "Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 "
    "-7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 "
    "9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01\n"
)

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "fixtures" / "golden"
SCANS = sorted((ROOT / "fixtures").glob("kitti00_*.bin"))
FAST = ["--codec", "range", "--sensor", "kitti-hdl64", "--no-latent", "-q"]


def run(*args, cmd=main):
    return CliRunner().invoke(cmd, [str(a) for a in args], catch_exceptions=False)


def _poses(n: int) -> np.ndarray:
    """Camera poses: forward along z with a slow yaw (KITTI camera frame)."""
    P = np.tile(np.eye(4), (n, 1, 1))
    a = np.linspace(0, 0.5, n)
    P[:, 0, 0], P[:, 0, 2], P[:, 2, 0], P[:, 2, 2] = np.cos(a), np.sin(a), -np.sin(a), np.cos(a)
    P[:, 0, 3], P[:, 2, 3] = np.arange(n) * 0.05, np.arange(n) * 0.8
    return P


def make_kitti(root: Path, frames, n_poses: int = 200, step: int = 1, link: bool = False) -> Path:
    """A KITTI layout whose frame f is fixture f % 3 (every ``step``-th point)."""
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    for f in frames:
        dst = seq / "velodyne" / f"{f:06d}.bin"
        src = SCANS[f % 3]
        if step == 1 and link:
            os.symlink(src, dst)
        else:
            pts = np.fromfile(src, np.float32).reshape(-1, 4)[::step]
            pts.tofile(dst)
    (seq / "calib.txt").write_text(KITTI00_CALIB)
    np.savetxt(root / "poses" / "00.txt", _poses(n_poses)[:, :3, :].reshape(n_poses, 12), fmt="%.9e")
    np.savetxt(seq / "times.txt", np.arange(n_poses) * 0.1 + 0.05, fmt="%.6e")
    return seq


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    return make_kitti(tmp_path_factory.mktemp("kitti"), [0, 90, 199])


@pytest.fixture(scope="module")
def drive(kitti, tmp_path_factory):
    out = tmp_path_factory.mktemp("arc") / "drive.rec"
    res = run("compress", "-r", kitti, "-o", out, *FAST)
    assert res.exit_code == 0, res.stderr
    return out


# --------------------------------------------------------------------------- build and read
def test_info_on_an_archive_gives_totals(drive, kitti):
    res = run("info", drive, "--json")
    d = json.loads(res.stdout)
    with RecFile.open(drive) as ar:
        pts = sum(ar.read_frame(i).header["points"] for i in range(len(ar)))
    src = sum(p.stat().st_size for p in (kitti / "velodyne").glob("*.bin"))
    assert d["frames"] == 3 and d["points"] == pts
    assert d["ratio"] == pytest.approx(src / drive.stat().st_size, rel=1e-3)


def test_an_archive_does_not_extract_into_a_point_file_name(drive, tmp_path):
    res = run("decompress", drive, "-o", tmp_path / "out.bin")
    assert res.exit_code == 1 and "extract to a directory" in res.stderr
    assert not (tmp_path / "out.bin").exists()
    res = run("decompress", drive, "--frames", "2:1", "-o", tmp_path / "o")
    assert res.exit_code == 1 and "selects no frames" in res.stderr and not (tmp_path / "o").exists()


def test_archive_index_poses_and_random_access(drive, kitti):
    ks = KittiSequence(str(kitti.parent.parent), "00")
    with RecFile.open(drive) as rf:  # the container's own reader accepts it
        assert rf.archive and len(rf) == 3
    with RecFile.open(drive) as ar:
        assert ar.indexed and len(ar) == 3
        assert ar.meta["sequence"] == "00" and ar.meta["codec"] == "range"
        off = 0
        for i, e in enumerate(ar.entries):
            assert e["offset"] == off and e["length"] > e["header_length"] > 0
            off += e["length"]
            assert e["frame"] == int(ks.frames[i]) and e["name"] == f"{ks.frames[i]:06d}.bin"
            assert e["timestamp"] == pytest.approx(ks.scan_times[i])
            np.testing.assert_allclose(np.reshape(e["pose"], (4, 4)), ks.poses[i], atol=1e-12)
            assert "latent_in" not in e  # --no-latent
        h = ar.read_header(2)
        assert h["meta"]["frame"] == 199 and h["source"]["name"] == "000199.bin"
        # frame 2 decodes like the single-file path
        ref = api.decompress(api.compress(np.fromfile(SCANS[199 % 3], np.float32).reshape(-1, 4)[:, :3],
                                          codec="range", sensor="kitti-hdl64", latent=False)).xyz
        assert np.array_equal(api.decompress(ar.read_frame(2)).xyz, ref)


def test_list_json_and_text(drive):
    res = run(drive, "--json", "--check", cmd=list_cmd)
    assert res.exit_code == 0, res.stderr
    d = json.loads(res.stdout)
    assert [r["index"] for r in d["frames"]] == [0, 1, 2]
    assert all(r["checksum"] == "ok" and r["codec"] == "range" for r in d["frames"])
    assert d["frames"][1]["timestamp"] == pytest.approx(9.05) and len(d["frames"][1]["translation"]) == 3
    res = run(drive, cmd=list_cmd)
    assert res.exit_code == 0 and "000090.bin" in res.stdout and "3 frames" in res.stdout


def _has_model() -> bool:
    from reccodec.codecs.recnet.engine import model_for_sensor
    from reccodec.errors import RecError
    from reccodec.sensor import get_sensor

    try:
        model_for_sensor(get_sensor("kitti-hdl64"))
        return True
    except RecError:
        return False


def test_latent_location(kitti, tmp_path):
    assert _has_model(), "no shipped RecNet model for kitti-hdl64"
    out = tmp_path / "lat.rec"
    assert run("compress", "-r", kitti, "-o", out, "--codec", "range", "--sensor", "kitti-hdl64", "-q").exit_code == 0
    with RecFile.open(out) as ar:
        assert all(e["latent_in"] == "header" for e in ar.entries)
        assert "data" in ar.read_header(1)["latent"]
    out = tmp_path / "net.rec"
    res = run("compress", "-r", kitti, "-o", out, "--codec", "recnet", "--sensor", "kitti-hdl64", "-q")
    assert res.exit_code == 0, res.stderr
    with RecFile.open(out) as ar:
        assert all(e["latent_in"] == "payload" and e["codec"] == "recnet" for e in ar.entries)
        assert len(api.decompress(ar.read_frame(0)).xyz) > 1000


def test_process_pool_matches_serial(drive, kitti, tmp_path):
    out = tmp_path / "t2.rec"
    res = run("compress", "-r", kitti, "-o", out, "-T", "2", *FAST)
    assert res.exit_code == 0, res.stderr
    assert out.read_bytes() == drive.read_bytes()


def test_several_files_need_archive_flag(tmp_path):
    a, b = tmp_path / "000001.bin", tmp_path / "000002.bin"
    a.write_bytes(SCANS[0].read_bytes())
    b.write_bytes(SCANS[1].read_bytes())
    res = run("compress", a, b, "-o", tmp_path / "x.rec", *FAST)
    assert res.exit_code != 0 and not (tmp_path / "x.rec").exists()
    poses = tmp_path / "poses.txt"
    np.savetxt(poses, _poses(3)[:, :3, :].reshape(3, 12))
    res = run("compress", "--archive", b, a, "-o", tmp_path / "x.rec", "--poses", poses, *FAST)
    assert res.exit_code == 1 and "--calib" in res.stderr and not (tmp_path / "x.rec").exists()
    res = run("compress", "--archive", b, a, "-o", tmp_path / "x.rec", "--poses", poses, "--calib", "identity", *FAST)
    assert res.exit_code == 0, res.stderr
    with RecFile.open(tmp_path / "x.rec") as ar:
        assert [e["name"] for e in ar.entries] == ["000002.bin", "000001.bin"]  # order given
        assert [e["frame"] for e in ar.entries] == [2, 1]  # numeric names index the poses
        np.testing.assert_allclose(ar.pose(0), _poses(3)[2])
    res = run("compress", a, "--poses", poses)
    assert res.exit_code == 2 and "archive" in res.stderr  # usage error, single-file mode untouched


def test_parse_frames():
    assert archive.parse_frames("1:3", 10) == [1, 2]
    assert archive.parse_frames("::4", 10) == [0, 4, 8]
    assert archive.parse_frames("-2:", 10) == [8, 9]
    assert archive.parse_frames("7,0:2,7", 10) == [7, 0, 1]
    assert archive.parse_frames(None, 3) == [0, 1, 2]
    for bad in ("1:2:0", "x", "1:2:3:4", "10", "5:2"):
        with pytest.raises(RecError):
            archive.parse_frames(bad, 10)


# --------------------------------------------------------------------------- extract and merge
def test_decompress_frames_slice(drive, tmp_path):
    out = tmp_path / "out"
    res = run("decompress", drive, "--frames", "1:", "-o", out, "-q")
    assert res.exit_code == 0, res.stderr
    assert sorted(p.name for p in out.iterdir()) == ["000090.bin", "000199.bin"]
    with RecFile.open(drive) as ar:
        back = np.fromfile(out / "000199.bin", np.float32).reshape(-1, 4)
        assert np.array_equal(back[:, :3], api.decompress(ar.read_frame(2)).xyz)
    res = run("decompress", drive, "--frames", "0", "-o", out, "--format", "pcd", "-q")
    assert res.exit_code == 0 and (out / "000000.pcd").exists()
    assert run("decompress", drive, "--frames", "1", "-o", out, "-q").exit_code == 1  # exists, no -f


def test_voxel_map_streaming_equals_one_shot():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(20000, 3)) * 30
    one = archive.VoxelMap(0.7)
    one.add(pts)
    streamed = archive.VoxelMap(0.7, flush_points=3000)
    for chunk in np.array_split(pts, 9):
        streamed.add(chunk)
    np.testing.assert_allclose(streamed.points(), one.points(), atol=1e-5)
    keys = np.unique(np.floor(pts / 0.7), axis=0)
    assert len(one.points()) == len(keys)


def test_merge_map(drive, tmp_path):
    out = tmp_path / "map.pcd"
    res = run("decompress", drive, "--merge", "--voxel", "0.5", "-o", out, "-q")
    assert res.exit_code == 0, res.stderr
    from reccodec.formats import read_points

    got = read_points(out).xyz
    ref = archive.VoxelMap(0.5)
    with RecFile.open(drive) as ar:
        for i in range(len(ar)):
            ref.add(archive.transform(api.decompress(ar.read_frame(i)).xyz, ar.pose(i)))
    np.testing.assert_allclose(got, ref.points(), atol=1e-4)
    # frames were moved apart by their poses (0.8 m a frame along the world z, KITTI's camera 0)
    assert np.ptp(got[:, 2]) > 150


def test_merge_keeps_the_intensity_of_points_frames(tmp_path):
    seq = make_kitti(tmp_path / "k", [0, 90, 199], step=20)
    arc = tmp_path / "p.rec"
    assert run("compress", "-r", seq, "-o", arc, "--codec", "points", "--no-latent", "-q").exit_code == 0
    src = np.concatenate([np.fromfile(f, np.float32).reshape(-1, 4) for f in sorted((seq / "velodyne").glob("*.bin"))])
    out = tmp_path / "map.bin"
    assert run("decompress", arc, "--merge", "-o", out, "-q").exit_code == 0
    got = np.fromfile(out, np.float32).reshape(-1, 4)
    assert len(got) == len(src)
    np.testing.assert_array_equal(np.sort(got[:, 3]), np.sort(src[:, 3]))  # lossless, order changes
    vox = tmp_path / "vox.npy"
    assert run("decompress", arc, "--merge", "--voxel", "1.0", "-o", vox, "-q").exit_code == 0
    v = np.load(vox)
    assert v.shape[1] == 4 and len(v) < len(src) and v[:, 3].min() >= src[:, 3].min() and v[:, 3].max() <= src[:, 3].max()
    assert np.ptp(v[:, 3]) > 0


def test_merge_with_poses_override(drive, kitti, tmp_path):
    a, b = tmp_path / "a.npy", tmp_path / "b.npy"
    assert run("decompress", drive, "--merge", "-o", a, "-q").exit_code == 0
    poses = kitti.parent.parent / "poses" / "00.txt"
    res = run("decompress", drive, "--merge", "-o", b, "--poses", poses, "--calib", kitti / "calib.txt", "-q")
    assert res.exit_code == 0, res.stderr
    np.testing.assert_allclose(np.load(a), np.load(b), atol=1e-4)


# --------------------------------------------------------------------------- distributed
def test_dask_local_cluster(tmp_path):
    import distributed
    seq = make_kitti(tmp_path / "k", range(6), n_poses=6, link=True)
    ref = tmp_path / "ref.rec"
    assert run("compress", "-r", seq, "-o", ref, *FAST).exit_code == 0
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cl:
        out = tmp_path / "dask.rec"
        res = run("compress", "-r", seq, "-o", out, "--engine", "dask", "--scheduler", cl.scheduler_address, *FAST)
        assert res.exit_code == 0, res.stderr
    assert out.read_bytes() == ref.read_bytes()
    assert run("test", out, "-q").exit_code == 0
    out2 = tmp_path / "dask2.rec"  # no --scheduler: a LocalCluster of -T workers
    res = run("compress", "-r", seq, "-o", out2, "--engine", "dask", "-T", "2", *FAST)
    assert res.exit_code == 0, res.stderr
    assert out2.read_bytes() == ref.read_bytes()


# --------------------------------------------------------------------------- faults
def test_resume_truncated_partial(tmp_path):
    seq = make_kitti(tmp_path / "k", range(5), n_poses=5, link=True)
    ref = tmp_path / "ref.rec"
    assert run("compress", "-r", seq, "-o", ref, *FAST).exit_code == 0
    with RecFile.open(ref) as ar:
        cut = ar.entries[2]["offset"] + ar.entries[2]["length"] // 2  # torn inside frame 2
    out = tmp_path / "out.rec"
    part = tmp_path / "out.rec.part"
    part.write_bytes(ref.read_bytes()[:cut])
    res = run("compress", "-r", seq, "-o", out, *FAST)
    assert res.exit_code == 1 and "--resume" in res.stderr and not out.exists()
    res = run("compress", "-r", seq, "-o", out, "--resume", "--max-error", "0.05", *FAST)
    assert res.exit_code == 1 and "other codec options" in res.stderr and not out.exists()
    res = run("compress", "-r", seq, "-o", out, "--resume", *FAST[:-1])
    assert res.exit_code == 0, res.stderr
    assert "resuming after 2 valid frames" in res.stderr
    assert out.read_bytes() == ref.read_bytes() and not part.exists()
    # a complete .part (killed before the rename) resumes to the same archive
    part.write_bytes(ref.read_bytes())
    out.unlink()
    assert run("compress", "-r", seq, "-o", out, "--resume", *FAST).exit_code == 0
    assert out.read_bytes() == ref.read_bytes()


def test_killed_archiver_leaves_no_archive_then_resumes(tmp_path):
    seq = make_kitti(tmp_path / "k", range(40), n_poses=40, link=True)
    out = tmp_path / "out.rec"
    part = tmp_path / "out.rec.part"
    opts = ["--codec", "range", "--sensor", "kitti-hdl64", "-q"]  # latent on: slower frames
    args = ["-r", str(seq), "-o", str(out), *opts]
    p = subprocess.Popen([sys.executable, "-m", "reccodec", "compress", *args], stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and p.poll() is None:
        if part.exists() and part.stat().st_size > 60_000:  # a frame or two written
            break
        time.sleep(0.005)
    assert p.poll() is None, "archiver finished before it could be killed"
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not out.exists() and part.exists()
    res = run("compress", *args, "--resume")
    assert res.exit_code == 0, res.stderr
    ref = tmp_path / "ref.rec"
    assert run("compress", "-r", seq, "-o", ref, *opts).exit_code == 0
    assert out.read_bytes() == ref.read_bytes()


def _flip(path: Path, pos: int, out: Path) -> Path:
    b = bytearray(path.read_bytes())
    b[pos] ^= 0x10
    out.write_bytes(bytes(b))
    return out


@pytest.mark.parametrize("where", ["payload", "header"])
def test_corrupt_frame_is_reported_and_others_decode(drive, tmp_path, where):
    with RecFile.open(drive) as ar:
        e = ar.entries[1]
    pos = e["offset"] + (e["header_length"] // 2 + 20 if where == "header" else e["length"] - 100)
    bad = _flip(drive, pos, tmp_path / "bad.rec")
    res = run("test", bad)
    assert res.exit_code == 1 and "frame 1" in res.stderr and "Traceback" not in res.stderr
    assert "frame 0" not in res.stderr and "frame 2" not in res.stderr
    out = tmp_path / "x"
    res = run("decompress", bad, "--frames", ":", "-o", out, "-q")
    assert res.exit_code == 1 and "frame 1" in res.stderr
    assert sorted(p.name for p in out.iterdir()) == ["000000.bin", "000199.bin"]
    res = run(bad, "--check", "--json", cmd=list_cmd)
    assert res.exit_code == 1
    assert [r["checksum"] for r in json.loads(res.stdout)["frames"]] == ["ok", "bad", "ok"]


def test_corrupt_index_falls_back_to_walking(drive, tmp_path):
    with RecFile.open(drive) as ar:
        idx = ar.entries[-1]["offset"] + ar.entries[-1]["length"]
    bad = _flip(drive, idx + 12, tmp_path / "idx.rec")
    res = run("test", bad)
    assert res.exit_code == 1 and "index" in res.stderr and "3 frames found" in res.stderr
    res = run("decompress", bad, "--frames", "2", "-o", tmp_path / "o", "-q")
    assert res.exit_code == 1 and (tmp_path / "o" / "000199.bin").exists()


# --------------------------------------------------------------------------- golden vector
def _golden_archive(tmp: Path) -> bytes:
    seq = make_kitti(tmp / "k", [0, 90, 199], step=40)
    items, meta = archive.collect_inputs([str(seq)])
    cfg = archive.EncodeConfig(codec="range", sensor="kitti-hdl64", latent=False, options={"max_error": 0.01})
    out = tmp / "golden.rec"
    archive.create_archive(items, str(out), cfg, meta=meta)
    return out.read_bytes()


def test_archive_golden(tmp_path, regen_golden):
    data = _golden_archive(tmp_path)
    path = GOLDEN / "archive_range_v1.rec"
    if regen_golden:
        path.write_bytes(data)
    assert path.read_bytes() == data, "archive writer output changed; bump the format version or regenerate"
    with RecFile.open(path) as ar:
        assert [e["frame"] for e in ar.entries] == [0, 90, 199]
        assert [e["timestamp"] for e in ar.entries] == pytest.approx([0.05, 9.05, 19.95])
        assert ar.entries[0]["header_length"] > 0 and ar.entries[2]["codec"] == "range"
        for i in range(3):
            assert len(api.decompress(ar.read_frame(i)).xyz) == ar.entries[i]["kept"] > 1000

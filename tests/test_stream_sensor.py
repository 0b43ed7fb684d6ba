"""The sensor is fitted once per stream: later frames are checked (the share of their far
points on the stream's rings) and refitted only where the check fails; archives record the
refits in their index meta and write the same bytes for every -T."""

from pathlib import Path

import numpy as np
from click.testing import CliRunner

import reccodec
from reccodec.cli import main
from reccodec.container import RecFile
from reccodec.sensor import get_sensor, needs_refit, ring_share

ROOT = Path(__file__).resolve().parents[1]
SCANS = sorted((ROOT / "fixtures").glob("kitti00_*.bin"))


def _kitti(path) -> np.ndarray:
    return np.fromfile(path, np.float32).reshape(-1, 4)


def _vlp16(seed: int) -> np.ndarray:
    """A VLP-16 scan in firing order (ring after ring): walls at 8..40 m, ground 1.7 m below; x, y, z, i."""
    rng = np.random.default_rng(seed)
    az = np.arange(1800) * 2 * np.pi / 1800
    wall = 8 + 32 * (0.5 + 0.5 * np.sin(3 * az + seed)) ** 2
    pts = []
    for e in np.radians(get_sensor("vlp16").lasers.elevations):
        rho = np.minimum(wall, 1.7 / -np.tan(e)) if np.tan(e) < 0 else wall.copy()
        keep = rng.random(len(az)) > 0.1
        r = rho[keep] * (1 + 0.0005 * rng.standard_normal(keep.sum()))
        a = az[keep]
        pts.append(np.stack([r * np.cos(a), r * np.sin(a), r * np.tan(e), rng.random(keep.sum())], 1))
    return np.concatenate(pts).astype(np.float32)


def test_check_tells_the_stream_sensor_from_another():
    kitti, vlp = _kitti(SCANS[0])[:, :3], _vlp16(0)[:, :3]
    hdl, v16 = get_sensor("kitti-hdl64"), get_sensor("vlp16")
    own = ring_share(hdl, kitti)
    assert own > 0.5
    for other in SCANS[1:]:  # the same sensor, other frames: no refit
        assert not needs_refit(ring_share(hdl, _kitti(other)[:, :3]), own)
    assert needs_refit(ring_share(hdl, vlp), own)
    assert needs_refit(ring_share(v16, kitti), ring_share(v16, vlp))
    assert ring_share(hdl, kitti) == own  # the same points for the same cloud


def _mixed():
    """KITTI frames, then VLP-16 frames: the sensor changes once."""
    return [_kitti(p) for p in SCANS] + [_vlp16(s) for s in (1, 2)]


def test_writer_refits_once_where_the_sensor_changes(tmp_path):
    out = tmp_path / "mixed.rec"
    with reccodec.open(out, "w", latent=False) as w:
        for scan in _mixed():
            w.append(scan[:, :3], intensity=scan[:, 3])
    assert w.encoder.refits == [{"frame": len(SCANS), "sensor": "vlp16"}]
    a = reccodec.open(out)
    names = [a.header(i)["sensor"]["name"] for i in range(len(a))]
    assert names == ["kitti-hdl64"] * len(SCANS) + ["vlp16"] * 2
    with RecFile.open(out) as rf:
        assert rf.meta["refits"] == [{"frame": len(SCANS), "sensor": "vlp16"}]
        assert rf.meta["sensor"] == "kitti-hdl64"


def test_encoder_keeps_one_sensor_for_one_sensor():
    enc = reccodec.Encoder(latent=False)
    for p in SCANS:
        enc.compress(_kitti(p)[:, :3])
    assert enc.sensor.name == "kitti-hdl64" and enc.refits == []


def test_archive_refit_is_recorded_and_the_same_for_every_T(tmp_path):
    src = tmp_path / "scans"
    src.mkdir()
    for i, scan in enumerate(_mixed()):
        scan.tofile(src / f"{i:06d}.bin")
    outs = []
    for t in (1, 2):
        out = tmp_path / f"t{t}.rec"
        r = CliRunner().invoke(main, ["compress", "-r", str(src), "-o", str(out), "-T", str(t), "--no-latent"],
                               catch_exceptions=False)
        assert r.exit_code == 0, r.output
        assert "frame 3: the rings no longer fit the stream's sensor; sensor auto -> vlp16" in r.output
        outs.append(out.read_bytes())
        with RecFile.open(out) as rf:
            assert rf.meta["refits"] == [{"frame": 3, "sensor": "vlp16"}]
            assert [rf.info(i).header["sensor"]["name"] for i in range(len(rf))] == ["kitti-hdl64"] * 3 + ["vlp16"] * 2
    assert outs[0] == outs[1]

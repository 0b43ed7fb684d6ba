"""points levels (1 fastest … 9 smallest), one cloud on several threads, a stream's fixed table,
and lossless coding (--max-error 0)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree

import reccodec
from reccodec.cli import main
from reccodec.codecs.points import fit_table, payload, table_for
from reccodec.errors import CodecError, RecError
from reccodec.sensor import get_sensor
from reccodec.threads import codec_threads, set_codec_threads

ROOT = Path(__file__).resolve().parents[1]
SCANS = [ROOT / "fixtures" / f"kitti00_{i:06d}.bin" for i in (0, 90, 199)]


def load(p):
    return np.fromfile(p, np.float32).reshape(-1, 4)


def _within(a, c, e=0.01):
    d = cKDTree(np.asarray(c.xyz, np.float64)).query(np.asarray(a[:, :3], np.float64))[0]
    return len(c.xyz) == len(a) and d.max() <= e and np.array_equal(np.sort(c.intensity), np.sort(a[:, 3]))


@pytest.mark.parametrize("level", range(1, 10))
def test_every_level_round_trips_within_the_bound(level):
    a = load(SCANS[1])
    data = reccodec.compress(a, level=level, latent=False)
    c = reccodec.decompress(data)
    assert c.codec == "points" and c.header["codec_params"]["level"] == level
    assert _within(a, c)
    assert reccodec.compress(a, level=level, latent=False) == data  # deterministic


def test_levels_trade_speed_for_size():
    a = load(SCANS[0])
    size = {lv: len(reccodec.compress(a, level=lv, latent=False)) for lv in (1, 5, 9)}
    assert size[9] < size[5] < size[1]


@pytest.mark.parametrize("level", [0, 10, -1, 2.5, True, "3"])
def test_a_level_outside_1_to_9_is_a_clear_error(level):
    with pytest.raises(CodecError, match="1..9"):
        reccodec.compress(load(SCANS[0])[:2000], codec="points", level=level, latent=False)


def test_cli_level_flags(tmp_path):
    r = CliRunner()
    out = {}
    for flag in ("-1", "-9"):
        o = tmp_path / f"x{flag}.rec"
        res = r.invoke(main, ["compress", str(SCANS[2]), flag, "--no-latent", "-q", "-o", str(o)])
        assert res.exit_code == 0, res.output
        out[flag] = o.read_bytes()
        assert reccodec.decompress(out[flag]).header["codec_params"]["level"] == int(flag[1])
    o = tmp_path / "l9.rec"
    assert r.invoke(main, ["compress", str(SCANS[2]), "--level", "9", "--no-latent", "-q", "-o", str(o)]).exit_code == 0
    assert o.read_bytes() == out["-9"]
    res = r.invoke(main, ["compress", str(SCANS[2]), "-1", "-3", "-o", str(tmp_path / "y.rec")])
    assert res.exit_code != 0 and "one level" in res.output
    res = r.invoke(main, ["compress", str(SCANS[2]), "--level", "12", "-o", str(tmp_path / "z.rec")])
    assert res.exit_code != 0 and "1..9" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "z.rec").exists()


@pytest.mark.parametrize("level", [1, 5])
def test_threads_never_change_the_bytes(level):
    a = load(SCANS[0])
    before = codec_threads()
    try:
        set_codec_threads(1)
        one = reccodec.compress(a, level=level, latent=False)
        set_codec_threads(4)
        many = reccodec.compress(a, level=level, latent=False)
        assert many == one
        assert _within(a, reccodec.decompress(many))
    finally:
        set_codec_threads(before)


def test_segments_are_set_by_the_level():
    counts = np.array([100] * 64)
    assert list(payload.segments(counts, 1)) == [0, 16, 32, 48, 64]
    assert list(payload.segments(counts, 5)) == [0, 32, 64]
    assert list(payload.segments(counts, 9)) == [0, 64]
    assert list(payload.segments(np.array([5, 0, 7]), 1)) == [0, 1, 2, 3]  # never an empty segment
    assert list(payload.segments(np.zeros(0, np.int64), 1)) == [0, 0]


def test_a_stream_codes_later_frames_against_its_first_table():
    scans = [load(p) for p in SCANS[:2]]
    enc = reccodec.Encoder(codec="points", level=1, latent=False)
    first, info = enc.compress(scans[0], return_info=True)
    assert "table" in info.stream_options and enc.carry
    data, info2 = enc.compress(scans[1], return_info=True)
    assert not info2.stream_options  # no refit: the carried table fitted
    assert _within(scans[1], reccodec.decompress(data))
    # a table that no longer fits is refitted on the frame (and handed on)
    bad = scans[1].copy()
    bad[:, 2] += 0.8 * np.hypot(bad[:, 0], bad[:, 1]) * 0.05  # the head tilts by ~3 degrees
    d3, info3 = enc.compress(bad, return_info=True)
    assert _within(bad, reccodec.decompress(d3))


def test_fixed_table_path_matches_its_reference():
    from reccodec.codecs.points import path
    from reccodec.codecs.points.geometry import Frame
    from reccodec.codecs.points.ring import lookup_tolerance

    a = load(SCANS[1])[::3]
    p = a[:, :3].astype(np.float64)
    t = fit_table(a[:, :3], table_for(a[:, :3], get_sensor("kitti-hdl64")))
    tilt = payload.head_tilt(t)
    lk = path.Lookup(t.elevations, t.offset_array(), lookup_tolerance(t))
    ring = lk.rings(p, tilt)
    assert np.array_equal(ring, lk.rings(p, tilt, python=True)) and (ring >= 0).mean() > 0.8
    L = len(t)
    s_r, s_t, _ = payload.steps(0.01)
    fr = Frame(t.elevations, t.offset_array(), np.zeros(L), tilt, s_r, s_t, np.radians(t.azimuth_step))
    rank = np.empty(L, np.int64)
    rank[np.argsort(-fr.el, kind="stable")] = np.arange(L)
    phi = np.arctan2(p[:, 1], p[:, 0])
    got = path.ring_points(p, phi, ring, rank, fr, 0.01, True, tol=0.05)
    ref = path.ring_points(p, phi, ring, rank, fr, 0.01, True, payload.slack(p, 0.01), tol=0.05, python=True)
    assert len(got[0]) > 0.8 * len(p)
    for g, r in zip(got, ref):
        assert np.array_equal(g, r)
    cs, sn = path.phase_sums(phi, ring, L, fr.daz)
    cs2, sn2 = path.phase_sums(phi, ring, L, fr.daz, python=True)
    assert np.allclose(cs, cs2, atol=1e-9) and np.allclose(sn, sn2, atol=1e-9)
    out = np.empty((len(got[0]), 3))
    ref_out = np.empty_like(out)
    counts = got[5]
    lasers = np.argsort(-fr.el, kind="stable")
    path.xyz(fr, counts, lasers, *got[1:5], out)
    path.xyz(fr, counts, lasers, *got[1:5], ref_out, python=True)
    assert np.abs(out - ref_out).max() < 1e-9


# --------------------------------------------------------------------------- lossless


def test_lossless_gives_back_the_file_bit_for_bit(tmp_path):
    r = CliRunner()
    o, back = tmp_path / "x.rec", tmp_path / "x.bin"
    res = r.invoke(main, ["compress", str(SCANS[1]), "--max-error", "0", "-q", "-o", str(o)])
    assert res.exit_code == 0, res.output
    assert r.invoke(main, ["decompress", str(o), "-q", "-o", str(back)]).exit_code == 0
    assert back.read_bytes() == SCANS[1].read_bytes()  # the same floats, in the same order
    assert o.stat().st_size < 0.8 * SCANS[1].stat().st_size


def test_lossless_keeps_every_field_and_dtype():
    rng = np.random.default_rng(3)
    xyz = (rng.normal(size=(3000, 3)) * 20).astype(np.float32)
    xyz[5] = [-0.0, 1e-42, 3.4e38]  # signed zero, a denormal, near the largest float32
    inten = rng.random(3000).astype(np.float32)
    ring = rng.integers(0, 32, 3000).astype(np.uint16)
    data = reccodec.compress(xyz, intensity=inten, attrs={"ring": ring}, max_error=0, latent=False)
    c = reccodec.decompress(data)
    assert c.xyz.dtype == np.float32 and np.array_equal(c.xyz.view(np.uint8), xyz.view(np.uint8))
    assert np.array_equal(c.intensity, inten) and np.array_equal(c.attrs["ring"], ring)
    assert c.attrs["ring"].dtype == np.uint16


def test_negative_max_error_is_refused():
    with pytest.raises(RecError, match="max-error"):
        reccodec.compress(load(SCANS[0])[:100], codec="points", max_error=-0.01)


@pytest.mark.parametrize("tilt", [(10.0, -7.0), (5.0, 12.0)])
def test_a_tilted_mount_codes_its_rings_in_the_sensor_frame(tilt):
    """A scan from a tilted mount (NCLT's HDL-32E) codes about as small as the level one."""
    from reccodec.sensor.lasers import rotate, tilt_matrix

    a = load(SCANS[1])
    tilted = np.c_[rotate(a[:, :3].astype(np.float64), tilt_matrix(tilt).T).astype(np.float32), a[:, 3]]
    level = len(reccodec.compress(a, latent=False))
    data = reccodec.compress(tilted, latent=False)
    c = reccodec.decompress(data)
    assert _within(tilted, c)
    assert c.header["codec_params"]["ring_coded"] > 0.95 * len(a)
    assert len(data) < 1.05 * level
    assert data[data.index(b"RPT") + 6] & payload.MODE_ROTATED  # the mode byte says so

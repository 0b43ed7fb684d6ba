import io
import random
import struct

import pytest

from reccodec import container as C
from reccodec.errors import ChecksumError, ContainerError, RecError, VersionError

HEADER = {
    "codec": "test",
    "sensor": {"name": "kitti-hdl64", "fov_up": 3.0, "fov_down": -25.0, "height": 64, "width": 900},
    "points": 3,
    "meta": {"timestamp": 1.5, "pose": [1.0] * 16},
}
PAYLOAD = bytes(range(256)) * 3


def frame_bytes(**kw):
    return C.pack_frame(dict(HEADER, **kw), PAYLOAD)


def test_layout_prefix_and_crcs():
    data = frame_bytes()
    magic, major, minor, flags, hlen, plen = struct.unpack_from("<4sBBHIQ", data)
    assert magic == b"\x89REC" and (major, minor) == (1, 0) and flags == 0
    assert plen == len(PAYLOAD)
    assert len(data) == 28 + hlen + plen
    import zlib

    assert struct.unpack_from("<I", data, 20 + hlen)[0] == zlib.crc32(data[: 20 + hlen])
    assert struct.unpack_from("<I", data, len(data) - 4)[0] == zlib.crc32(data[:-4])


def test_round_trip_and_determinism():
    a, b = frame_bytes(), frame_bytes()
    assert a == b
    frame, end = C.unpack_frame(a)
    assert end == len(a) and frame.payload == PAYLOAD
    assert frame.header["meta"]["pose"] == [1.0] * 16


def test_header_key_order_does_not_matter():
    h2 = dict(reversed(list(HEADER.items())))
    assert C.pack_frame(h2, PAYLOAD) == frame_bytes()


def test_unknown_header_keys_ignored():
    frame, _ = C.unpack_frame(frame_bytes(future_key={"x": 1}))
    assert frame.header["codec"] == "test"


def test_latent_flag_set():
    data = C.pack_frame(dict(HEADER, latent={"dtype": "f2", "shape": [1], "data": b"\0\0"}), b"")
    assert struct.unpack_from("<H", data, 6)[0] & C.FLAG_LATENT


def test_missing_required_key():
    with pytest.raises(ContainerError):
        C.pack_frame({"codec": "x"}, b"")


def _set_flags(data, flags):
    b = bytearray(data)
    struct.pack_into("<H", b, 6, flags)
    return bytes(b)


def test_reserved_flag_rejected_unused_ignored():
    data = frame_bytes()
    with pytest.raises(ContainerError, match="reserved"):
        C.unpack_frame(_set_flags(data, 0x0100))
    # an unused bit passes the structural check; only the checksum (over the prefix) objects
    with pytest.raises(ChecksumError):
        C.unpack_frame(_set_flags(data, 0x0004))
    fixed = bytearray(_set_flags(data, 0x0004))
    import zlib

    hlen = struct.unpack_from("<I", fixed, 8)[0]
    struct.pack_into("<I", fixed, 20 + hlen, zlib.crc32(bytes(fixed[: 20 + hlen])))
    struct.pack_into("<I", fixed, len(fixed) - 4, zlib.crc32(bytes(fixed[:-4])))
    frame, _ = C.unpack_frame(bytes(fixed))
    assert frame.payload == PAYLOAD


def test_bad_magic_and_future_major():
    data = bytearray(frame_bytes())
    bad = bytes(b"XXXX" + data[4:])
    with pytest.raises(ContainerError, match="magic"):
        C.unpack_frame(bad)
    data[4] = 2
    with pytest.raises(VersionError, match="major version 2"):
        C.unpack_frame(bytes(data))


def test_every_truncation_rejected():
    data = frame_bytes()
    for n in range(len(data)):
        with pytest.raises(ContainerError):
            C.unpack_frame(data[:n])


def test_every_single_byte_flip_detected():
    data = frame_bytes()
    for i in range(len(data)):
        b = bytearray(data)
        b[i] ^= 0x5A
        with pytest.raises(ContainerError):
            C.unpack_frame(bytes(b))


def test_fuzz_only_own_errors():
    rng = random.Random(1234)
    base = frame_bytes()
    for _ in range(4000):
        b = bytearray(base)
        kind = rng.random()
        if kind < 0.5:
            for _ in range(rng.randint(1, 8)):
                b[rng.randrange(len(b))] = rng.randrange(256)
        elif kind < 0.75:
            del b[rng.randrange(len(b)) :]
        else:
            pos = rng.randrange(len(b))
            b[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        try:
            C.unpack_frame(bytes(b))
        except RecError:
            pass


def write_archive(n=3):
    buf = io.BytesIO()
    w = C.ArchiveWriter(buf, meta={"sequence": "00"})
    for i in range(n):
        w.add(dict(HEADER, points=i, meta={"frame": i}), PAYLOAD[: 10 * (i + 1)], {"timestamp": 0.1 * i})
    w.close()
    return buf.getvalue()


def test_archive_random_access(tmp_path):
    p = tmp_path / "a.rec"
    p.write_bytes(write_archive(3))
    with C.RecFile.open(p) as rf:
        assert rf.archive and len(rf) == 3
        assert rf.index["meta"] == {"sequence": "00"}
        assert rf.frames[2].header["meta"]["frame"] == 2
        f1 = rf.read_frame(1)
        assert f1.payload == PAYLOAD[:20]
        assert f1.flags & C.FLAG_ARCHIVE_MEMBER
        assert [e["timestamp"] for e in rf.index["frames"]] == [0.0, 0.1, 0.2]


def test_archive_corruption_and_truncation(tmp_path):
    data = write_archive(3)
    p = tmp_path / "a.rec"
    for n in (len(data) - 1, len(data) - 24, len(data) // 2):
        p.write_bytes(data[:n])
        with pytest.raises(ContainerError):
            C.RecFile.open(p)
    # a flipped payload byte in frame 1 spoils only frame 1
    with C.RecFile.open(_write(p, data)) as rf:
        off = rf.frames[1].payload_offset
    b = bytearray(data)
    b[off] ^= 1
    with C.RecFile.open(_write(p, bytes(b))) as rf:
        rf.read_frame(0)
        rf.read_frame(2)
        with pytest.raises(ChecksumError):
            rf.read_frame(1)


def _write(p, data):
    p.write_bytes(data)
    return p


def test_single_frame_trailing_garbage(tmp_path):
    p = tmp_path / "x.rec"
    p.write_bytes(frame_bytes() + b"junk" * 10)
    with pytest.raises(ContainerError, match="trailing"):
        C.RecFile.open(p)


def test_open_errors(tmp_path):
    with pytest.raises(ContainerError, match="no such file"):
        C.RecFile.open(tmp_path / "missing.rec")
    (tmp_path / "empty.rec").write_bytes(b"")
    with pytest.raises(ContainerError, match="empty"):
        C.RecFile.open(tmp_path / "empty.rec")

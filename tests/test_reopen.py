"""The peer's reopen index (map.rec.idx): used when it agrees with the map, rebuilt otherwise."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from reccodec import api, container
from reccodec.serve import store as storemod
from reccodec.serve.client import Peer, frame_hash, header_part, send_frames
from reccodec.serve.frames import parse_upload
from reccodec.serve.store import MapStore

from conftest import KITTI_SCANS


def _frame(i: int) -> bytes:
    pts = np.fromfile(KITTI_SCANS[i % 3], dtype=np.float32).reshape(-1, 4)[i // 3 :: 8, :3]
    pose = np.eye(4)
    pose[0, 3] = 5.0 * i
    return api.compress(pts, codec="range", sensor="kitti-hdl64", meta={"frame": i, "pose": pose.ravel().tolist()},
                        source={"name": f"scan{i:03d}.bin"})


@pytest.fixture(scope="module")
def frames() -> list[bytes]:
    base = [_frame(i) for i in range(6)]
    out = []
    for i in range(24):  # renumbered copies: distinct frames, the same places
        f = container.unpack_frame(base[i % 6])[0]
        out.append(container.pack_frame(dict(f.header, meta=dict(f.header["meta"], frame=i)), f.payload))
    return out


def _state(s: MapStore) -> tuple:
    from reccodec.search.encode import query_from_latent

    st = s.status()
    res = []
    for pos in range(0, len(s.db), 5):
        q = query_from_latent(s.model, s._latent(pos), place=s.db.place_of(pos) if s.db.has_places else None)
        res.append([(r.hash, r.index, round(m.score, 6), by) for r, m, by in s.search(q, 5, 32)])
    summaries = [s.frames[i].summary() for i in range(len(s.frames))]
    return st, res, summaries, sorted(s.by_hash)


def _build(path: str, frames: list[bytes]) -> None:
    with MapStore(path) as s:
        for f in frames[:20]:
            s.add(parse_upload(f))
        s.add(parse_upload(header_part(frames[20]), frame_hash(frames[20])))  # header-only
        s.add(parse_upload(header_part(frames[3]), frame_hash(frames[3])))  # known: a duplicate


def _count_reads(monkeypatch) -> list:
    calls = []
    real = storemod._read_stored

    def counted(*a):
        calls.append(a[1])
        return real(*a)

    monkeypatch.setattr(storemod, "_read_stored", counted)
    return calls


def test_a_valid_index_is_used_and_reads_no_frame_headers(tmp_path, frames, monkeypatch):
    path = str(tmp_path / "map.rec")
    _build(path, frames)
    assert os.path.getsize(path + ".idx") > 0 and os.path.getsize(path + ".idx.latents") > 0
    calls = _count_reads(monkeypatch)
    with MapStore(path) as s:
        assert s.recovered["index"] == "used" and len(s.frames) == 20 and s.status()["headers_only"] == 1
        assert len(calls) <= 3  # the first and last frames listed, and a look past them
        used, sums = _state(s), _sums(s)
    os.remove(path + ".idx")
    calls.clear()
    with MapStore(path) as s:  # missing: rebuilt by walking every frame
        assert s.recovered["index"] == "rebuilt" and len(calls) >= 20
        assert _state(s) == used and _sums(s) == sums


def _sums(s: MapStore) -> bytes:
    """The latent database's running sums (its standardisation), as bytes."""
    return s.db._sum.tobytes() + s.db._sq.tobytes()


def test_the_running_sums_come_from_the_index(tmp_path, frames, monkeypatch):
    """A reopen adopts the sums the last block recorded (no descriptor summed again); a block
    without them (an older writer) has them summed in order: the same bits either way."""
    from reccodec.serve import livedb

    path = str(tmp_path / "map.rec")
    _build(path, frames)
    with MapStore(path) as s:
        want = _sums(s)
    summed = []
    real = livedb._sequential_sums
    monkeypatch.setattr(livedb, "_sequential_sums", lambda *a: summed.append(len(a[0])) or real(*a))
    with MapStore(path) as s:
        assert s.recovered["index"] == "used" and _sums(s) == want and summed == []
    monkeypatch.setattr(storemod._idx, "read_records", lambda fd, real=storemod._idx.read_records: (
        lambda got: (got[0], dict(got[1], sums=b""), *got[2:]))(real(fd)))
    with MapStore(path) as s:
        assert s.recovered["index"] == "used" and _sums(s) == want and summed == [len(s.db)]


@pytest.mark.parametrize("damage", ["flip", "truncate", "garbage", "rows"])
def test_a_damaged_index_is_detected_and_rebuilt(tmp_path, frames, damage, monkeypatch):
    path = str(tmp_path / "map.rec")
    _build(path, frames)
    with MapStore(path) as s:
        want = _state(s)
    idx = path + ".idx"
    data = bytearray(open(idx, "rb").read())
    if damage == "flip":  # a record's checksum fails: records after it are cut, the frames walked
        data[len(data) // 2] ^= 0x40
        open(idx, "wb").write(bytes(data))
    elif damage == "truncate":  # a torn tail
        open(idx, "wb").write(bytes(data[: len(data) - 777]))
    elif damage == "garbage":
        open(idx, "wb").write(b"not an index at all")
    else:  # the latent rows lost
        open(path + ".idx.latents", "r+b").truncate(1000)
    with MapStore(path) as s:
        assert _state(s) == want
        assert s.recovered["index"] == ("used" if damage in ("flip", "truncate") else "rebuilt")
    calls = _count_reads(monkeypatch)
    with MapStore(path) as s:  # whole again: the next reopen reads nothing
        assert s.recovered["index"] == "used" and len(calls) <= 3 and _state(s) == want


def test_an_index_that_disagrees_with_the_map_is_rebuilt(tmp_path, frames):
    path, other = str(tmp_path / "map.rec"), str(tmp_path / "other.rec")
    _build(path, frames)
    with MapStore(other) as s:
        for f in frames[4:24]:
            s.add(parse_upload(f))
    os.replace(path + ".idx", other + ".idx")  # another map's index
    with MapStore(other) as s:
        assert s.recovered["index"] == "rebuilt" and s.frames[0].hash == frame_hash(frames[4])
    with MapStore(path) as s:  # an index that lags the map: the frames after it are walked
        s.add(parse_upload(frames[22]))
    with open(path + ".idx", "r+b") as f:
        f.truncate(os.path.getsize(path + ".idx") - 2000)
    with MapStore(path) as s:
        assert s.recovered["index"] == "used" and len(s.frames) == 21
        assert s.frames[20].hash == frame_hash(frames[22])
        cut = s.frames_end - 100
    with open(path, "r+b") as f:  # the archive cut short under the index: never trusted beyond it
        f.truncate(cut)
    with MapStore(path) as s:
        assert s.recovered["index"] == "rebuilt" and len(s.frames) == 20


def _old_layout(path: str, s: MapStore) -> bytes:
    """An index of the previous layout (magic RECIDX\\0\\1, one variable-size record per frame)
    listing the frames of ``s``, as that layout wrote it (searchable kind 0: no search data)."""
    import struct

    import msgpack

    from reccodec.container import frame as fmt

    out = [b"RECIDX\x00\x01"]
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(storemod._pread(s._ix.fileno(), 0, s._ix_end))
    entries = [msgpack.packb(e, use_bin_type=True) for e in unpacker]
    for i in range(len(s.frames)):
        body = struct.pack("<BBqq32s", 0, 0, s._offsets[i], s._lengths[i], bytes.fromhex(s.frames[i].hash))
        body += struct.pack("<I", len(entries[i])) + entries[i]
        head = struct.pack("<IB", len(body), ord("N"))
        out.append(head + body + struct.pack("<I", fmt.crc(head + body)))
    return b"".join(out)


def test_an_index_of_the_previous_layout_is_rebuilt(tmp_path, frames, monkeypatch):
    path = str(tmp_path / "map.rec")
    _build(path, frames)
    with MapStore(path) as s:
        want = _state(s)
        old = _old_layout(path, s)
    with open(path + ".idx", "wb") as f:
        f.write(old)
    with MapStore(path) as s:  # not read as an index of this layout: rebuilt from the map
        assert s.recovered["index"] == "rebuilt" and _state(s) == want
    with open(path + ".idx", "rb") as f:
        assert f.read(8) == storemod._idx.MAGIC != old[:8]
    calls = _count_reads(monkeypatch)
    with MapStore(path) as s:
        assert s.recovered["index"] == "used" and len(calls) <= 3 and _state(s) == want


def test_many_events_replay_column_by_column(tmp_path, frames):
    """Blocks of several flushes, header-only frames made whole later, the journal: the index
    gives the state the map had when it was closed, record ids included."""
    path = str(tmp_path / "map.rec")
    with MapStore(path) as s:
        for f in frames[:6]:
            s.add(parse_upload(f))
        for f in frames[6:10]:
            s.add(parse_upload(header_part(f), frame_hash(f)))
        s.flush()
        for f in frames[6:8] + frames[10:14]:  # two header-only frames made whole
            s.add(parse_upload(f))
        s.flush()
        s.add(parse_upload(header_part(frames[14]), frame_hash(frames[14])))
        s.flush()
        live = _state(s), [s._rid(frame_hash(f)) for f in frames[:16]], s.status()["headers_only"]
    with MapStore(path) as s:
        assert s.recovered["index"] == "used" and live[2] == 3
        assert (_state(s), [s._rid(frame_hash(f)) for f in frames[:16]], s.status()["headers_only"]) == live
    os.remove(path + ".idx")
    with MapStore(path) as s:  # walked: the same frames and hashes (record ids in walking order)
        assert s.recovered["index"] == "rebuilt"
        assert _state(s)[2:] == live[0][2:] and s.status()["headers_only"] == 3


def _serve(db: str, port: int = 0) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-m", "reccodec", "serve", "--db", db, "--port", str(port), "-q"],
                            stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    if not line.startswith("listening on http://"):
        proc.kill()
        raise AssertionError(f"serve did not start: {line}{proc.stderr.read()}")
    threading.Thread(target=proc.stderr.read, daemon=True).start()
    return proc, int(line.strip().rsplit(":", 1)[1])


def test_kill9_mid_upload_keeps_every_acknowledged_frame_and_the_index(tmp_path, frames):
    """kill -9 while frames stream in: every acknowledged frame is in the map after reopen, the
    index is used (no checksum failed: it is not rebuilt) and gives the state a rebuild gives."""
    db = str(tmp_path / "map.rec")
    with MapStore(db) as s:  # a map with a sealed index to start from
        for f in frames[:6]:
            s.add(parse_upload(f))
    stream = [(f"f{i}", frames[i]) for i in range(6, 24)]
    proc, port = _serve(db)
    acked, out = [], {}

    def sender():
        with Peer(f"http://127.0.0.1:{port}", retry_s=1.0) as c:
            try:
                out["stats"] = send_frames(c, stream, on_reply=lambda label, r: acked.append(r["hash"]), window=1)
            except Exception as exc:  # the peer is gone for good
                out["error"] = exc

    t = threading.Thread(target=sender)
    t.start()
    deadline = time.monotonic() + 120
    while len(acked) < 8 and t.is_alive() and time.monotonic() < deadline:
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    at_kill = set(acked)
    t.join(timeout=120)
    assert len(at_kill) >= 8
    with MapStore(db) as s:
        assert s.recovered["index"] == "used" and s.recovered["index_sealed"] is False
        assert at_kill <= set(s.by_hash) and {frame_hash(f) for f in frames[:6]} <= set(s.by_hash)
        assert all(frame_hash(s.frame_bytes(i)) == s.frames[i].hash for i in range(len(s.frames)))
        used, sums = _state(s), _sums(s)
    os.remove(db + ".idx")
    with MapStore(db) as s:
        assert s.recovered["index"] == "rebuilt" and _state(s) == used and _sums(s) == sums

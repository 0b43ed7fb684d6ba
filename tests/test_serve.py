"""The map-sharing peer: a real aiohttp server on 127.0.0.1 (ephemeral ports)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from click.testing import CliRunner

from reccodec import api, container
from reccodec.container import RecFile
from reccodec.serve.app import PeerConfig, ThreadedPeer
from reccodec.serve.client import Peer, PeerError, frame_hash, header_part, send_frames
from reccodec.serve.store import MapStore

from pathlib import Path

from conftest import KITTI_SCANS

POSE = np.eye(4)


def _frame(i: int, scan: int, step: int, start: int = 0, rot_deg: float = 0.0, offset=(0.0, 0.0, 0.0)) -> bytes:
    pts = np.fromfile(KITTI_SCANS[scan], dtype=np.float32).reshape(-1, 4)[start::step, :3].astype(np.float64)
    pts += np.asarray(offset)
    if rot_deg:
        a = np.deg2rad(rot_deg)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        pts = pts @ R.T
    pose = POSE.copy()
    pose[0, 3] = 10.0 * i
    return api.compress(pts.astype(np.float32), codec="range", sensor="kitti-hdl64",
                        meta={"frame": i, "pose": pose.ravel().tolist()}, source={"name": f"scan{i:03d}.bin"})


@pytest.fixture(scope="module")
def frames() -> list[bytes]:
    """Six range frames with latents: the three fixture scans, each at two subsamplings."""
    return [_frame(i, i % 3, 6, start=i // 3) for i in range(6)]


@pytest.fixture
def peer_at(tmp_path):
    """Start an in-process peer on a map in tmp_path; yields a factory (closed at the end)."""
    opened = []

    def start(name="map.rec", **cfg):
        p = ThreadedPeer(str(tmp_path / name), PeerConfig(**cfg))
        opened.append(p.__enter__())
        return p

    yield start
    for p in opened:
        if p._thread.is_alive():
            p.__exit__(None, None, None)


def _stop(p: ThreadedPeer) -> None:
    p.__exit__(None, None, None)


def _raw(url, method, path, body=None, headers=None):
    import http.client
    from urllib.parse import urlsplit

    u = urlsplit(url)
    c = http.client.HTTPConnection(u.hostname, u.port, timeout=30)
    c.request(method, path, body=body, headers=headers or {})
    r = c.getresponse()
    data = r.read()
    c.close()
    return r.status, data


def _reason(data: bytes) -> str:
    msg = json.loads(data)["error"]
    assert "\n" not in msg and msg
    return msg


def test_post_get_status_and_duplicates(peer_at, frames):
    p = peer_at()
    with Peer(p.url, timeout=120) as c:  # the first upload starts the decoder processes: no retry on a loaded machine
        got = [c.post_frame(f) for f in frames[:3]]
        assert [r["index"] for r in got] == [0, 1, 2] and not any(r["duplicate"] for r in got)
        again = c.post_frame(frames[1])
        assert again == dict(got[1], duplicate=True, payload_wanted=False)
        st = c.status()
        assert st["frames"] == 3 and st["model"]["id"] == "recnet-kitti-v1" and st["bytes"] >= sum(map(len, frames[:3]))
        back = container.unpack_frame(c.frame(1))[0]
        orig = container.unpack_frame(frames[1])[0]
        assert back.header == orig.header and back.payload == orig.payload
        assert back.flags & container.FLAG_ARCHIVE_MEMBER
        assert c.frame(got[2]["hash"]) == c.frame(2)
        summ = c.summaries(since=1)
        assert [s["index"] for s in summ["frames"]] == [1, 2] and summ["frames"][0]["name"] == "scan001.bin"
        assert summ["frames"][1]["pose"][3] == 20.0
        status, stubs = _raw(p.url, "GET", "/frames?since=1")
        assert status == 200 and stubs == header_part(c.frame(1)) + header_part(c.frame(2))
        with pytest.raises(PeerError, match="no frame 7"):
            c.frame(7)
    _stop(p)
    with RecFile.open(p.path) as rf:  # the map at rest is an indexed archive
        assert rf.indexed and len(rf) == 3 and rf.entries[1]["sha256"] == got[1]["hash"]
        assert rf.read_frame(1).payload == orig.payload


def _crafted(frame: bytes, **changes) -> bytes:
    f = container.unpack_frame(frame)[0]
    h = dict(f.header, **{k: v for k, v in changes.items() if v is not None})
    for k, v in changes.items():
        if v is None:
            h.pop(k, None)
    return container.pack_frame(h, f.payload)


def test_bad_input_is_refused_and_nothing_is_appended(peer_at, frames):
    p = peer_at(max_body=48 << 10)
    with Peer(p.url) as c:
        c.post_frame(frames[0])
        before = c.status()["frames_bytes"]  # the frame's bytes (the archive's index follows once appends pause)
    assert before == len(frames[0])
    f = bytearray(frames[1])
    flip_payload = bytes(f[:-10]) + bytes([f[-10] ^ 0xFF]) + bytes(f[-9:])
    flip_header = bytes(f[:30]) + bytes([f[30] ^ 0x01]) + bytes(f[31:])
    lat = container.unpack_frame(frames[1])[0].header["latent"]
    cases = [
        (flip_payload, 400, "frame checksum mismatch"),
        (flip_header, 400, "header checksum mismatch"),
        (frames[1][:-7], 400, "frame length disagrees"),
        (b"hello world, not a frame at all", 400, "bad magic"),
        (b"", 400, "empty body"),
        (_crafted(frames[1], codec="nosuch"), 422, "unknown codec 'nosuch'"),
        (_crafted(frames[1], model=None), 422, "no model id"),
        (_crafted(frames[1], model={"id": "recnet-kitti-v1", "sha256": "0" * 64}), 422, "unknown model"),
        (_crafted(frames[1], latent=dict(lat, data=b"\x00" * 40)), 422, "corrupt latent"),
        (frames[1] + b"\x00" * (60 << 10), 413, "exceeds the limit"),
        (_garbage_payload(frames[1]), 422, "payload does not decode"),
        (_crafted(frames[1], meta={"pose": [float("nan")] * 16}), 400, "meta.pose"),
        (_crafted(frames[1], meta={"pose": [1.0, 2.0, 3.0]}), 400, "meta.pose"),
        (_crafted(frames[1], meta={"timestamp": "noon"}), 400, "meta.timestamp"),
        (_crafted(frames[1], meta=5), 400, "meta is not a map"),
    ]
    for body, status, why in cases:
        st, data = _raw(p.url, "POST", "/frames", body)
        assert st == status and why in _reason(data), (why, st, data)
    for q, why in [("k=abc", "k must be an integer"), ("k=0", "k must be between 1"), ("rolls=99", "rolls must be"),
                   ("prefilter=-1", "prefilter must be")]:
        st, data = _raw(p.url, "POST", f"/query?{q}", frames[0])
        assert st == 400 and why in _reason(data)
    st, data = _raw(p.url, "GET", "/frames/notanumber")
    assert st == 400 and "index or a SHA-256" in _reason(data)
    with Peer(p.url) as c:  # still up, nothing half-appended
        st = c.status()
        assert st["frames"] == 1 and st["rejected"] >= len(cases) and st["frames_bytes"] == before
    assert os.path.getsize(p.path) >= before
    _stop(p)
    r = CliRunner().invoke(_cli(), ["test", p.path])
    assert r.exit_code == 0 and "OK (1 frame" in r.output


@pytest.mark.parametrize("workers", [0, 1])
def test_payload_decode_check_in_and_out_of_process(peer_at, frames, workers):
    """Decoding in the server process or in a worker: an undecodable payload is a 422 and is
    not stored; a good frame is stored, and its resend is a duplicate."""
    p = peer_at(verify_workers=workers)
    with Peer(p.url) as c:
        assert c.post_frame(frames[2])["index"] == 0
        st, data = _raw(p.url, "POST", "/frames", _garbage_payload(frames[3]))
        assert st == 422 and "payload does not decode" in _reason(data)
        assert c.post_frame(frames[2])["duplicate"] is True
        assert c.status()["frames"] == 1
    from reccodec.serve import app as appmod

    assert (1 in appmod._DECODERS) == (workers == 1)


def test_a_decoder_that_dies_is_a_422_and_the_peer_stays_up(peer_at, frames, monkeypatch):
    from reccodec.serve import app as appmod

    p = peer_at(verify_workers=1)
    with Peer(p.url) as c:
        assert c.post_frame(frames[0])["index"] == 0
        monkeypatch.setattr(appmod, "_decodes", _die)  # the next upload kills its worker
        st, data = _raw(p.url, "POST", "/frames", frames[1])
        assert st == 422 and "decoder died" in _reason(data)
        monkeypatch.undo()
        assert c.post_frame(frames[1])["index"] == 1  # a fresh pool decodes the resend
        assert c.status()["frames"] == 2


def _die(data: bytes):
    os._exit(3)


def _garbage_payload(frame: bytes) -> bytes:
    """Valid CRCs and header, a payload the codec cannot decode."""
    f = container.unpack_frame(frame)[0]
    return container.pack_frame(f.header, bytes(range(256)) * 8)


def _cli():
    from reccodec.cli import main

    return main


def test_token(peer_at, frames):
    p = peer_at(token="s3cret")
    for hdrs in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret"}):
        st, data = _raw(p.url, "POST", "/frames", frames[0], hdrs)
        assert st == 401 and "token" in _reason(data)
    st, _ = _raw(p.url, "GET", "/status")
    assert st == 401
    with Peer(p.url, token="s3cret") as c:
        assert c.post_frame(frames[0])["index"] == 0 and c.status()["frames"] == 1
    st, _ = _raw(p.url, "GET", "/status", None, {"Authorization": "bearer s3cret"})  # the scheme is case-blind
    assert st == 200
    st, data = _raw(p.url, "POST", "/frames", frames[1], {"Authorization": "Bearer s3cret", "X-Rec-Hash": "zz"})
    assert st == 400 and "64 hex digits" in _reason(data)


def test_header_first_exchange(peer_at, frames):
    """Headers travel first; the peer asks for the payloads of loop-closure candidates."""
    p = peer_at(want_score=0.75)  # the paper's operating point, ĉ ≈ 3 m
    same_place = _frame(10, 0, 6, start=3)  # scan 0 again, other points: a revisit of frame 0
    elsewhere = frames[2]
    with Peer(p.url) as c:
        c.post_frame(frames[0])
        c.post_frame(frames[1])
        r = c.post_frame(same_place, header_only=True)
        assert r["index"] is None and not r["payload"] and r["payload_wanted"], r
        assert "loop closure: matches frame 0" in r["why"]
        r2 = c.post_frame(elsewhere, header_only=True)
        assert r2["index"] is None and not r2["payload_wanted"], r2.get("why")
        assert c.status()["headers_only"] == 2
        st, data = _raw(p.url, "POST", "/frames", header_part(elsewhere))
        assert st == 400 and "X-Rec-Hash" in _reason(data)
        # a header-only record is searchable: a query near `elsewhere` finds it and asks for it
        res = c.query(frames[5], k=3)
        top = res["results"][0]
        assert top["hash"] == frame_hash(elsewhere) and top["index"] is None and not top["payload"]
        assert frame_hash(elsewhere) in c.wanted()
        with pytest.raises(PeerError, match="has only its header"):
            c.frame(frame_hash(elsewhere))
        # the sender's header-only stream delivers exactly the wanted payloads
        unseen = _frame(30, 2, 1, offset=(40.0, 25.0, 0.0))  # seen from 47 m away: unlike every map frame
        stats = send_frames(c, [("a", same_place), ("b", elsewhere), ("c", unseen)], header_only=True)
        assert (stats.headers, stats.payloads, stats.duplicates) == (3, 2, 0)
        st = c.status()
        assert st["frames"] == 4 and st["headers_only"] == 1 and st["wanted"] == 0
        summ = c.summaries()["frames"]
        assert {s["hash"] for s in summ} == {frame_hash(f) for f in (frames[0], frames[1], same_place, elsewhere)}
    _stop(p)
    with MapStore(p.path) as s:  # the journal survives a restart; upgraded headers are not counted twice
        assert len(s.frames) == 4 and len(s.records) == 5 and s.by_hash[frame_hash(unseen)].index is None


def test_query_matches_local_query(peer_at, frames, tmp_path):
    p = peer_at()
    with Peer(p.url) as c:
        for f in frames:
            c.post_frame(f)
    _stop(p)
    q = tmp_path / "q.rec"
    q.write_bytes(_frame(20, 1, 5, rot_deg=30.0))
    cli = _cli()
    local = CliRunner().invoke(cli, ["query", str(q), "--db", p.path, "--json", "-k", "4"])
    assert local.exit_code == 0, local.output
    p2 = peer_at()
    remote = CliRunner().invoke(cli, ["query", str(q), "--peer", p2.url, "--json", "-k", "4"])
    assert remote.exit_code == 0, remote.output
    a = json.loads(local.stdout)["results"]
    b = json.loads(remote.stdout)["results"]
    assert len(a) == len(b) == 4
    assert [(x["frame"], x["score"], x["yaw_deg"]) for x in a] == [(x["index"], x["score"], x["yaw_deg"]) for x in b]
    assert all(x["name"] == f"scan{x['index']:03d}.bin" and x["payload"] for x in b)
    assert b[0]["pose"][3] == 10.0 * b[0]["index"]
    # a query by header alone uses the stored latent only (one roll)
    with Peer(p2.url) as c:
        res = c.query(header_part(q.read_bytes()), k=2)
    assert res["settings"]["query"] == "header" and res["settings"]["rolls"] == 1 and len(res["results"]) == 2
    table = CliRunner().invoke(cli, ["query", str(q), "--peer", p2.url, "-k", "2"])
    assert table.exit_code == 0 and f"frame {b[0]['index']} (scan" in table.stdout
    # a point file is encoded on the client (range + latent) and sent whole
    pts = CliRunner().invoke(cli, ["query", str(KITTI_SCANS[1]), "--peer", p2.url, "--json", "-k", "6"])
    assert pts.exit_code == 0, pts.output
    got = json.loads(pts.stdout)
    assert got["settings"]["rolls"] == 8 and sorted(r["index"] for r in got["results"]) == list(range(6))
    # a 16-ring scan carries no latent: refused clearly, not forced into the model's grid
    el = np.radians(np.linspace(-15, 15, 16))[:, None]
    az = np.radians(np.arange(1800) * 0.2)[None, :]
    r = 8.0 + 4.0 * np.abs(np.sin(3 * az)) + 0 * el
    ring16 = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el) + 0 * az,
                       np.zeros_like(r)], -1).reshape(-1, 4).astype(np.float32)
    v = tmp_path / "vlp.bin"
    ring16.tofile(v)
    res = CliRunner().invoke(cli, ["query", str(v), "--peer", p2.url])
    assert res.exit_code == 1 and "carries no" in res.stderr and "--db" in res.stderr


def test_store_recovers_torn_tails(tmp_path, frames):
    path = str(tmp_path / "map.rec")
    with MapStore(path) as s:
        for f in frames[:3]:
            s.add(_upload(f))
        s.add(_upload(frames[3], header_only=True))
    size = os.path.getsize(path)
    with open(path, "ab") as f:  # a frame torn by a crash, after the index
        f.write(frames[4][: len(frames[4]) // 2])
    with open(path + ".headers", "ab") as f:
        f.write(header_part(frames[5])[:100])
    with MapStore(path) as s:
        assert len(s.frames) == 3 and s.recovered["dropped_bytes"] > 0 and s.recovered["headers"] == 1
        assert s.add(_upload(frames[4]))["index"] == 3
    with RecFile.open(path) as rf:
        assert rf.indexed and len(rf) == 4
    assert os.path.getsize(path) > size
    # a damaged frame in the middle of an indexed archive is not silently cut off
    data = bytearray(open(path, "rb").read())
    data[len(frames[0]) + 40] ^= 0xFF
    open(path, "wb").write(bytes(data))
    with pytest.raises(Exception, match="is damaged"):
        MapStore(path).open()
    other = tmp_path / "notes.txt"
    other.write_bytes(b"hi\n")
    with pytest.raises(Exception, match="not a .rec archive"):
        MapStore(str(other)).open()
    assert other.read_bytes() == b"hi\n"


def _upload(frame: bytes, header_only: bool = False):
    from reccodec.serve.frames import parse_upload

    if header_only:
        return parse_upload(header_part(frame), frame_hash(frame))
    return parse_upload(frame)


def _start_serve(db: str, port: int = 0, *extra: str) -> tuple[subprocess.Popen, int, list[str]]:
    proc = subprocess.Popen([sys.executable, "-m", "reccodec", "serve", "--db", db, "--port", str(port), *extra],
                            stderr=subprocess.PIPE, text=True)
    lines = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("listening on http://"):
            threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep the pipe drained
            return proc, int(line.strip().rsplit(":", 1)[1]), lines
    proc.kill()
    raise AssertionError("serve did not start: " + "".join(lines))


def test_kill9_mid_stream_then_restart(tmp_path, frames):
    """Every acknowledged frame survives kill -9; the client's resend loses and duplicates nothing."""
    db = str(tmp_path / "map.rec")
    stream = [(f"f{i}", _renumber(frames[i % len(frames)], i)) for i in range(40)]
    proc, port, _ = _start_serve(db)
    acked: list[str] = []
    result = {}

    def sender():
        with Peer(f"http://127.0.0.1:{port}", retry_s=60) as c:
            result["stats"] = send_frames(c, stream, on_reply=lambda label, r: acked.append(r["hash"]))

    t = threading.Thread(target=sender)
    t.start()
    while len(acked) < 12 and t.is_alive():
        time.sleep(0.005)
    workers = _children(proc.pid)
    assert workers  # the payload decoders
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before_kill = list(acked)
    deadline = time.time() + 5
    while any(os.path.exists(f"/proc/{w}") and _alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.05)
    assert not any(os.path.exists(f"/proc/{w}") and _alive(w) for w in workers)  # they do not outlive the server
    time.sleep(0.3)  # the sender is retrying now
    with MapStore(db) as s:  # what the killed peer left: every acknowledged frame, whole
        kept = set(s.by_hash)
        assert set(before_kill) <= kept
    r = CliRunner().invoke(_cli(), ["test", db])
    assert r.exit_code == 0, r.output
    proc, port2, _ = _start_serve(db, port)
    try:
        t.join(timeout=120)
        assert not t.is_alive()
        st = result["stats"]
        assert st.retries >= 1 and not st.failed
        with Peer(f"http://127.0.0.1:{port}") as c:
            status = c.status()
            hashes = [x["hash"] for x in c.summaries(limit=1000)["frames"]]
        want = [frame_hash(d) for _, d in stream]
        assert status["frames"] == len(want) and sorted(hashes) == sorted(want)  # nothing lost, nothing twice
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    r = CliRunner().invoke(_cli(), ["test", db])
    assert r.exit_code == 0 and f"OK ({len(stream)} frames" in r.output
    with RecFile.open(db) as rf:
        assert rf.indexed and len(rf) == len(stream)


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, ValueError, IndexError):
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _renumber(frame: bytes, i: int) -> bytes:
    f = container.unpack_frame(frame)[0]
    return container.pack_frame(dict(f.header, meta=dict(f.header["meta"], frame=i)), f.payload)


def test_serve_cli_warns_beyond_localhost_and_send_cli(tmp_path, frames):
    proc, port, lines = _start_serve(str(tmp_path / "w.rec"), 0, "--host", "0.0.0.0")
    try:
        assert any("without --token" in ln for ln in lines)
        files = []
        for i, f in enumerate(frames[:2]):
            files.append(str(tmp_path / f"s{i}.rec"))
            open(files[-1], "wb").write(f)
        r = CliRunner().invoke(_cli(), ["send", *files, "--to", f"http://127.0.0.1:{port}"])
        assert r.exit_code == 0 and "2 new, 0 already there" in r.output
        r = CliRunner().invoke(_cli(), ["send", *files, "--to", f"http://127.0.0.1:{port}", "--header-only"])
        assert r.exit_code == 0 and "0 new, 2 already there" in r.output
        r = CliRunner().invoke(_cli(), ["send", *files, "--to", f"http://127.0.0.1:{port}", "--name", "rover-7"])
        assert r.exit_code == 0
        import json
        import urllib.request

        robots = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/robots", timeout=10).read())
        assert "rover-7" in json.dumps(robots)
        r = CliRunner().invoke(_cli(), ["send", *files, "--to", f"http://127.0.0.1:{port}", "--name", "a\tb"])
        assert r.exit_code == 1 and "--name must be" in r.output and "Traceback" not in r.output
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    r = CliRunner().invoke(_cli(), ["send", files[0], "--to", f"http://127.0.0.1:{port}", "--retry-for", "0.2"])
    assert r.exit_code == 1 and "cannot reach the peer" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(_cli(), ["send", str(KITTI_SCANS[0]), "--to", f"http://127.0.0.1:{port}"])
    assert r.exit_code == 1 and "not a .rec file" in r.output


def test_failed_write_appends_nothing(peer_at, frames, monkeypatch):
    """A write that fails (disk full) is answered 503 and leaves no partial frame behind."""
    p = peer_at()
    with Peer(p.url, retry_s=0) as c:
        c.post_frame(frames[0])
        real = os.fdatasync

        def full(fd):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(os, "fdatasync", full)
        st, data = _raw(p.url, "POST", "/frames", frames[1])
        assert st == 503 and "No space left on device" in _reason(data)
        monkeypatch.setattr(os, "fdatasync", real)
        assert c.post_frame(frames[2])["index"] == 1 and c.status()["frames"] == 2
    _stop(p)
    with RecFile.open(p.path) as rf:
        assert len(rf) == 2 and rf.read_frame(1).payload == container.unpack_frame(frames[2])[0].payload


def test_send_streams_a_bag(peer_at, tmp_path):
    """`send drive.mcap`: every PointCloud2 message goes to the peer as one frame, stamps kept."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bagdata import lidar_points, make_msg, write_bag

    from reccodec.formats.bag import PC2_TYPE

    t0 = 1_700_000_000_123_456_789
    msgs = [(t0 + i * 100_000_000 + 7, make_msg(lidar_points(300, i, rings=16), stamp=t0 + i * 100_000_000 + i),
             PC2_TYPE) for i in range(4)]
    bag = write_bag(tmp_path / "drive.mcap", {"/points": msgs})
    p = peer_at()
    r = CliRunner().invoke(_cli(), ["send", str(bag), "--to", p.url, "--codec", "range"])
    assert r.exit_code == 0, r.output
    assert "4 new, 0 already there" in r.output
    r = CliRunner().invoke(_cli(), ["send", str(bag), "--to", p.url, "--codec", "range"])
    assert r.exit_code == 0 and "0 new, 4 already there" in r.output  # re-encoding is deterministic
    st = json.loads(_raw(p.url, "GET", "/status")[1])
    assert st["frames"] == 4
    stamps = []
    for i in range(4):
        status, data = _raw(p.url, "GET", f"/frames/{i}")
        assert status == 200
        stamps.append(container.unpack_frame(data)[0].header["meta"]["stamp_ns"])
    stamps.sort()
    assert stamps == [t0 + i * 100_000_000 + i for i in range(4)]
    r = CliRunner().invoke(_cli(), ["send", str(bag), "--to", p.url, "--topic", "/nope"])
    assert r.exit_code == 1 and "Traceback" not in r.output and "/nope" in r.output


def test_the_map_holds_no_objects_per_frame(tmp_path, frames):
    """Records are columns, names and poses stay on disk, descriptors in scratch files: the
    store's allocations grow by ~0.2 KiB per frame, growth slack included (~1.6 KiB as objects)."""
    import tracemalloc

    from reccodec.serve.frames import parse_upload

    base = container.unpack_frame(frames[0])[0]
    ups = [parse_upload(container.pack_frame(dict(base.header, meta=dict(base.header["meta"], frame=i)), base.payload))
           for i in range(700)]
    with MapStore(str(tmp_path / "big.rec")) as s:
        for up in ups[:200]:
            s.add(up)
        s.flush()
        tracemalloc.start()
        try:
            m0 = tracemalloc.get_traced_memory()[0]
            for up in ups[200:]:
                s.add(up)
            s.flush()
            grown = (tracemalloc.get_traced_memory()[0] - m0) / 500
        finally:
            tracemalloc.stop()
        assert grown < 300, f"{grown:.0f} bytes per frame"
        assert len(s.frames) == 700 and s.frames[650].name == "scan000.bin" and s.frames[650].pose is not None
        hit = s.by_hash[ups[640].hash]
        assert hit.index == 640 and s.frames[640].hash == ups[640].hash and ups[3].hash in s.by_hash
    with RecFile.open(str(tmp_path / "big.rec")) as rf:  # the index written from the scratch file
        assert rf.indexed and len(rf) == 700 and rf.entries[640]["sha256"] == ups[640].hash


def test_send_skips_a_corrupt_frame_and_sends_the_rest(peer_at, frames, tmp_path):
    from reccodec.container import ArchiveWriter

    arc = tmp_path / "a.rec"
    with open(arc, "wb") as fh:
        w = ArchiveWriter(fh)
        for f in frames[:3]:
            fr = container.unpack_frame(f, 0)[0]
            w.add(fr.header, fr.payload)
        w.close()
    with RecFile.open(str(arc)) as rf:
        start = rf.entries[1]["offset"]
        off = start + rf.entries[1]["length"] - 10
    raw = bytearray(arc.read_bytes())
    raw[off] ^= 0xFF  # inside frame 1's payload
    arc.write_bytes(bytes(raw))
    single = tmp_path / "s.rec"
    single.write_bytes(frames[4])
    p = peer_at()
    with Peer(p.url) as c:
        st = send_frames(c, [str(arc), str(single)])
        assert st.frames == 4 and st.new == 3 and len(st.failed) == 1
        label, why = st.failed[0]
        assert label == f"{arc}#1" and "checksum" in why and f"at byte {start}" in why
        assert c.status()["frames"] == 3


def test_header_only_send_of_recnet_frames_sends_them_whole(peer_at, kitti_path):
    a = np.fromfile(kitti_path, np.float32).reshape(-1, 4)
    data = api.compress(a[:, :3], codec="recnet")  # its latent is the payload
    p = peer_at()
    with Peer(p.url) as c:
        st = send_frames(c, [("k", data)], header_only=True)
        assert not st.failed and st.new == 1
        assert c.status()["frames"] == 1


@pytest.mark.parametrize("score", ["nan", "-1", "5"])
def test_serve_refuses_a_want_score_outside_0_1(tmp_path, score):
    res = CliRunner().invoke(_cli(), ["serve", "--db", str(tmp_path / "m.rec"), "--want-score", score])
    assert res.exit_code == 2 and "--want-score" in res.output and not (tmp_path / "m.rec").exists()

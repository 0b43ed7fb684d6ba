"""Talking to a peer (docs/PROTOCOL.md): send frames with retry, query, status.

Plain ``http.client`` on one keep-alive connection. A lost connection (the peer restarting,
a dropped link) is retried with backoff for up to ``retry_s`` seconds; resending is safe
because the peer deduplicates frames by content hash.
"""

from __future__ import annotations

import http.client
import json
import os
import time
from dataclasses import dataclass, field
from typing import Iterator
from urllib.parse import urlencode, urlsplit

from .. import container
from ..errors import RecError, one_line
from .frames import content_hash, split_frame

__all__ = ["Peer", "PeerError", "iter_rec_frames", "frame_at", "header_part", "frame_hash", "SendStats", "send_frames"]

HASH_HEADER = "X-Rec-Hash"


class PeerError(RecError):
    """The peer refused a request (``status`` is its HTTP status) or could not be reached."""

    def __init__(self, msg: str, status: int | None = None):
        super().__init__(msg)
        self.status = status


def header_part(frame: bytes) -> bytes:
    """A frame's header-only form: the bytes before its payload."""
    return bytes(frame[: split_frame(frame)[3]])


def frame_hash(frame: bytes) -> str:
    header, raw, _, poff, plen = split_frame(frame)
    return content_hash(raw, frame[poff : poff + plen])


class Peer:
    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0, retry_s: float = 60.0,
                 name: str | None = None):
        if name is not None and not (0 < len(name) <= 64 and name.isprintable()):
            raise RecError(f"--name must be 1..64 printable characters, got {name!r}")
        u = urlsplit(url if "://" in url else "http://" + url)
        if u.scheme != "http" or not u.hostname:
            raise RecError(f"{url}: give the peer as http://HOST:PORT")
        self.url = f"http://{u.hostname}:{u.port or 7433}"
        self.host, self.port = u.hostname, u.port or 7433
        self.token, self.timeout, self.retry_s, self.name = token, timeout, retry_s, name
        self._conn: http.client.HTTPConnection | None = None
        self.retries = 0

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> "Peer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, method: str, path: str, body: bytes | None = None, headers: dict | None = None,
                retry: bool = True) -> tuple[int, dict, bytes]:
        """(status, headers, body); connection failures are retried (the request is idempotent)."""
        hdrs = {"Content-Type": "application/x-rec"} if body is not None else {}
        if self.token:
            hdrs["Authorization"] = f"Bearer {self.token}"
        if self.name:
            hdrs["X-Rec-Sender"] = self.name  # the robot the peer's page lists
        hdrs.update(headers or {})
        deadline = time.monotonic() + (self.retry_s if retry else 0)
        delay = 0.05
        while True:
            try:
                if self._conn is None:
                    self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
                self._conn.request(method, path, body=body, headers=hdrs)
                resp = self._conn.getresponse()
                data = resp.read()
                if resp.status in (502, 503, 504):
                    raise ConnectionError(f"HTTP {resp.status}")
                return resp.status, {k.lower(): v for k, v in resp.getheaders()}, data
            except (OSError, http.client.HTTPException) as exc:
                self.close()
                if time.monotonic() + delay > deadline:
                    why = exc.strerror if isinstance(exc, OSError) and exc.strerror else (str(exc) or type(exc).__name__)
                    raise PeerError(f"{self.url}: cannot reach the peer ({why})") from None
                self.retries += 1
                time.sleep(delay)
                delay = min(delay * 2, 1.0)

    def _json(self, method, path, body=None, headers=None, ok=(200, 201)) -> dict:
        status, _, data = self.request(method, path, body, headers)
        try:
            doc = json.loads(data) if data else {}
        except ValueError:
            doc = {}
        if status not in ok:
            raise PeerError(f"{self.url}{path.split('?')[0]}: HTTP {status}: {doc.get('error', data[:200])}", status)
        return doc

    def post_frame(self, frame: bytes, header_only: bool = False, hash_: str | None = None) -> dict:
        """Send a whole frame, or only its header (the reply says whether the payload is wanted)."""
        if header_only:
            return self._json("POST", "/frames", header_part(frame), {HASH_HEADER: hash_ or frame_hash(frame)})
        return self._json("POST", "/frames", frame)

    def query(self, frame: bytes, k: int = 5, rolls: int | None = None, prefilter: int | None = None) -> dict:
        params = {"k": k}
        if rolls is not None:
            params["rolls"] = rolls
        if prefilter is not None:
            params["prefilter"] = prefilter
        return self._json("POST", "/query?" + urlencode(params), frame)

    def status(self) -> dict:
        return self._json("GET", "/status")

    def wanted(self) -> list[str]:
        return list(self._json("GET", "/wanted").get("wanted", []))

    def frame(self, ref) -> bytes:
        status, _, data = self.request("GET", f"/frames/{ref}")
        if status != 200:
            try:
                why = json.loads(data).get("error")
            except ValueError:
                why = data[:200]
            raise PeerError(f"{self.url}/frames/{ref}: HTTP {status}: {why}", status)
        return data

    def summaries(self, since: int = 0, limit: int = 1000) -> dict:
        return self._json("GET", f"/frames?since={since}&limit={limit}&json=1")


def _raw_frames(path: str, which=None, bad=None) -> Iterator[tuple[int, bool, bytes]]:
    """(index, archive?, verified bytes as stored) of the frames of a `.rec` (all, or ``which``).
    A frame that fails its checks raises, or goes to ``bad(index, archive?, message)``."""
    from ..container import RecFile, open_binary

    with RecFile.open(path, recover=True) as rf, open_binary(path) as f:
        n = len(rf)
        for i in range(n) if which is None else which:
            if not 0 <= i < n:
                raise RecError(f"{path}: no frame {i} (the file has {n})")
            e = rf.entries[i]
            f.seek(e["offset"])
            data = f.read(e["length"])
            try:
                container.unpack_frame(data, 0)  # verify before sending
            except RecError as exc:
                msg = one_line(exc).replace(" at byte 0", f" at byte {e['offset']}")
                if bad is None:
                    raise type(exc)(f"{path}: frame {i}: {msg}") from None
                bad(i, rf.archive, msg)
                continue
            yield i, rf.archive, data


def _label(path: str, i: int, archive: bool) -> str:
    return f"{path}#{i}" if archive else path


def iter_rec_frames(path: str, bad=None) -> Iterator[tuple[str, bytes]]:
    """(label, frame bytes) of every frame of a `.rec` file or archive, as stored; frames that
    fail their checks raise, or go to ``bad(label, message)``."""
    for i, archive, data in _raw_frames(path, bad=None if bad is None else lambda i, a, m: bad(_label(path, i, a), m)):
        yield _label(path, i, archive), data


@dataclass
class SendStats:
    frames: int = 0
    new: int = 0
    duplicates: int = 0
    headers: int = 0
    payloads: int = 0
    failed: list = field(default_factory=list)  # (label, message)
    retries: int = 0
    seconds: float = 0.0


def send_frames(peer: Peer, sources, header_only: bool = False, on_reply=None, window: int = 4) -> SendStats:
    """Send every frame of ``sources`` (`.rec` files/archives, or (label, bytes) pairs), in order.

    Up to ``window`` requests are in flight (one connection each), so a link's round trip
    and the peer's fsync overlap; replies are reported in input order. With ``header_only``
    only headers go first; a payload follows when the reply asks for it, and once more for
    every frame the peer lists under ``/wanted`` at the end.
    """
    import threading
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    st = SendStats()
    t0 = time.perf_counter()
    held: dict[str, tuple[str, object, int]] = {}  # hash -> (label, file or bytes, frame number)
    local = threading.local()
    conns: list[Peer] = []
    lock = threading.Lock()

    def conn() -> Peer:
        c = getattr(local, "peer", None)
        if c is None:
            c = local.peer = Peer(peer.url, peer.token, peer.timeout, peer.retry_s, peer.name)
            with lock:
                conns.append(c)
        return c

    def one(data: bytes):
        c = conn()
        try:
            if not header_only or _latent_in_payload(data):  # a recnet frame's header has no latent of its own
                return "whole", c.post_frame(data), None
            h = frame_hash(data)
            r = c.post_frame(data, header_only=True, hash_=h)
            if not r.get("payload") and r.get("payload_wanted"):
                return "header", r, c.post_frame(data)
            return "header", r, None
        except PeerError as exc:
            if exc.status is None:
                raise
            return "failed", str(exc).split(": HTTP ", 1)[-1], None

    def skip(label, msg):  # a frame that fails its checks here: reported, the others still go
        st.frames += 1
        st.failed.append((label, msg))

    def frames():
        for src in sources:
            if isinstance(src, (str, os.PathLike)):
                path = os.fspath(src)
                try:
                    for i, archive, data in _raw_frames(path, bad=lambda i, a, m: skip(_label(path, i, a), m)):
                        yield _label(path, i, archive), data, path, i
                except RecError as exc:
                    msg = one_line(exc)
                    skip(path, msg[len(path) + 2:] if msg.startswith(path + ": ") else msg)
            else:
                yield src[0], src[1], None, -1

    def whole(label, r):
        if r.get("duplicate"):
            st.duplicates += 1
        else:
            st.new += 1
        if on_reply:
            on_reply(label, r)

    def collect(item):
        (label, data, path, i), fut = item
        kind, r, r2 = fut.result()
        if kind == "failed":
            st.failed.append((label, r))
        elif kind == "whole":
            whole(label, r)
        else:
            st.headers += 1
            if on_reply:
                on_reply(label, r)
            if r.get("payload"):
                st.duplicates += 1
            elif r2 is not None:
                whole(label, r2)
                st.payloads += 1
            else:
                held[frame_hash(data)] = (label, data if path is None else path, i)

    pending: deque = deque()
    with ThreadPoolExecutor(max(1, int(window)), thread_name_prefix="rec-send") as ex:
        try:
            for item in frames():
                st.frames += 1
                pending.append((item, ex.submit(one, item[1])))
                while len(pending) >= max(1, int(window)):
                    collect(pending.popleft())
            while pending:
                collect(pending.popleft())
        finally:
            for _, fut in pending:
                fut.cancel()
            for c in conns:
                c.close()
    if header_only and held:
        for h in peer.wanted():
            if h not in held:
                continue
            label, where, i = held[h]
            data = where if isinstance(where, bytes) else frame_at(where, i)
            try:
                whole(label, peer.post_frame(data))
                st.payloads += 1
            except PeerError as exc:
                if exc.status is None:
                    raise
                st.failed.append((label, str(exc).split(": HTTP ", 1)[-1]))
    st.retries = peer.retries + sum(c.retries for c in conns)
    st.seconds = time.perf_counter() - t0
    return st


def _latent_in_payload(frame: bytes) -> bool:
    lat = split_frame(frame)[0].get("latent")
    return isinstance(lat, dict) and bool(lat.get("in_payload"))


def frame_at(path: str, i: int) -> bytes:
    """Frame i of a `.rec` file or archive, verified, as stored."""
    return next(_raw_frames(path, [i]))[2]

"""The peer's page (``GET /``) and what it shows: who uploads, and per-record map columns.

The page is static HTML and vanilla JavaScript shipped in ``static/`` (no build step, no
CDN), served with a Content-Security-Policy that allows its own inline script and style by
hash and fetches from this peer only.
"""

from __future__ import annotations

import base64
import collections
import hashlib
import math
import time
from array import array

from aiohttp import web

from .store import MapStore, header_meta

__all__ = ["SENDER_HEADER", "Sender", "PageState", "sender_name", "html_page", "unauthorized_page", "static_text",
           "page_source"]

SENDER_HEADER = "X-Rec-Sender"
MAX_SENDERS = 256  # senders tracked by name; later ones count as "other"
RECENT = 20  # uploads listed by GET /robots


class Sender:
    __slots__ = ("name", "address", "first", "last", "uploads", "frames", "headers", "duplicates", "refused",
                 "bytes", "last_index")

    def __init__(self, name: str, address: str | None, now: float):
        self.name, self.address, self.first, self.last = name, address, now, now
        self.uploads = self.frames = self.headers = self.duplicates = self.refused = self.bytes = 0
        self.last_index = None

    def row(self) -> dict:
        return {"name": self.name, "address": self.address, "first_contact": round(self.first, 3),
                "last_contact": round(self.last, 3), "uploads": self.uploads, "frames": self.frames,
                "headers_only": self.headers, "duplicates": self.duplicates, "refused": self.refused,
                "bytes": self.bytes, "last_index": self.last_index}


def sender_name(request: web.Request) -> str:
    """The ``X-Rec-Sender`` request header (printable, at most 64 characters), else the client's address."""
    raw = request.headers.get(SENDER_HEADER, "").strip()
    if raw and len(raw) <= 64 and raw.isprintable():
        return raw
    return request.remote or "unknown"


class PageState:
    """Who uploads (kept in memory since the server started) and the map's per-record summary
    columns for ``GET /map`` (pose x/y, timestamp, codec, sender: ~19 bytes a record, filled from
    the upload's parsed header, or once from the stored header for records older than the server)."""

    def __init__(self):
        self.senders: list[Sender] = []
        self.by_name: dict[str, int] = {}
        self.recent: collections.deque = collections.deque(maxlen=RECENT)
        self.pending: dict[str, int] = {}  # content hash → sender, while the upload is being committed
        self.codecs: list[str] = []
        self.x, self.y, self.t = array("f"), array("f"), array("d")
        self.codec, self.sender, self.filled = bytearray(), array("h"), bytearray()

    # senders
    def contact(self, request: web.Request) -> int:
        name, now = sender_name(request), time.time()
        sid = self.by_name.get(name)
        if sid is None:
            if len(self.senders) >= MAX_SENDERS:
                name = "other"
                sid = self.by_name.get(name)
            if sid is None:
                sid = len(self.senders)
                self.senders.append(Sender(name, request.remote, now))
                self.by_name[name] = sid
        s = self.senders[sid]
        s.last, s.uploads = now, s.uploads + 1
        if name != "other":
            s.address = request.remote
        return sid

    def refused(self, sid: int, exc: BaseException) -> None:
        self.senders[sid].refused += 1
        status = getattr(exc, "status", None)
        self.recent.append({"time": round(time.time(), 3), "sender": self.senders[sid].name, "outcome": "refused",
                            "status": status if isinstance(status, int) else None, "index": None, "hash": None})

    def stored(self, store: MapStore, sid: int, up, reply: dict, nbytes: int) -> None:
        s = self.senders[sid]
        if reply["duplicate"]:
            s.duplicates += 1
            outcome = "duplicate"
        elif reply["payload"]:
            s.frames += 1
            outcome = "frame"
        else:
            s.headers += 1
            outcome = "header"
        s.bytes += nbytes
        if reply["index"] is not None:
            s.last_index = reply["index"]
        rec = store.by_hash.get(up.hash)
        if rec is not None:
            self.grow(len(store.records))
            if not self.filled[rec.rid]:
                self.fill(rec.rid, header_meta(up.header))
            if self.sender[rec.rid] < 0:
                self.sender[rec.rid] = sid
        self.recent.append({"time": round(time.time(), 3), "sender": s.name, "outcome": outcome, "status": None,
                            "index": reply["index"], "hash": up.hash})

    # per-record columns
    def grow(self, n: int) -> None:
        k = n - len(self.filled)
        if k > 0:
            nan = array("f", [math.nan]) * k
            self.x.extend(nan)
            self.y.extend(nan)
            self.t.extend(array("d", [math.nan]) * k)
            self.codec.extend(b"\xff" * k)
            self.sender.extend(array("h", [-1]) * k)
            self.filled.extend(bytes(k))

    def fill(self, rid: int, meta: tuple) -> None:
        _, pose, ts, codec = meta
        if pose is not None:
            self.x[rid], self.y[rid] = float(pose[0, 3]), float(pose[1, 3])
        if ts is not None:
            self.t[rid] = ts
        if codec not in self.codecs and len(self.codecs) < 255:
            self.codecs.append(codec)
        self.codec[rid] = self.codecs.index(codec) if codec in self.codecs else 255
        self.filled[rid] = 1

    def row(self, store: MapStore, rid: int) -> dict:
        sid = self.sender[rid]
        rec = store.records[rid]
        if sid < 0 and self.pending:
            sid = self.pending.get(rec.hash, -1)
        x, y, t, c = self.x[rid], self.y[rid], self.t[rid], self.codec[rid]
        return {"record": rid, "index": rec.index, "sender": self.senders[sid].name if sid >= 0 else None,
                "x": None if math.isnan(x) else round(x, 3), "y": None if math.isnan(y) else round(y, 3),
                "timestamp": None if math.isnan(t) else t, "codec": self.codecs[c] if c < len(self.codecs) else None}


def static_text(name: str) -> str:
    from importlib.resources import files

    return files(__package__).joinpath("static", name).read_text(encoding="utf-8")


def _csp_hash(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode()).digest()).decode() + "'"


_PAGES: dict[str, tuple[str, str]] = {}


def page_source(name: str) -> tuple[str, str]:
    """(HTML, Content-Security-Policy) of a static page; its inline script and style are
    allowed by hash, and it may fetch from this peer only."""
    got = _PAGES.get(name)
    if got is None:
        import re

        html = static_text(name)
        if "/*APP_JS*/" in html:
            html = html.replace("/*APP_JS*/", static_text("app.js"))
        scripts = [_csp_hash(m) for m in re.findall(r"<script>(.*?)</script>", html, re.S)]
        styles = [_csp_hash(m) for m in re.findall(r"<style>(.*?)</style>", html, re.S)]
        csp = (f"default-src 'none'; script-src {' '.join(scripts) or chr(39) + 'none' + chr(39)}; "
               f"style-src {' '.join(styles) or chr(39) + 'none' + chr(39)}; connect-src 'self'; img-src 'self' data:; "
               "base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
        got = _PAGES[name] = (html, csp)
    return got


def html_page(name: str, status: int = 200, **fields: str) -> web.Response:
    html, csp = page_source(name)
    for k, v in fields.items():
        html = html.replace("{{" + k + "}}", v)
    return web.Response(text=html, status=status, content_type="text/html", charset="utf-8",
                        headers={"Content-Security-Policy": csp, "Cache-Control": "no-store",
                                 "Referrer-Policy": "no-referrer", "X-Content-Type-Options": "nosniff"})


def unauthorized_page() -> web.Response:
    return html_page("locked.html", status=401)

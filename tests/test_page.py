"""The peer's page (GET /) in a real browser: Debian's Chromium, headless, against an
in-process peer on 127.0.0.1 with a token.

The screenshot is kept: in the test's tmp dir, in $RECCODEC_TEST_ARTIFACTS when set, and as
docs/peer_page.png when RECCODEC_UPDATE_SCREENSHOT=1.
"""

from __future__ import annotations

import asyncio
import http.client
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest

from reccodec import api
from reccodec.serve.app import SENDER_HEADER, PeerConfig, ThreadedPeer

from conftest import KITTI_SCANS, ROOT

TOKEN = "page-s3cret"
WINDOW = (1200, 900)
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         f"--window-size={WINDOW[0]},{WINDOW[1]}"]


def _chromium() -> str:
    for cand in (os.environ.get("RECCODEC_CHROMIUM"), shutil.which("chromium"), "/usr/bin/chromium"):
        if cand and os.path.isfile(cand) and os.access(cand, os.X_OK):
            return cand
    pytest.fail("chromium not found: .ci/run installs it (apt-get install chromium)", pytrace=False)


def _browse(url: str, *mode: str, budget_ms: int = 5000) -> subprocess.CompletedProcess:
    """One headless Chromium run on ``url`` with a fresh profile (``--dump-dom`` or ``--screenshot=…``)."""
    exe = _chromium()
    with tempfile.TemporaryDirectory(prefix="reccodec-chromium-", ignore_cleanup_errors=True) as profile:
        r = subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", f"--virtual-time-budget={budget_ms}", *mode, url],
                           capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"chromium exited with {r.returncode}: {r.stderr[-2000:]}"
    return r


class _Dom(HTMLParser):
    """Text and attributes of the elements with an id, from a --dump-dom."""

    def __init__(self, html: str):
        super().__init__()
        self.text: dict[str, str] = {}
        self.attrs: dict[str, dict] = {}
        self._open: list[tuple[str, str | None]] = []
        self.feed(html)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag in ("br", "img", "input", "meta", "link", "hr", "col", "source"):
            if a.get("id"):
                self.attrs[a["id"]] = a
            return
        self._open.append((tag, a.get("id")))
        if a.get("id"):
            self.attrs[a["id"]] = a
            self.text[a["id"]] = ""

    def handle_endtag(self, tag):
        while self._open:
            t, _ = self._open.pop()
            if t == tag:
                break

    def handle_data(self, data):
        for _, i in self._open:
            if i is not None:
                self.text[i] += data


def _rows(html: str, table: str) -> list[list[str]]:
    """The cells' text of a table's body rows, from a --dump-dom."""
    body = re.search(rf'<table id="{table}">.*?<tbody>(.*?)</tbody>', html, re.S).group(1)
    return [[re.sub(r"<[^>]+>", "", c).strip() for c in re.findall(r"<td[^>]*>(.*?)</td>", tr, re.S)]
            for tr in re.findall(r"<tr[^>]*>(.*?)</tr>", body, re.S)]


def _frame(i: int, scan: int, x: float, y: float, step: int, start: int) -> bytes:
    pts = np.fromfile(KITTI_SCANS[scan], dtype=np.float32).reshape(-1, 4)[start::step, :3]
    pose = np.eye(4)
    pose[0, 3], pose[1, 3] = x, y
    return api.compress(pts, codec="range", sensor="kitti-hdl64", source={"name": f"scan{i:03d}.bin"},
                        meta={"frame": i, "pose": pose.ravel().tolist(), "timestamp": 0.1 * i})


@pytest.fixture(scope="module")
def drives() -> dict[str, list[bytes]]:
    """Two robots' frames with poses: robot-a passes three places going north-east, robot-b
    comes back past the same three (other points of the same scans, about a metre off)."""
    a = [_frame(i, i, 12.0 * i, 3.0 * i * i / 2 + 1.5 * i, 4, 0) for i in range(3)]
    b = [_frame(3 + i, 2 - i, x, y, 5, 2) for i, (x, y) in enumerate([(24.8, 10.1), (12.9, 4.2), (0.7, 1.1)])]
    return {"robot-a": a, "robot-b": b}


@pytest.fixture
def peer(tmp_path):
    with ThreadedPeer(str(tmp_path / "map.rec"), PeerConfig(token=TOKEN)) as p:
        yield p


def _req(url, method, path, body=None, headers=None, token: str | None = TOKEN):
    u = urlsplit(url)
    c = http.client.HTTPConnection(u.hostname, u.port, timeout=30)
    h = dict(headers or {})
    if token is not None:
        h["Authorization"] = f"Bearer {token}"
    c.request(method, path, body=body, headers=h)
    r = c.getresponse()
    data = r.read()
    c.close()
    return r.status, dict(r.getheaders()), data


def _upload(url: str, sender: str, frames: list[bytes]) -> None:
    for f in frames:
        st, _, data = _req(url, "POST", "/frames", f, {SENDER_HEADER: sender, "Content-Type": "application/x-rec"})
        assert st == 201, data


def _status(url: str) -> dict:
    st, _, data = _req(url, "GET", "/status")
    assert st == 200
    return json.loads(data)


def _artefact(png: bytes, tmp_path: Path) -> None:
    (tmp_path / "peer_page.png").write_bytes(png)
    out = os.environ.get("RECCODEC_TEST_ARTIFACTS")
    if out:
        os.makedirs(out, exist_ok=True)
        Path(out, "peer_page.png").write_bytes(png)
    if os.environ.get("RECCODEC_UPDATE_SCREENSHOT") == "1":
        (ROOT / "docs" / "peer_page.png").write_bytes(png)


def test_the_page_shows_the_map_and_follows_uploads(peer, drives, tmp_path):
    from PIL import Image

    t0 = time.perf_counter()
    _upload(peer.url, "robot-a", drives["robot-a"])
    _upload(peer.url, "robot-b", drives["robot-b"][:1])
    n = _status(peer.url)["frames"]
    assert n == 4
    page = f"{peer.url}/?token={TOKEN}#frame=1"  # and search frame 1's matches

    dom = _Dom(_browse(page, "--dump-dom").stdout)
    assert dom.text["frames"] == f"{n} frames", dom.text.get("frames")
    assert dom.text["robots-count"] == "2 robots" and dom.text["live"].startswith("live")
    robots = dom.text["robots"]
    assert "robot-a" in robots and "robot-b" in robots
    recent = dom.text["recent"]  # each upload's line: time, sender, what was stored
    assert "robot-bframe 3" in recent and "robot-aframe 2" in recent and "robot-bframe 2" not in recent, recent
    assert int(dom.attrs["map"]["data-drawn-points"]) == n
    matches = dom.text["matches"]
    assert "scan000.bin" in matches and "scan001.bin" not in matches, matches  # frame 1 is not its own match
    assert dom.text["search-note"].startswith("3 matches of frame 1")

    _upload(peer.url, "robot-b", drives["robot-b"][1:])
    n2 = _status(peer.url)["frames"]
    assert n2 == 6
    html = _browse(page, "--dump-dom").stdout
    dom = _Dom(html)
    assert dom.text["frames"] == f"{n2} frames"
    canvas = dom.attrs["map"]
    assert int(canvas["data-drawn-points"]) == n2
    best = _rows(html, "matches")[0]
    assert best[:4] == ["1", "4", "robot-b", "scan004.bin"], best  # robot-b passed frame 1's place: a loop closure

    shot = tmp_path / "shot.png"
    _browse(page, f"--screenshot={shot}")
    png = shot.read_bytes()
    _artefact(png, tmp_path)
    img = Image.open(shot).convert("RGB")
    assert img.size == WINDOW
    x, y, w, h = (int(v) for v in canvas["data-box"].split(","))
    assert w > 300 and h > 300 and x + w <= WINDOW[0] and y + h <= WINDOW[1]
    region = np.asarray(img.crop((x, y, x + w, y + h))).astype(np.int32)
    colours = np.unique(region.reshape(-1, 3) @ np.array([1 << 16, 1 << 8, 1]))
    assert len(colours) > 50, f"the map canvas has {len(colours)} colours: blank?"
    assert region.std() > 5
    for name, rgb in (("robot-a", (0x1F, 0x77, 0xB4)), ("robot-b", (0xD6, 0x27, 0x28))):  # the trajectories
        near = (np.abs(region - np.array(rgb)).sum(axis=2) < 40).sum()
        assert near > 150, f"{near} pixels of {name}'s colour"
    print(f"browser test: {time.perf_counter() - t0:.1f} s")


async def _cdp_page(port: int, session):
    """The DevTools websocket of the browser's one page."""
    for _ in range(100):
        async with session.get(f"http://127.0.0.1:{port}/json/list") as r:
            pages = [t for t in await r.json() if t.get("type") == "page"]
        if pages:
            return await session.ws_connect(pages[0]["webSocketDebuggerUrl"], max_msg_size=0)
        await asyncio.sleep(0.1)
    raise AssertionError("chromium opened no page")


async def _evaluate(ws, expr: str, _ids=iter(range(1, 1 << 30))):
    i = next(_ids)
    await ws.send_json({"id": i, "method": "Runtime.evaluate", "params": {"expression": expr, "returnByValue": True}})
    while True:
        msg = await ws.receive_json(timeout=30)
        if msg.get("id") == i:  # None while the page navigates
            return msg.get("result", {}).get("result", {}).get("value")


def _devtools_port(proc: subprocess.Popen, profile: str) -> int:
    path = Path(profile, "DevToolsActivePort")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if path.exists():
            first = path.read_text().split("\n")[0].strip()
            if first.isdigit():
                return int(first)
        if proc.poll() is not None:
            raise AssertionError(f"chromium exited with {proc.returncode}: {proc.stderr.read()[-2000:]}")
        time.sleep(0.05)
    raise AssertionError("chromium did not open its DevTools port")


def test_the_open_page_updates_within_two_seconds_of_an_upload(peer, drives):
    """A live page (no virtual time): the token leaves the address bar, a reload still opens the
    page, and an upload shows within 2 s."""
    import aiohttp

    exe = _chromium()
    _upload(peer.url, "robot-a", drives["robot-a"][:2])
    with tempfile.TemporaryDirectory(prefix="reccodec-chromium-", ignore_cleanup_errors=True) as profile:
        proc = subprocess.Popen([exe, *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
                                 f"{peer.url}/?token={TOKEN}"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            port = _devtools_port(proc, profile)

            async def drive():
                async with aiohttp.ClientSession() as s:
                    ws = await _cdp_page(port, s)
                    text = "document.getElementById('frames') && document.getElementById('frames').textContent"

                    async def wait_for(want: str, limit: float) -> float:
                        t = time.perf_counter()
                        while time.perf_counter() - t < limit:
                            if await _evaluate(ws, text) == want and await _evaluate(
                                    ws, "document.getElementById('live').className") == "ok":
                                return time.perf_counter() - t
                            await asyncio.sleep(0.05)
                        raise AssertionError(f"the page shows {await _evaluate(ws, text)!r}, not {want!r}")

                    await wait_for("2 frames", 30)
                    href = await _evaluate(ws, "location.href")
                    assert "token" not in href and href.rstrip("/") == peer.url, href
                    refused = _status(peer.url)["rejected"]
                    await _evaluate(ws, "location.reload(), 1")  # the bare address: the tab's kept token opens it
                    await asyncio.sleep(0.5)
                    await wait_for("2 frames", 30)
                    assert "token" not in await _evaluate(ws, "location.href")
                    assert _status(peer.url)["rejected"] == refused + 1  # the bare reload's 401, then one retry
                    await asyncio.get_running_loop().run_in_executor(
                        None, _upload, peer.url, "robot-b", drives["robot-b"][:1])
                    took = await wait_for("3 frames", 10)
                    assert took < 2.0, f"the page took {took:.2f} s to show the upload"
                    print(f"the page showed the upload after {took:.2f} s")
                    drawn = await _evaluate(ws, "document.getElementById('map').dataset.drawnPoints")
                    assert drawn == "3"
                    await ws.close()

            asyncio.run(drive())
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def test_without_the_token_the_page_shows_nothing(peer, drives):
    _upload(peer.url, "robot-a", drives["robot-a"][:3])
    for path, token in (("/", None), ("/", "wrong"), ("/?token=wrong", None), ("/?token=", None)):
        st, hdrs, body = _req(peer.url, "GET", path, token=token)
        text = body.decode()
        assert st == 401 and hdrs["Content-Type"].startswith("text/html"), (path, st)
        assert "frames" not in text and "robot-a" not in text and "scan00" not in text and not re.search(r"\b3\b", text)
    st, _, body = _req(peer.url, "HEAD", "/", token=None)
    assert st == 401 and not body
    # the address's token opens the page only, not the API
    for path in ("/status", "/map", "/robots", "/query?frame=0"):
        st, _, body = _req(peer.url, "GET", f"{path}{'&' if '?' in path else '?'}token={TOKEN}", token=None)
        assert st == 401 and b"robot-a" not in body, path
    st, hdrs, body = _req(peer.url, "GET", f"/?token={TOKEN}", token=None)
    assert st == 200 and '<span id="frames">3 frames</span>' in body.decode()
    csp = hdrs["Content-Security-Policy"]
    assert "connect-src 'self'" in csp and "default-src 'none'" in csp and "unsafe" not in csp
    assert hdrs["Cache-Control"] == "no-store" and hdrs["Referrer-Policy"] == "no-referrer"
    assert "http://" not in body.decode().replace(peer.url, "") and "https://" not in body.decode()  # no external requests
    st, _, body = _req(peer.url, "GET", "/")  # the header works too
    assert st == 200 and "3 frames" in body.decode()
    # a browser without the token sees the locked page
    dom = _Dom(_browse(f"{peer.url}/", "--dump-dom", budget_ms=2000).stdout)
    assert "frames" not in dom.text and "robot-a" not in "".join(dom.text.values())


def test_map_robots_and_query_by_stored_frame(peer, drives):
    _upload(peer.url, "robot-a", drives["robot-a"])
    _upload(peer.url, "robot-b", drives["robot-b"][:2])
    st, _, body = _req(peer.url, "GET", "/map")
    m = json.loads(body)
    assert st == 200 and m["total"] == m["next"] == m["frames"] == 5 and m["stride"] == 1
    r = m["rows"]
    assert [x["index"] for x in r] == list(range(5)) and [x["sender"] for x in r] == ["robot-a"] * 3 + ["robot-b"] * 2
    assert r[2]["x"] == 24.0 and r[2]["y"] == 9.0 and r[2]["codec"] == "range" and r[2]["timestamp"] == pytest.approx(0.2)
    thin = json.loads(_req(peer.url, "GET", "/map?since=1&points=2")[2])
    assert thin["stride"] == 2 and [x["index"] for x in thin["rows"]] == [1, 4]  # the newest is always in
    assert json.loads(_req(peer.url, "GET", "/map?since=5")[2])["rows"] == []
    assert _req(peer.url, "GET", "/map?points=1")[0] == 400

    rb = json.loads(_req(peer.url, "GET", "/robots")[2])
    a = {x["name"]: x for x in rb["robots"]}
    assert a["robot-a"]["frames"] == 3 and a["robot-b"]["frames"] == 2 and a["robot-b"]["last_index"] == 4
    assert a["robot-a"]["last_contact"] <= rb["now"]
    assert [u["index"] for u in rb["recent"][:2]] == [4, 3] and rb["recent"][0]["outcome"] == "frame"
    _req(peer.url, "POST", "/frames", drives["robot-a"][0], {SENDER_HEADER: "robot-a"})
    _req(peer.url, "POST", "/frames", b"not a frame", {SENDER_HEADER: "robot-a"})
    rb = json.loads(_req(peer.url, "GET", "/robots")[2])
    a = {x["name"]: x for x in rb["robots"]}["robot-a"]
    assert (a["uploads"], a["duplicates"], a["refused"]) == (5, 1, 1)
    assert [u["outcome"] for u in rb["recent"][:2]] == ["refused", "duplicate"]

    st, _, body = _req(peer.url, "GET", "/query?frame=2&k=3")
    q = json.loads(body)
    assert st == 200 and len(q["results"]) == 3 and 2 not in [x["index"] for x in q["results"]]
    assert q["settings"]["rolls"] == 1 and q["results"][0]["index"] == 3  # robot-b at frame 2's place
    assert q["results"][0]["distance_m"] < 2
    for path, code in (("/query", 400), ("/query?frame=99", 404), ("/query?frame=x", 400), ("/query?frame=0&k=0", 400)):
        assert _req(peer.url, "GET", path)[0] == code, path

"""HTTP routes of the peer (aiohttp); the API is specified in docs/PROTOCOL.md.

Uploads are verified off the event loop (payload decoding in worker processes, so it runs
beside the event loop rather than under its interpreter lock), then appended by one committer task in batches
(group commit: one ``fdatasync`` for every frame that arrived meanwhile), and acknowledged
only once durable. The committer also writes the archive index when appends pause.
"""

from __future__ import annotations

import asyncio
import gc
import hmac
import math
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np
from aiohttp import web

from .. import container
from ..errors import RecError
from ..search.database import DEFAULT_PREFILTER
from .frames import Rejected, check_decodes, frame_latent, parse_upload
from .index import abandon_index
from .page import SENDER_HEADER, PageState, html_page, unauthorized_page
from .store import MapStore

__all__ = ["make_app", "PeerConfig", "ThreadedPeer", "DEFAULT_PORT", "HASH_HEADER", "SENDER_HEADER"]

DEFAULT_PORT = 7433
HASH_HEADER = "X-Rec-Hash"
MAX_K = 100
INDEX_EVERY_S = 1.0  # while uploads go on, the reopen index is appended at least this often
MAP_POINTS, MAX_MAP_POINTS = 2000, 20_000  # rows of one GET /map reply: default, most (a stride thins the rest)
_STORE = web.AppKey("store", MapStore)
_STATE = web.AppKey("state", object)


class PeerConfig:
    def __init__(self, token: str | None = None, max_body: int = 32 << 20, want: str = "match",
                 want_score: float = 0.7, index_delay: float = 0.5, verify_decode: bool = True,
                 verify_workers: int | None = None, freeze_gc: bool = False):
        if want not in ("match", "all", "none"):
            raise RecError(f"--want must be match, all or none, not {want!r}")
        self.token, self.max_body, self.want, self.want_score = token, int(max_body), want, float(want_score)
        self.index_delay, self.verify_decode = float(index_delay), bool(verify_decode)
        # decoding workers (0: decode on the event loop's thread pool); default one per core, at most 2
        self.verify_workers = min(2, os.cpu_count() or 1) if verify_workers is None else max(0, int(verify_workers))
        # a server process (not an embedding program) keeps the map's long-lived records out of
        # garbage collections: gc.freeze() at start and whenever appends pause
        self.freeze_gc = bool(freeze_gc)


def _error(status: int, reason: str) -> web.Response:
    return web.json_response({"error": reason}, status=status)


class _Committer:
    """The only writer: batches of verified uploads → store.plan / write (thread) / apply."""

    def __init__(self, store: MapStore, index_delay: float, freeze_gc: bool = False):
        self.store, self.index_delay, self.freeze_gc = store, index_delay, freeze_gc
        self.queue: list = []
        self.wake = asyncio.Event()
        self.io = ThreadPoolExecutor(1, thread_name_prefix="rec-io")
        self.task = asyncio.get_running_loop().create_task(self._run())
        self.batches = 0
        self.flushed = time.monotonic()

    async def submit(self, up) -> dict:
        fut = asyncio.get_running_loop().create_future()
        self.queue.append((up, fut))
        self.wake.set()
        return await fut

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            if not self.queue:
                if self.store.index_stale():
                    try:
                        await asyncio.wait_for(self.wake.wait(), self.index_delay)
                    except asyncio.TimeoutError:
                        snap = self.store.index_snapshot()
                        await loop.run_in_executor(self.io, self.store.write_index, snap)
                        if self.freeze_gc:
                            gc.freeze()
                        continue
                else:
                    await self.wake.wait()
            self.wake.clear()
            batch, self.queue = self.queue, []
            if not batch:
                continue
            ups = [u for u, _ in batch]
            try:
                plan = self.store.plan(ups)
                await loop.run_in_executor(self.io, self.store.write, plan)
                replies = self.store.apply(plan)
            except Exception as exc:  # a write failed: nothing was registered
                for _, fut in batch:
                    if not fut.done():
                        fut.set_exception(exc)
                continue
            self.batches += 1
            for (_, fut), r in zip(batch, replies):
                if not fut.done():
                    fut.set_result(r)
            if time.monotonic() - self.flushed >= INDEX_EVERY_S:  # uploads that never pause: the reopen index keeps up
                self.flushed = time.monotonic()
                try:
                    await loop.run_in_executor(self.io, self.store.flush_index)
                except OSError:  # events lost from it: never trusted again (the next open rebuilds it)
                    abandon_index(self.store)

    async def close(self) -> None:
        self.task.cancel()
        try:
            await self.task
        except asyncio.CancelledError:
            pass
        self.io.shutdown(wait=True)


class _State:
    def __init__(self, cfg: PeerConfig):
        self.cfg = cfg
        self.committer: _Committer | None = None
        self.cpu = ThreadPoolExecutor(2, thread_name_prefix="rec-verify")
        self.started = time.time()
        self.rejected = 0
        self.page = PageState()


def make_app(store: MapStore, cfg: PeerConfig | None = None) -> web.Application:
    """The peer's application for an opened :class:`MapStore` (closed with the app)."""
    cfg = cfg or PeerConfig()
    app = web.Application(client_max_size=cfg.max_body, middlewares=[_guard])
    app[_STORE] = store
    app[_STATE] = _State(cfg)
    app.router.add_post("/frames", post_frame)
    app.router.add_get("/frames", list_frames)
    app.router.add_get("/frames/{ref}", get_frame)
    app.router.add_post("/query", query)
    app.router.add_get("/status", status)
    app.router.add_get("/wanted", wanted)
    app.router.add_get("/query", query_stored)
    app.router.add_get("/map", map_rows)
    app.router.add_get("/robots", robots)
    app.router.add_get("/", page)
    app.on_startup.append(_start)
    app.on_cleanup.append(_stop)
    return app


async def _start(app: web.Application) -> None:
    cfg = app[_STATE].cfg
    if cfg.freeze_gc:
        gc.freeze()
    app[_STATE].committer = _Committer(app[_STORE], cfg.index_delay, cfg.freeze_gc)


async def _stop(app: web.Application) -> None:
    st = app[_STATE]
    if st.committer is not None:
        await st.committer.close()
    st.cpu.shutdown(wait=True)
    app[_STORE].flush()
    app[_STORE].close()


@web.middleware
async def _guard(request: web.Request, handler):
    """Token check, and every failure as a 4xx with a one-line JSON ``error``."""
    st = request.app[_STATE]
    token = st.cfg.token
    if token is not None and not _authorized(request, token):
        st.rejected += 1
        if request.path == "/" and request.method in ("GET", "HEAD"):
            return unauthorized_page()
        return _error(401, "missing or bad token (send Authorization: Bearer TOKEN)")
    length = request.content_length
    if length is not None and length > st.cfg.max_body:
        st.rejected += 1
        return _error(413, f"body of {length:,} bytes exceeds the limit of {st.cfg.max_body:,}")
    try:
        return await handler(request)
    except Rejected as exc:
        st.rejected += 1
        return _error(exc.status, str(exc))
    except web.HTTPRequestEntityTooLarge:
        st.rejected += 1
        return _error(413, f"body exceeds the limit of {st.cfg.max_body:,} bytes")
    except web.HTTPException as exc:
        if exc.status >= 400:
            return _error(exc.status, exc.reason or "error")
        raise
    except RecError as exc:
        st.rejected += 1
        return _error(422, (str(exc).splitlines() or [type(exc).__name__])[0])
    except OSError as exc:  # the map could not be written: nothing was acknowledged or registered
        return _error(503, f"cannot write the map ({exc.strerror or type(exc).__name__}); retry later")
    except Exception as exc:  # a bug: still one line, and the server stays up
        return _error(500, f"internal error: {type(exc).__name__}: {(str(exc).splitlines() or [''])[0]}")


def _authorized(request: web.Request, token: str) -> bool:
    """``Authorization: Bearer TOKEN``; the page itself (``GET /`` only) also takes ``?token=``,
    since a browser cannot send a header when it opens an address."""
    want = token.encode()
    got = request.headers.get("Authorization", "")
    if got[:7].lower() == "bearer " and hmac.compare_digest(got[7:].strip().encode(), want):
        return True
    if request.path == "/" and request.method in ("GET", "HEAD") and "token" in request.query:
        return hmac.compare_digest(request.query["token"].encode(), want)
    return False


async def _body(request: web.Request) -> bytes:
    data = await request.read()
    if not data:
        raise Rejected(400, "empty body (send a .rec frame)")
    return data


def _decodes(data: bytes) -> tuple[int, str] | None:
    """In a decoding worker: None when the (already verified) frame's payload decodes, else
    the rejection's (status, reason)."""
    try:
        frame, _ = container.unpack_frame(data, 0)  # no latent unpacking: that needs the model
        check_decodes(frame)
    except Rejected as exc:
        return exc.status, str(exc)
    except RecError as exc:
        return 400, (str(exc).splitlines() or [type(exc).__name__])[0]
    return None


_DECODERS: dict[int, ProcessPoolExecutor] = {}  # one pool per process and size, shared by its apps


def _watch_parent(parent: int) -> None:
    """In a decoding worker: keep freed memory in the heap (decodes page-fault far less), and
    exit as soon as the server that started it is gone (killed, even with SIGKILL)."""
    import threading

    from ..runtime import keep_freed_memory

    keep_freed_memory()

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch, name="rec-parent-watch", daemon=True).start()


def _decoders(n: int) -> ProcessPoolExecutor:
    pool = _DECODERS.get(n)
    if pool is None:
        pool = _DECODERS[n] = ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=_watch_parent, initargs=(os.getpid(),))
    return pool


async def _check_decodes(st: "_State", data: bytes) -> None:
    loop = asyncio.get_running_loop()
    n = st.cfg.verify_workers
    if n:
        try:
            bad = await loop.run_in_executor(_decoders(n), _decodes, data)
        except BrokenProcessPool:  # a worker died (killed, out of memory): refuse, new pool next time
            pool = _DECODERS.pop(n, None)
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
            bad = (422, "the payload decoder died on this frame (out of memory?); not stored")
    else:
        bad = await loop.run_in_executor(st.cpu, _decodes, data)
    if bad is not None:
        raise Rejected(*bad)


async def post_frame(request: web.Request) -> web.Response:
    st = request.app[_STATE]
    sid = st.page.contact(request)
    try:
        return await _post_frame(request, sid)
    except Exception as exc:  # answered as a refusal by _guard
        st.page.refused(sid, exc)
        raise


async def _post_frame(request: web.Request, sid: int) -> web.Response:
    store, st = request.app[_STORE], request.app[_STATE]
    data = await _body(request)
    loop = asyncio.get_running_loop()
    up = await loop.run_in_executor(st.cpu, parse_upload, data, request.headers.get(HASH_HEADER))
    store.check_model(up)
    rec = store.by_hash.get(up.hash)
    if st.cfg.verify_decode and not up.header_only and (rec is None or rec.index is None):
        await _check_decodes(st, data)  # a frame already stored whole was checked when it came
    st.page.pending.setdefault(up.hash, sid)
    try:
        reply = await st.committer.submit(up)
    finally:
        if st.page.pending.get(up.hash) == sid:
            del st.page.pending[up.hash]
    st.page.stored(store, sid, up, reply, len(data))
    reply["payload_wanted"] = False
    if not reply["payload"]:
        reply["payload_wanted"], why = _want_payload(store, st.cfg, up.hash, reply["duplicate"])
        if why:
            reply["why"] = why
    return web.json_response(reply, status=200 if reply["duplicate"] else 201)


def _want_payload(store: MapStore, cfg: PeerConfig, h: str, duplicate: bool) -> tuple[bool, str | None]:
    """Whether the peer asks for a header-only frame's payload (policy ``--want``)."""
    if h in store.wanted:
        return True, "requested"
    if duplicate or cfg.want == "none":
        return False, None
    if cfg.want == "all":
        store.wanted.add(h)
        return True, "this peer keeps every payload"
    rec = store.by_hash[h]
    if store.db is None or rec.pos < 0 or len(store.db) < 2:
        return False, None
    from ..search.encode import query_from_latent

    q = query_from_latent(store.model, store._latent(rec.pos),
                          place=store.db.place_of(rec.pos) if store.db.has_places else None)
    mask = np.ones(len(store.db), bool)
    mask[rec.pos] = False
    best = store.db.search(q, k=1, candidates=mask)
    if best and best[0].score >= cfg.want_score:
        other = store.record_at(best[0].index)
        what = f"frame {other.index}" if other.index is not None else f"header {other.hash[:12]}"
        store.wanted.add(h)
        return True, f"loop closure: matches {what} (score {best[0].score:.3f})"
    return False, None


def _int_param(request: web.Request, name: str, default: int, lo: int, hi: int) -> int:
    raw = request.query.get(name)
    if raw is None:
        return default
    try:
        v = int(raw)
    except ValueError:
        raise Rejected(400, f"{name} must be an integer, not {raw!r}") from None
    if not lo <= v <= hi:
        raise Rejected(400, f"{name} must be between {lo} and {hi}, not {v}")
    return v


def _build_query(store: MapStore, data: bytes, rolls: int | None):
    """(Query, upload) from a whole frame (decoded for the extra yaw rolls) or a header-only one."""
    from ..search.encode import encode_query, query_from_latent
    from ..search.reader import decode_range
    from .. import container

    from ..search.fused import place_query
    from ..search.place import header_place
    from .store import header_meta

    up = parse_upload(data, need_hash=False)
    got = frame_latent(up)
    name, pose, ts, _ = header_meta(up.header)
    kw = dict(pose=pose, timestamp=ts, label=name or "query", place=header_place(up.header))
    if got is None:  # 16- and 32-row scans: ranked by the place code alone
        if kw["place"] is None:
            raise Rejected(422, "the query frame carries neither a latent descriptor nor a usable place code")
        return place_query(kw.pop("place"), **kw), up, 1
    m, z = got
    if store.model is not None and m.sha256 != store.model.sha256:
        raise Rejected(422, f"query made with model {m.id} {m.sha256[:12]}; this map uses "
                            f"{store.model.id} {store.model.sha256[:12]}")
    if rolls is None:
        rolls = 1 if up.header_only else 8
    if up.header_only or rolls <= 1:
        return query_from_latent(m, z, **kw), up, 1
    try:
        img = decode_range(container.Frame(up.header, up.payload, up.flags), m)
    except RecError as exc:
        raise Rejected(422, f"the query frame does not decode ({(str(exc).splitlines() or [''])[0]})") from None
    return encode_query(m, img, rolls, latent=z, **kw), up, rolls


async def query(request: web.Request) -> web.Response:
    store, st = request.app[_STORE], request.app[_STATE]
    k = _int_param(request, "k", 5, 1, MAX_K)
    pre = _int_param(request, "prefilter", DEFAULT_PREFILTER, 0, 1_000_000)
    rolls = _int_param(request, "rolls", -1, 1, 64) if "rolls" in request.query else None
    data = await _body(request)
    if store.searchable == 0:
        raise Rejected(409, "the map holds no searchable frames yet")
    t0 = time.perf_counter()
    q, up, used = await asyncio.get_running_loop().run_in_executor(st.cpu, _build_query, store, data, rolls)
    t1 = time.perf_counter()
    matches = store.search(q, k, pre, exclude=store.by_hash.get(up.hash))
    t2 = time.perf_counter()
    return web.json_response({
        "model": _model_of(store),
        "database": _database_of(store),
        "settings": {"k": k, "prefilter": pre, "rolls": used, "query": "header" if up.header_only else "frame",
                     "yaw_convention": "query heading relative to the candidate, degrees, counter-clockwise"},
        "encode_ms": round((t1 - t0) * 1e3, 2), "search_ms": round((t2 - t1) * 1e3, 2),
        "results": _result_rows(store, st, matches),
    })


def _model_of(store: MapStore) -> dict | None:
    return None if store.model is None else {"id": store.model.id, "sha256": store.model.sha256}


def _database_of(store: MapStore) -> dict:
    return {"frames": store.searchable, "place_only": 0 if store.places is None else len(store.places)}


def _result_rows(store: MapStore, st: "_State", matches) -> list[dict]:
    """Result rows of :meth:`MapStore.search`'s (record, match, by) triples."""
    rows = []
    for r, (rec, mt, by) in enumerate(matches):
        if rec.index is None and st.cfg.want != "none" and mt.score >= st.cfg.want_score:
            store.wanted.add(rec.hash)
        pf = float(mt.prefilter)
        rows.append(dict(rec.summary(), rank=r + 1, score=round(float(mt.score), 6), by=by,
                         yaw_deg=round(float(mt.yaw_deg), 2), prefilter=None if math.isnan(pf) else round(pf, 6),
                         distance_m=None if mt.distance_m is None else round(float(mt.distance_m), 3)))
    return rows


async def query_stored(request: web.Request) -> web.Response:
    """``GET /query?frame=i``: the map ranked against stored frame ``i``'s own latent (one roll)
    and place code, or its place code alone when it has no latent; frame ``i`` left out."""
    from ..search.encode import query_from_latent
    from ..search.fused import place_query

    store, st = request.app[_STORE], request.app[_STATE]
    if "frame" not in request.query:
        raise Rejected(400, "give frame=INDEX (a stored frame), or POST a query frame")
    i = _int_param(request, "frame", 0, 0, 1 << 62)
    k = _int_param(request, "k", 5, 1, MAX_K)
    pre = _int_param(request, "prefilter", DEFAULT_PREFILTER, 0, 1_000_000)
    if not i < len(store.frames):
        raise Rejected(404, f"no frame {i} (the map has {len(store.frames)})")
    rec = store.frames[i]
    pos, db = rec.pos, store.db
    if pos < 0 and rec.place_pos < 0:
        raise Rejected(422, f"frame {i} carries neither a latent descriptor nor a usable place code")
    if pos >= 0:
        place = db.place_of(pos) if db.has_places else None
    else:
        place = store.places.place_of(rec.place_pos)

    def build():  # reads the stored header (and a recnet frame's payload) off the event loop
        _, pose, ts, _ = rec.meta()
        if pos < 0:
            return place_query(place, pose=pose, timestamp=ts, label=f"frame {i}")
        return query_from_latent(store.model, store._latent(pos), pose=pose, timestamp=ts, label=f"frame {i}",
                                 place=place)

    t0 = time.perf_counter()
    q = await asyncio.get_running_loop().run_in_executor(st.cpu, build)
    t1 = time.perf_counter()
    matches = store.search(q, k, pre, exclude=rec)
    t2 = time.perf_counter()
    return web.json_response({
        "model": _model_of(store),
        "database": _database_of(store),
        "settings": {"k": k, "prefilter": pre, "rolls": 1, "query": f"frame {i}",
                     "yaw_convention": "query heading relative to the candidate, degrees, counter-clockwise"},
        "encode_ms": round((t1 - t0) * 1e3, 2), "search_ms": round((t2 - t1) * 1e3, 2),
        "results": _result_rows(store, st, matches),
    })


def _ref(request: web.Request, store: MapStore):
    ref = request.match_info["ref"]
    if len(ref) == 64 and all(c in "0123456789abcdef" for c in ref.lower()):
        rec = store.by_hash.get(ref.lower())
        if rec is None:
            raise Rejected(404, f"no frame with hash {ref[:12]}…")
        return rec
    try:
        i = int(ref)
    except ValueError:
        raise Rejected(400, f"frame reference must be an index or a SHA-256 hash, not {ref!r}") from None
    if not 0 <= i < len(store.frames):
        raise Rejected(404, f"no frame {i} (the map has {len(store.frames)})")
    return store.frames[i]


async def get_frame(request: web.Request) -> web.Response:
    store, st = request.app[_STORE], request.app[_STATE]
    rec = _ref(request, store)
    if rec.index is None:
        if st.cfg.want != "none":
            store.wanted.add(rec.hash)
        raise Rejected(404, f"frame {rec.hash[:12]}… has only its header here; its payload is requested from the sender")
    return web.Response(body=store.frame_bytes(rec.index), content_type="application/x-rec",
                        headers={HASH_HEADER: rec.hash, "X-Rec-Index": str(rec.index)})


async def list_frames(request: web.Request) -> web.Response:
    store, st = request.app[_STORE], request.app[_STATE]
    since = _int_param(request, "since", 0, 0, 1 << 62)
    limit = _int_param(request, "limit", 1000, 1, 100_000)
    n = len(store.frames)
    idx = range(min(since, n), min(n, since + limit))
    nxt = str(idx.stop)
    if request.query.get("json") in ("1", "true", "yes"):
        rows = await asyncio.get_running_loop().run_in_executor(  # each summary reads its header from disk
            st.cpu, lambda: [store.frames[i].summary() for i in idx])
        return web.json_response({"frames": rows, "next": idx.stop, "total": n})
    body = b"".join(store.header_bytes(i) for i in idx)
    return web.Response(body=body, content_type="application/x-rec-headers",
                        headers={"X-Rec-Count": str(len(idx)), "X-Rec-Next": nxt})


async def status(request: web.Request) -> web.Response:
    store, st = request.app[_STORE], request.app[_STATE]
    out = store.status()
    t = os.times()
    index_bytes = (0 if store.db is None else store.db.memory_bytes()) + (
        0 if store.places is None else store.places.memory_bytes())
    out.update(rss_bytes=_rss(), cpu_s=round(t.user + t.system, 3), index_bytes=index_bytes,
               rejected=st.rejected, uptime_s=round(time.time() - st.started, 1),
               commits=st.committer.batches if st.committer else 0, recovered=dict(store.recovered))
    return web.json_response(out)


async def wanted(request: web.Request) -> web.Response:
    store = request.app[_STORE]
    return web.json_response({"wanted": sorted(store.wanted)})

# ---------------------------------------------------------------------- the page and its data
async def map_rows(request: web.Request) -> web.Response:
    """``GET /map?since=r[&points=n]``: header data of records r…, at most n of them (a stride
    thins a longer range; the newest record is always in). Nothing is decoded."""
    store, st = request.app[_STORE], request.app[_STATE]
    since = _int_param(request, "since", 0, 0, 1 << 62)
    points = _int_param(request, "points", MAP_POINTS, 2, MAX_MAP_POINTS)
    pg = st.page
    n = len(store.records)
    pg.grow(n)
    lo = min(since, n)
    stride = max(1, math.ceil((n - lo) / points))
    rids = list(range(lo, n, stride))
    if rids and rids[-1] != n - 1:
        rids[-1] = n - 1  # keeps at most `points` rows
    todo = [r for r in rids if not pg.filled[r]]
    if todo:  # records older than this server: their stored headers, read once
        metas = await asyncio.get_running_loop().run_in_executor(
            st.cpu, lambda: [store.records[r].meta() for r in todo])
        for r, m in zip(todo, metas):
            pg.fill(r, m)
    return web.json_response({"since": lo, "next": n, "total": n, "frames": len(store.frames), "stride": stride,
                              "rows": [pg.row(store, r) for r in rids]})


async def robots(request: web.Request) -> web.Response:
    """``GET /robots``: each sender seen since the server started, and the latest uploads."""
    pg = request.app[_STATE].page
    return web.json_response({"now": round(time.time(), 3), "robots": [s.row() for s in pg.senders],
                              "recent": list(reversed(pg.recent))})


async def page(request: web.Request) -> web.Response:
    """``GET /``: the peer's page (robots, the map from above, recent uploads, search)."""
    n = len(request.app[_STORE].frames)
    return html_page("index.html", frames=f"{n} frames")


def _rss() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


class ThreadedPeer:
    """A peer served from a background thread on 127.0.0.1 (an ephemeral port by default),
    for embedding in a program, benchmarks and tests: ``with ThreadedPeer(path) as p: p.url``."""

    def __init__(self, path: str, cfg: PeerConfig | None = None, host: str = "127.0.0.1", port: int = 0):
        self.path, self.cfg, self.host, self.port = path, cfg, host, port
        self.store: MapStore | None = None
        self._loop = None
        self._runner = None
        self._thread = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def __enter__(self) -> "ThreadedPeer":
        import threading

        self.store = MapStore(self.path).open()
        self._loop = asyncio.new_event_loop()
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(ready,), daemon=True)
        self._thread.start()
        ready.wait()
        if self._error is not None:
            self.store.close()
            raise self._error
        return self

    def _run(self, ready) -> None:
        asyncio.set_event_loop(self._loop)
        self._error = None
        try:
            self._loop.run_until_complete(self._start())
        except BaseException as exc:  # reported by __enter__
            self._error = exc
            ready.set()
            return
        ready.set()
        self._loop.run_forever()

    async def _start(self) -> None:
        self._runner = web.AppRunner(make_app(self.store, self.cfg), access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        self.port = site._server.sockets[0].getsockname()[1]

    def __exit__(self, *exc) -> None:
        fut = asyncio.run_coroutine_threadsafe(self._runner.cleanup(), self._loop)
        fut.result(timeout=60)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=10)
        self._loop.close()

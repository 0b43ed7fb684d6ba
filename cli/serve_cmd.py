"""``reccodec serve`` (a map-sharing peer) and ``reccodec send`` (stream frames to one)."""

from __future__ import annotations

import os
import sys

import click

from reccodec.errors import one_line

from .common import EXIT_ERROR, EXIT_OK

_LOCAL = ("127.0.0.1", "localhost", "::1")


def _err(msg: str) -> None:
    click.echo(f"reccodec: {msg}", err=True)


def _size(text: str) -> int:
    t = text.strip().upper().removesuffix("B")
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(t[-1:], 1)
    try:
        v = int(float(t[:-1] if t[-1:] in "KMG" else t) * mult)
    except ValueError:
        raise click.BadParameter(f"{text!r} is not a size (e.g. 32M)") from None
    if v < 1024:
        raise click.BadParameter("must be at least 1K")
    return v


@click.command("serve")
@click.option("--db", "db", required=True, metavar="MAP.rec", help="Map archive (created if absent).")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to bind.")
@click.option("--port", type=click.IntRange(0, 65535), default=7433, show_default=True, help="Port (0: any free port).")
@click.option("--token", envvar="RECCODEC_TOKEN", default=None,
              help="Require 'Authorization: Bearer TOKEN' (or set RECCODEC_TOKEN).")
@click.option("--max-body", default="32M", show_default=True, help="Largest request body accepted.")
@click.option("--want", type=click.Choice(["match", "all", "none"]), default="match", show_default=True,
              help="Which header-only frames' payloads to ask for: loop-closure matches, all, or none.")
@click.option("--want-score", type=float, default=0.7, show_default=True,
              help="Tail score from which a header-only frame counts as a loop-closure match.")
@click.option("--no-decode-check", is_flag=True, help="Check CRCs, header, codec and model only; do not decode payloads.")
@click.option("--decoders", type=click.IntRange(0, 64), default=None,
              help="Worker processes that decode uploaded payloads (default: one per core, at most 2; 0: none, "
                   "decode in the server process).")
@click.option("-q", "--quiet", is_flag=True, help="Only print errors.")
def serve_cmd(db, host, port, token, max_body, want, want_score, no_decode_check, decoders, quiet):
    """Hold a map archive and share it over HTTP (API: docs/PROTOCOL.md).

    Robots POST frames (whole, or header first), query it by latent, and read frames back.
    Every acknowledged frame is on disk; after a crash, restarting recovers the archive.
    """
    from reccodec.threads import TORCH_SEARCH_THREADS, limit_process_threads

    # one BLAS thread per request (no oversubscribed spinning); a search's tail takes up to TORCH_SEARCH_THREADS
    limit_process_threads(1, torch_n=min(TORCH_SEARCH_THREADS, os.cpu_count() or 1), load_torch=True)
    import asyncio

    from reccodec.errors import RecError

    if not 0.0 <= want_score <= 1.0:  # also NaN
        raise click.BadParameter(f"{want_score} is not a score in [0, 1]", param_hint="'--want-score'")
    try:
        limit = _size(max_body)
    except click.BadParameter as exc:
        _err(f"--max-body: {exc.message}")
        sys.exit(EXIT_ERROR)
    if host not in _LOCAL and not token:
        click.echo(f"reccodec: warning: serving on {host} without --token: anyone who can reach this port can "
                   "read and add frames", err=True)
    try:
        asyncio.run(_serve(db, host, port, token, limit, want, want_score, not no_decode_check, decoders, quiet))
    except RecError as exc:
        _err(one_line(exc))
        sys.exit(EXIT_ERROR)
    except OSError as exc:
        _err(f"{host}:{port}: {exc.strerror or one_line(exc)}")
        sys.exit(EXIT_ERROR)
    except KeyboardInterrupt:
        pass
    sys.exit(EXIT_OK)


async def _serve(db, host, port, token, limit, want, want_score, decode, decoders, quiet) -> None:
    import asyncio
    import signal

    from aiohttp import web

    from reccodec.serve.app import PeerConfig, make_app
    from reccodec.serve.store import MapStore

    def log(msg):
        if not quiet:
            click.echo(msg, err=True)

    store = MapStore(db, log=log).open()
    app = make_app(store, PeerConfig(token, limit, want, want_score, verify_decode=decode, verify_workers=decoders,
                                      freeze_gc=True))
    runner = web.AppRunner(app, access_log=None, handle_signals=False)
    await runner.setup()
    try:
        site = web.TCPSite(runner, host, port, reuse_address=True)
        await site.start()
        bound = site._server.sockets[0].getsockname()[1] if site._server and site._server.sockets else port
        st = store.status()
        rec = store.recovered
        extra = f", cut {rec['dropped_bytes']:,} torn bytes" if rec["dropped_bytes"] else ""
        log(f"reccodec serve: {store.path}: {st['frames']} frames, {st['headers_only']} header-only{extra}")
        click.echo(f"listening on http://{host}:{bound}", err=True)
        sys.stderr.flush()
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await stop.wait()
        log("reccodec serve: stopping (writing the index)")
    finally:
        await runner.cleanup()
        store.close()


@click.command("send")
@click.argument("files", nargs=-1, required=True)
@click.option("--to", "url", required=True, metavar="URL", help="Peer, e.g. http://127.0.0.1:7433")
@click.option("--header-only", is_flag=True, help="Send headers (latents) first; payloads only where the peer asks.")
@click.option("--token", envvar="RECCODEC_TOKEN", default=None, help="Bearer token of the peer (or RECCODEC_TOKEN).")
@click.option("--retry-for", type=float, default=60.0, show_default=True,
              help="Seconds to keep retrying a lost connection before giving up.")
@click.option("--window", type=click.IntRange(1, 64), default=4, show_default=True,
              help="Requests in flight at once (hides the link's round trip).")
@click.option("--topic", default=None, help="Bags: the PointCloud2 topic (needed when there are several).")
@click.option("--codec", default="auto", show_default=True, help="Bags: codec for the messages (as for compress).")
@click.option("--sensor", default="auto", show_default=True, help="Bags: sensor preset or auto.")
@click.option("--name", default=None, metavar="ROBOT", help="The robot's name on the peer's page (default: this machine's address).")
@click.option("-q", "--quiet", is_flag=True, help="Only print errors.")
@click.option("-v", "--verbose", count=True, help="Print the peer's reply per frame.")
def send_cmd(files, url, header_only, token, retry_for, window, topic, codec, sensor, name, quiet, verbose):
    """Stream the frames of .rec FILES (single scans or archives) or ROS bags to a peer.

    Bag messages are compressed on the fly, one frame each. A lost connection is retried;
    resending is safe (the peer keys frames by content hash).
    """
    from reccodec.errors import RecError
    from reccodec.serve.client import Peer, send_frames

    from .bag_cmd import looks_like_bag

    sources = []
    for f in files:
        if looks_like_bag(f):
            try:
                sources.append(_bag_frames(f, topic, codec, sensor, quiet))
            except RecError as exc:
                _err(one_line(exc))
                sys.exit(EXIT_ERROR)
            continue
        if not os.path.isfile(f):
            _err(f"{f}: no such file")
            sys.exit(EXIT_ERROR)
        with open(f, "rb") as fh:
            if fh.read(4) != b"\x89REC":
                _err(f"{f}: not a .rec file or a bag (compress it first: reccodec compress {f})")
                sys.exit(EXIT_ERROR)
        sources.append([f])

    def on_reply(label, r):
        if verbose:
            idx = r.get("index")
            what = "duplicate" if r.get("duplicate") else ("stored" if r.get("payload") else "header stored")
            wanted = "; payload wanted" + (f" ({r['why']})" if r.get("why") else "") if r.get("payload_wanted") else ""
            click.echo(f"{label}: {what}" + (f" as frame {idx}" if idx is not None else "") + wanted, err=True)

    try:
        with Peer(url, token, retry_s=retry_for, name=name) as peer:
            st = send_frames(peer, (x for src in sources for x in src), header_only=header_only,
                             on_reply=on_reply, window=window)
    except RecError as exc:
        _err(one_line(exc))
        sys.exit(EXIT_ERROR)
    except OSError as exc:
        _err(f"{exc.filename or url}: {exc.strerror or one_line(exc)}")
        sys.exit(EXIT_ERROR)
    for label, why in st.failed:
        _err(f"{label}: {why}")
    if not quiet:
        parts = [f"{st.new} new", f"{st.duplicates} already there"]
        if header_only:
            parts += [f"{st.headers} headers", f"{st.payloads} payloads asked for"]
        if st.failed:
            parts.append(f"{len(st.failed)} refused")
        if st.retries:
            parts.append(f"{st.retries} reconnects")
        click.echo(f"sent {st.frames} frames to {url}: {', '.join(parts)} ({st.seconds:.1f} s)", err=True)
    sys.exit(EXIT_ERROR if st.failed else EXIT_OK)


def _bag_frames(path, topic, codec, sensor, quiet):
    """(label, frame bytes) of every message of a bag topic, encoded as it streams past."""
    from reccodec import batch
    from reccodec.api import choose_codec
    from reccodec.batch.bags import bag_items
    from reccodec.sensor import Sensor

    info, items = bag_items(path, topic)
    cfg = batch.EncodeConfig(codec=codec, sensor=sensor)
    cfg.sensor, items = batch.peek_sensor(items, cfg)
    if str(codec).strip().lower() == "auto":
        cfg.codec, why = choose_codec(Sensor.from_dict(cfg.sensor))
        if not quiet:
            click.echo(f"{path}: {info.count} messages on {info.topic}, codec auto -> {cfg.codec} ({why})", err=True)

    def gen():
        for it in items:
            data, _, _ = batch.encode_item(it, cfg)
            yield f"{path}#{it.frame}", data

    return gen()

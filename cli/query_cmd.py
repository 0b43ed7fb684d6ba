"""``reccodec query``: rank database scans by RecNet similarity ĉ to a query scan."""

from __future__ import annotations

import json
import os
import sys
import time

import click

from reccodec.errors import one_line

from .common import EXIT_ERROR, EXIT_OK, EXIT_WARNING


def _is_rec(path: str) -> bool:
    if path.lower().endswith(".rec"):
        return True
    try:
        with open(path, "rb") as f:
            return f.read(4) == b"\x89REC"
    except OSError:
        return False


@click.command("query")
@click.argument("query")
@click.argument("more_db", nargs=-1, metavar="[DB]...")
@click.option("--db", "dbs", multiple=True, metavar="DB",
              help="Database: .rec files, archives or directories (searched recursively); repeatable.")
@click.option("-k", "--top", "k", type=int, default=5, show_default=True, help="Number of candidates to list.")
@click.option("--json", "as_json", is_flag=True, help="Print the ranking as JSON on stdout.")
@click.option("--frame", type=int, default=0, show_default=True, help="Query frame of a .rec archive.")
@click.option("--format", "fmt", default=None, help="Point format of the query (overrides the suffix).")
@click.option("--prefilter", type=int, default=None,
              help="Candidates reranked by the tail after the pooled-latent prefilter (0: score all; default 32).")
@click.option("--rolls", type=int, default=None,
              help="Yaw rolls the query is encoded at (default 8; 1: no yaw search).")
@click.option("--peer", default=None, metavar="URL", help="Query a peer (reccodec serve) instead of local files.")
@click.option("--token", envvar="RECCODEC_TOKEN", default=None, help="Bearer token of the peer (or RECCODEC_TOKEN).")
@click.option("--latent-only", is_flag=True,
              help="Rank by the latent alone, without the place codes (its ĉ is the better calibrated on real streets).")
@click.option("-q", "--quiet", is_flag=True, help="Only print errors and the ranking.")
def query_cmd(query, more_db, dbs, k, as_json, frame, fmt, prefilter, rolls, peer, token, latent_only, quiet):
    """Find the scans of the database most similar to QUERY (.rec or a point file).

    A point file is projected and encoded with the shipped RecNet model; a .rec query uses its
    stored latent (its geometry gives the extra yaw rolls). Database scans are read from
    headers and latents only. When every frame (and the query) has a place code, the ranking
    fuses it with the latent (docs/MODEL_CARD.md). A .rec query without a latent (no model fits
    its sensor), or a database without latents, is ranked by place codes alone, over every
    frame. Each candidate gets its score ĉ, the estimated yaw of the query relative to it (degrees, counter-clockwise), and its distance to the query when both
    poses are known (header meta.pose or the archive index). With --peer URL the query frame
    goes to a peer (reccodec serve) and is ranked against its map instead.
    """
    from reccodec.errors import RecError
    from reccodec.search.retrieve import DEFAULT_PREFILTER, DEFAULT_ROLLS

    prefilter = DEFAULT_PREFILTER if prefilter is None else prefilter
    rolls = DEFAULT_ROLLS if rolls is None else rolls
    paths = list(dbs) + list(more_db)
    status = EXIT_OK

    def err(msg):
        click.echo(f"reccodec: {msg}", err=True)

    def warn(msg):
        if not quiet:
            click.echo(f"reccodec: warning: {msg}", err=True)

    if peer is not None:
        if paths:
            err("give either --peer or a database, not both")
            sys.exit(EXIT_ERROR)
        if k < 1:
            err(f"-k must be at least 1, not {k}")
            sys.exit(EXIT_ERROR)
        sys.exit(_peer_query(query, peer, token, k, as_json, frame, fmt, prefilter, rolls, quiet, err))
    if not paths:
        err("no database given (use --db DB)")
        sys.exit(EXIT_ERROR)
    if k < 1:
        err(f"-k must be at least 1, not {k}")
        sys.exit(EXIT_ERROR)
    if prefilter < 0 or not 1 <= rolls <= 64:
        err("--prefilter must be >= 0 and --rolls between 1 and 64")
        sys.exit(EXIT_ERROR)
    try:
        res = _run(query, paths, k, frame, fmt, prefilter, rolls, latent_only)
    except RecError as exc:
        err(one_line(exc) if query in str(exc) else f"{query}: {one_line(exc)}")
        sys.exit(EXIT_ERROR)
    except OSError as exc:
        err(f"{exc.filename or query}: {exc.strerror or one_line(exc)}")
        sys.exit(EXIT_ERROR)
    except Exception as exc:  # one line, never a traceback
        err(f"{query}: internal error: {type(exc).__name__}: {one_line(exc)}")
        sys.exit(EXIT_ERROR)
    db, q, matches, t_search = res
    for p, why in db.errors:
        err(f"{p}: {why}")
        status = EXIT_ERROR
    if db.skipped:
        for label, why in db.skipped[:5]:
            warn(f"{label}: skipped ({why})")
        if len(db.skipped) > 5:
            warn(f"{len(db.skipped) - 5} more frames skipped")
        status = max(status, EXIT_WARNING) if status != EXIT_ERROR else status
    if as_json:
        out = {
            "query": os.path.abspath(query) if os.path.exists(query) else query,
            "query_frame": frame, "query_pose": q.pose is not None,
            "model": None if db.model is None else {"id": db.model.id, "sha256": db.model.sha256},
            "database": {"frames": len(db), "skipped": len(db.skipped), "errors": len(db.errors)},
            "settings": {"prefilter": prefilter, "rolls": int(len(q.latents)),
                         "yaw_convention": "query heading relative to the candidate, degrees, counter-clockwise"},
            "search_ms": round(t_search * 1e3, 2),
            "results": [dict(m.to_dict(), rank=r + 1) for r, m in enumerate(matches)],
        }
        click.echo(json.dumps(out, indent=1))
    else:
        if not quiet:
            how = f"{len(q.latents)} yaw roll(s), model {db.model.id}" if db.model is not None else "place code"
            click.echo(f"query {query}: {how}; database {len(db)} scans; {t_search * 1e3:.0f} ms", err=True)
        click.echo(f"{'rank':>4}  {'score':>6}  {'yaw_deg':>7}  {'dist_m':>7}  candidate")
        for r, m in enumerate(matches):
            dist = f"{m.distance_m:7.2f}" if m.distance_m is not None else f"{'-':>7}"
            click.echo(f"{r + 1:4d}  {m.score:6.3f}  {m.yaw_deg:+7.1f}  {dist}  {m.entry.label}")
    sys.exit(status)


def _run(query, paths, k, frame, fmt, prefilter, rolls, latent_only=False):
    from reccodec.errors import InputError
    from reccodec.search.query import search_frame, search_points

    if not os.path.exists(query):
        raise InputError(f"{query}: no such file")
    if os.path.isdir(query):
        raise InputError(f"{query}: is a directory")
    for p in paths:
        if not os.path.exists(p):
            raise InputError(f"{p}: no such file or directory")
    if _is_rec(query) and fmt is None:
        res = search_frame(query, frame, paths, k, prefilter=prefilter, rolls=rolls, latent_only=latent_only,
                           details=True)
    else:
        from reccodec.formats import read_points

        res = search_points(read_points(query, fmt).xyz, paths, k, prefilter=prefilter, rolls=rolls,
                            latent_only=latent_only, label=query, details=True)
    return res.db, res.query, res.matches, res.seconds


def _peer_query(query, url, token, k, as_json, frame, fmt, prefilter, rolls, quiet, err) -> int:
    """Send QUERY's frame to a peer; print its ranking like a local query."""
    from reccodec.errors import RecError
    from reccodec.serve.client import Peer

    try:
        with Peer(url, token, retry_s=5.0) as peer:
            data = _query_frame(query, frame, fmt, peer)
            res = peer.query(data, k=k, rolls=rolls, prefilter=prefilter)
    except RecError as exc:
        err(one_line(exc))
        return EXIT_ERROR
    except OSError as exc:
        err(f"{exc.filename or query}: {exc.strerror or one_line(exc)}")
        return EXIT_ERROR
    if as_json:
        res = dict(query=os.path.abspath(query), query_frame=frame, peer=url, **res)
        click.echo(json.dumps(res, indent=1))
        return EXIT_OK
    if not quiet:
        s = res["settings"]
        click.echo(f"query {query}: {s['rolls']} yaw roll(s), model {res['model']['id']}; peer {url} "
                   f"{res['database']['frames']} scans; {res['search_ms']:.0f} ms", err=True)
    click.echo(f"{'rank':>4}  {'score':>6}  {'yaw_deg':>7}  {'dist_m':>7}  candidate")
    for r in res["results"]:
        dist = f"{r['distance_m']:7.2f}" if r.get("distance_m") is not None else f"{'-':>7}"
        where = f"frame {r['index']}" if r.get("index") is not None else f"header {r['hash'][:12]}"
        name = f" ({r['name']})" if r.get("name") else ""
        click.echo(f"{r['rank']:4d}  {r['score']:6.3f}  {r['yaw_deg']:+7.1f}  {dist}  {where}{name}")
    return EXIT_OK


def _query_frame(query, frame, fmt, peer) -> bytes:
    """The frame to send: frame ``frame`` of a .rec, or a point file encoded (range + latent)."""
    from reccodec.errors import InputError

    if not os.path.exists(query):
        raise InputError(f"{query}: no such file")
    if os.path.isdir(query):
        raise InputError(f"{query}: is a directory")
    if _is_rec(query) and fmt is None:
        from reccodec.serve.client import frame_at

        return frame_at(query, frame)
    from reccodec import api
    from reccodec.codecs.recnet.engine import load_model
    from reccodec.formats import read_points

    mod = peer.status().get("model")
    if not mod:
        raise InputError(f"{peer.url}: the map holds no searchable frames yet")
    model = load_model(mod["id"], mod["sha256"])
    cloud = read_points(query, fmt)
    ring = cloud.attrs.get("ring")
    data, res = api.compress(cloud.xyz, codec="range", sensor="auto", attrs=None if ring is None else {"ring": ring},
                             source={"name": os.path.basename(query)}, return_info=True)
    lat = res.header.get("model")
    if "latent" not in res.header or not isinstance(lat, dict) or lat.get("sha256") != model.sha256:
        raise InputError(f"{query}: a scan of this sensor ({res.sensor.summary()}) carries no {model.id} latent, and a "
                         "peer ranks latents only; query a local map instead (reccodec query SCAN --db MAP.rec)")
    return data

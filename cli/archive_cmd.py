"""Archives on the command line: ``list``, and the archive paths of compress, decompress and test."""

from __future__ import annotations

import json
import os

import click

from reccodec.errors import one_line

from .common import REC_SUFFIX, Run, guard, human


def looks_like_archive(path: str) -> bool:
    from reccodec.batch import is_archive

    return is_archive(path)


# --------------------------------------------------------------------------- compress
def compress_archive(run: Run, files, opts, job, wanted) -> None:
    """``compress -o FILE.rec`` over a directory or several files: one archive."""
    from reccodec import batch as archive
    from reccodec.errors import RecError
    from reccodec.sensor import Sensor

    output, codec, sensor, fmt, force = job.output, opts.codec, opts.sensor, job.fmt, job.force
    recursive, poses, calib, threads, engine, scheduler, resume = (job.recursive, job.poses, job.calib, job.threads,
                                                                  job.engine, job.scheduler, job.resume)
    for p in files:
        if p == "-":
            raise RecError("archives cannot read stdin; give files or a directory")
        if os.path.isdir(p) and not recursive:
            raise RecError(f"{p}: is a directory (use -r to recurse)")
        if not os.path.exists(p):
            raise RecError(f"{p}: no such file")
    items, meta = archive.collect_inputs(files, want=wanted, poses=poses, calib=calib)
    items = [it for it in items if not it.path.endswith(REC_SUFFIX) and os.path.abspath(it.path) != os.path.abspath(output)]
    if not items:
        raise RecError(f"{output}: no point files to archive")
    cfg = archive.EncodeConfig.from_options(opts, fmt)
    auto = isinstance(sensor, str) and sensor.strip().lower() == "auto"
    cfg.sensor = archive.resolve_sensor(items, cfg)
    if auto:
        run.info(f"{output}: sensor auto -> {Sensor.from_dict(cfg.sensor).summary()} (from {items[0].name}; checked on every frame, refitted where its rings disagree)")
    if str(codec).strip().lower() == "auto":
        from reccodec.api import choose_codec

        cfg.codec, why = choose_codec(Sensor.from_dict(cfg.sensor), **cfg.options)
        codec = cfg.codec
        run.info(f"{output}: codec auto -> {cfg.codec} ({why})")
    posed = sum(it.pose is not None for it in items)
    run.detail(f"{output}: {len(items)} scans, {posed} with poses, engine {engine}, -T {threads}")
    try:
        res = archive.create_archive(items, output, cfg, threads=threads, engine=engine, scheduler=scheduler,
                                     resume=resume, force=force, meta=meta, progress=run.progress, report=run)
    except KeyboardInterrupt:
        part = output + archive.PART_SUFFIX
        kept = f"; partial archive kept in {part} (--resume continues it)" if os.path.exists(part) else ""
        run.error(f"{output}: interrupted{kept}")
        raise SystemExit(130)
    src = 0
    for it in items:
        try:
            src += os.path.getsize(it.path)
        except OSError:
            pass
    rate = (res.frames - res.resumed) / res.seconds if res.seconds > 0 else 0.0
    ratio = f" ({src / res.bytes:.1f}x)" if src else ""
    resumed = f", {res.resumed} resumed" if res.resumed else ""
    run.info(f"{output}: {res.frames} frames{resumed}, {human(src)} -> {human(res.bytes)} bytes{ratio}, {codec}, "
             f"{rate:.1f} scans/s")
    if res.failed:
        run.error(f"{output}: {len(res.failed)} input(s) left out (see above)")


# --------------------------------------------------------------------------- decompress
def decompress_archive(run: Run, path, output, fmt, force, frames, merge, voxel, poses, calib) -> None:
    from reccodec import batch as archive

    root = path[: -len(REC_SUFFIX)] if path.endswith(REC_SUFFIX) else path + ".d"
    if merge:
        out = output or root + ".map.pcd"
        pts, bad = archive.merge(path, out, voxel=voxel, frames=frames, poses=poses, calib=calib, fmt=fmt,
                                 force=force, progress=run.progress, report=run)
        how = f", voxel {voxel:g} m" if voxel else ""
        run.info(f"{path}: merged map of {human(len(pts))} points{how} -> {out}"
                 + (f" ({len(bad)} bad frame(s) left out)" if bad else ""))
    else:
        from reccodec.errors import RecError
        from reccodec.formats import FORMATS

        outdir = output or root
        if os.path.exists(outdir) and not os.path.isdir(outdir):
            raise RecError(f"{outdir}: exists and is not a directory (archives extract to a directory)")
        suffixes = {x for f in FORMATS.values() for x in f.suffixes} | {REC_SUFFIX}
        if not os.path.isdir(outdir) and os.path.splitext(outdir)[1].lower() in suffixes:
            raise RecError(f"{path}: is an archive; its frames extract to a directory (-o DIR), "
                           f"or into one map with --merge -o {outdir}")
        n, bad = archive.extract(path, outdir, frames=frames, fmt=fmt, force=force, progress=run.progress, report=run)
        run.info(f"{path}: {n} frame(s) -> {outdir}/" + (f" ({len(bad)} bad frame(s) skipped)" if bad else ""))


# --------------------------------------------------------------------------- test
def test_archive(run: Run, path: str) -> None:
    """Decode every frame of an archive; report each bad one by index."""
    from reccodec.api import decompress
    from reccodec.container import RecFile
    from reccodec.errors import RecError

    with RecFile.open(path, recover=True) as ar:
        if ar.problem:
            run.error(f"{path}: {ar.problem}; {len(ar)} frames found by walking the file")
        bad, n = [], 0
        for i in range(len(ar)):
            try:
                try:
                    n += len(decompress(ar.read_frame(i)))
                except RecError as exc:
                    raise type(exc)(f"frame {i}: {one_line(exc)}") from None
            except RecError as exc:
                bad.append(i)
                run.error(f"{path}: {one_line(exc)}")
        if not bad and not ar.problem:
            run.info(f"{path}: OK ({len(ar)} frame{'s' if len(ar) != 1 else ''}, {human(n)} points)")
        elif bad:
            run.info(f"{path}: {len(bad)} of {len(ar)} frames bad ({', '.join(map(str, bad[:20]))}"
                     f"{', …' if len(bad) > 20 else ''}); the others decode")


# --------------------------------------------------------------------------- list
def _row(i: int, e: dict, status: str | None) -> dict:
    pose = e.get("pose")
    t = [pose[3], pose[7], pose[11]] if isinstance(pose, list) and len(pose) == 16 else None
    r = {"index": i, "offset": e["offset"], "bytes": e["length"], "timestamp": e.get("timestamp"),
         "translation": t, "codec": e.get("codec"), "points": e.get("points"), "kept": e.get("kept"),
         "frame": e.get("frame"), "name": e.get("name"), "header_bytes": e.get("header_length"),
         "latent_in": e.get("latent_in")}
    for k in ("stamp_ns", "frame_id", "topic"):  # frames from a ROS bag
        if e.get(k) is not None:
            r[k] = e[k]
    if status is not None:
        r["checksum"] = status
    return r


@click.command("list")
@click.argument("files", nargs=-1, required=True)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option("--check", is_flag=True, help="Verify every frame's checksums (reads the payloads).")
@click.option("-q", "--quiet", is_flag=True, help="Only print errors.")
@click.option("-v", "--verbose", count=True, help="Print more detail.")
def list_cmd(files, as_json, check, quiet, verbose):
    """List the frames of .rec archives: offset, size, time, pose, codec, points."""
    run = Run(quiet, verbose)
    records = []

    def one(path):
        from reccodec.container import RecFile

        with RecFile.open(path, recover=check) as ar:
            if ar.problem:
                run.error(f"{path}: {ar.problem}; {len(ar)} frames found by walking the file")
            rows = []
            for i, e in enumerate(ar.entries):
                status = ar.check(i) if check else None
                if status not in (None, "ok"):
                    run.error(f"{path}: {status}")
                    status = "bad"
                rows.append(_row(i, e, status))
            rec = {"file": path, "bytes": ar.size, "frames": rows, "meta": ar.meta, "indexed": ar.indexed}
        records.append(rec)
        if not as_json:
            _print_table(rec, check)

    for path in files:
        guard(run, path, one, path)
    if as_json:
        click.echo(json.dumps(records[0] if len(files) == 1 and records else records, indent=2))
    run.exit()


def _print_table(rec: dict, check: bool) -> None:
    rows = rec["frames"]
    meta = rec["meta"]
    extra = ", ".join(f"{k} {meta[k]}" for k in ("sequence", "codec", "sensor") if meta.get(k) is not None)
    kind = "archive" if rec["indexed"] or len(rows) != 1 else "single frame"
    click.echo(f"{rec['file']}: {len(rows)} frame{'s' if len(rows) != 1 else ''} ({kind}), "
               f"{human(rec['bytes'])} bytes" + (f", {extra}" if extra else ""))
    head = f"{'index':>6} {'offset':>12} {'bytes':>9} {'time s':>9} {'x':>9} {'y':>9} {'z':>8}  {'codec':<7}{'points':>9}  name"
    if check:
        head += "  check"
    click.echo(head)
    for r in rows:
        t = r["translation"]
        xyz = "".join(f" {v:>9.2f}" for v in t[:2]) + f" {t[2]:>8.2f}" if t else f" {'-':>9} {'-':>9} {'-':>8}"
        ts = f"{r['timestamp']:>9.3f}" if isinstance(r["timestamp"], (int, float)) else f"{'-':>9}"
        line = (f"{r['index']:>6} {r['offset']:>12} {r['bytes']:>9} {ts}{xyz}  {str(r['codec']):<7}"
                f"{r['points'] if r['points'] is not None else '-':>9}  {r['name'] or '-'}")
        if check:
            line += f"  {r['checksum']}"
        click.echo(line)

"""``reccodec view``: a PNG picture of a `.rec` frame or archive (drawing: reccodec.eval.view)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import click

from .common import REC_SUFFIX, Run, atomic_write_bytes, check_target, guard, read_input_bytes

PNG_SUFFIX = ".png"


@click.command("view")
@click.argument("file")
@click.option("-o", "--output", default=None, help="PNG to write (default: FILE with .rec replaced by .png).")
@click.option("-f", "--force", is_flag=True, help="Overwrite an existing output.")
@click.option("--open", "open_viewer", is_flag=True, help="Show the picture with the system viewer afterwards.")
@click.option("--extent", type=float, default=60.0, show_default=True,
              help="Bird's-eye views reach this many metres around the sensor (the trajectory, for archives).")
@click.option("--voxel", type=float, default=0.5, show_default=True, help="Archive map: voxel size in metres.")
@click.option("--map-frames", type=int, default=None,
              help="Archive map: frames decoded at most, every k-th one (default 12).")
@click.option("--color", type=click.Choice(["height", "density"]), default="height", show_default=True,
              help="Archive map colour.")
@click.option("--loops", "max_queries", type=int, default=None,
              help="Loop closures: frames searched at most, every k-th one (default 6; 0: no search).")
@click.option("--loop-every", type=int, default=None, help="Loop closures: search every k-th frame (overrides --loops).")
@click.option("--loop-gap", type=int, default=30, show_default=True,
              help="Loop closures: frames between a frame and its match at least.")
@click.option("--loop-score", type=float, default=0.75, show_default=True,
              help="Loop closures: the score ĉ a match needs at least.")
@click.option("--dpi", type=int, default=100, show_default=True, help="Pixels per inch of the PNG.")
@click.option("-q", "--quiet", is_flag=True, help="Only print errors.")
@click.option("-v", "--verbose", count=True, help="More detail (repeatable).")
def view_cmd(file, output, force, open_viewer, extent, voxel, map_frames, color, max_queries, loop_every, loop_gap,
             loop_score, dpi, quiet, verbose):
    """Draw FILE (.rec) as a PNG.

    A frame: its range image coloured by range, and a bird's-eye view coloured by intensity (by
    height without one), with its codec, sensor, points and bytes. An archive: its frames moved by
    their poses into one map seen from above, the trajectory, and loop closures found by place
    search (for every k-th frame, its best match at least --loop-gap frames away with ĉ ≥
    --loop-score; green where the poses agree within 5 m, magenta where they do not). An archive
    without poses shows its first frame's bird's-eye view. Writes atomically; refuses to
    overwrite without -f.
    """
    run = Run(quiet, verbose)
    for name, v in (("--extent", extent), ("--voxel", voxel), ("--dpi", dpi)):
        if not v > 0:
            raise click.UsageError(f"{name} must be > 0")
    for name, v in (("--map-frames", map_frames), ("--loop-every", loop_every)):
        if v is not None and v < 1:
            raise click.UsageError(f"{name} must be at least 1")
    if (max_queries is not None and max_queries < 0) or loop_gap < 1:
        raise click.UsageError("--loops must be at least 0 and --loop-gap at least 1")
    opts = dict(extent=extent, voxel=voxel, map_frames=map_frames, color=color, max_queries=max_queries,
                every=loop_every, gap=loop_gap, min_score=loop_score, dpi=dpi)
    done: list[str] = []
    guard(run, file, _view, run, file, output, force, opts, done)
    if done and open_viewer:
        _open(run, done[0])
    run.exit()


def default_output(path: str) -> str:
    """FILE.png next to FILE: its .rec suffix replaced (appended to any other name)."""
    base = path[: -len(REC_SUFFIX)] if path.lower().endswith(REC_SUFFIX) else path
    return base + PNG_SUFFIX


def _view(run: Run, path: str, output: str | None, force: bool, opts: dict, done: list) -> None:
    from reccodec.container import is_archive
    from reccodec.errors import RecError
    from reccodec.eval.view import png_bytes

    if output is None:
        if path == "-":
            raise RecError("stdin input needs -o FILE")
        output = default_output(path)
    label = os.path.basename(path)
    t = time.perf_counter()
    detail = None
    if is_archive(path):
        import reccodec

        with reccodec.open(path, recover=True) as a:  # the input is checked before the output
            _check_archive(a)
            check_target(output, force, source=path)
            stats: dict = {}
            fig = _archive_figure(a, label, opts, stats)
        detail = (f"map {stats['map_s']:.2f} s ({stats['frames_merged']} frames), loop search {stats['loops_s']:.2f} s "
                  f"({stats['queries']} frames searched, {stats['loops']} loops)")
    else:
        from reccodec import api
        from reccodec.eval.view import view_frame

        data = read_input_bytes(path)
        cloud = api.decompress(data)
        check_target(output, force, source=path)
        fig = view_frame(cloud, label, nbytes=len(data), extent=opts["extent"])
    png = png_bytes(fig, dpi=opts["dpi"])
    atomic_write_bytes(output, png, force)
    done.append(output)
    took = time.perf_counter() - t
    run.info(f"{path}: -> {output} ({len(png):,} bytes, {took:.2f} s" + (f"; {detail})" if detail else ")"))


def _check_archive(a) -> None:
    """Refuse an archive with a missing index or a frame failing its checks (CRCs, structure),
    as ``decompress`` reports them, before anything is drawn."""
    from reccodec.errors import RecError

    if a.rec.problem:
        raise RecError(f"{a.path}: {a.rec.problem}; {len(a)} frames found by walking the file "
                       "(reccodec decompress recovers them)")
    for i in range(len(a)):
        a.rec.read_frame(i)  # raises "frame i (byte …): why"


def _archive_figure(a, label: str, opts: dict, stats: dict):
    from reccodec.eval.view import LOOP_QUERIES, MAP_FRAMES, view_archive

    return view_archive(a, label, voxel=opts["voxel"], color=opts["color"],
                        max_frames=opts["map_frames"] or MAP_FRAMES, every=opts["every"], gap=opts["gap"],
                        min_score=opts["min_score"],
                        max_queries=LOOP_QUERIES if opts["max_queries"] is None else opts["max_queries"],
                        extent=opts["extent"], stats=stats)


def viewer_command(path: str) -> list[str] | None:
    """The system viewer's command line for ``path``, or None where there is none."""
    if sys.platform == "darwin":
        exe = shutil.which("open")
    elif sys.platform.startswith("win"):
        return None  # os.startfile, below
    else:
        exe = shutil.which("xdg-open")
    return [exe, path] if exe else None


def _open(run: Run, path: str) -> None:
    """Start the system viewer on ``path``; one warning line (and exit 0) where there is none."""
    if sys.platform.startswith("win") and hasattr(os, "startfile"):
        try:
            os.startfile(path)  # noqa: S606
            return
        except OSError as exc:
            click.echo(f"reccodec: warning: {path}: cannot open a viewer ({exc.strerror or exc})", err=True)
            return
    cmd = viewer_command(path)
    if cmd is None:
        click.echo(f"reccodec: warning: {path}: no system viewer found (xdg-open or open); the picture is written",
                   err=True)
        return
    try:
        subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    except OSError as exc:
        click.echo(f"reccodec: warning: {path}: cannot start {cmd[0]} ({exc.strerror or exc})", err=True)

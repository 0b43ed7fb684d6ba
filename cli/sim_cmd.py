"""``reccodec sim``: simulate a loop drive and write it in the KITTI odometry layout."""

from __future__ import annotations

import os
import re
import sys

import click

from reccodec.errors import one_line

from .common import show_progress

_SEQ = re.compile(r"^[0-9A-Za-z_-]{1,16}$")


@click.command("sim")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Dataset root to write.")
@click.option("--scans", type=int, default=200, show_default=True, help="Number of scans (10 Hz).")
@click.option("--seed", type=int, default=0, show_default=True, help="Scene, drive and noise seed.")
@click.option("--sensor", default="kitti-hdl64", show_default=True,
              help="Sensor preset (kitti-hdl64 and hdl64 give the Velodyne HDL-64E).")
@click.option("--sequence", default="00", show_default=True, help="Sequence name (sequences/NAME).")
@click.option("--min-gap", type=float, default=30.0, show_default=True,
              help="Loop summary: a revisit is within 3 m of a frame at least this many seconds earlier.")
@click.option("-T", "--threads", type=int, default=0, show_default=True, help="Raycasting threads (0: all cores).")
@click.option("-f", "--force", is_flag=True, help="Overwrite an existing sequence.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def sim(out, scans, seed, sensor, sequence, min_gap, threads, force, quiet):
    """Simulate SCANS LiDAR scans along a loop drive through a procedural town.

    Writes OUT/sequences/SEQ/velodyne/NNNNNN.bin, OUT/poses/SEQ.txt (camera poses),
    OUT/sequences/SEQ/calib.txt (KITTI 00's) and times.txt; byte-identical for one seed.
    """
    from reccodec.errors import RecError

    if not 1 <= scans <= 1_000_000:
        raise click.ClickException(f"--scans must be between 1 and 1000000, not {scans}")
    if not _SEQ.match(sequence):
        raise click.ClickException(f"--sequence {sequence!r}: use 1-16 letters, digits, '-' or '_'")
    if not min_gap >= 0:
        raise click.ClickException("--min-gap must be >= 0")
    if threads < 0:
        raise click.ClickException("--threads must be >= 0")
    if seed < 0:
        raise click.ClickException("--seed must be >= 0")
    if os.path.exists(out) and not os.path.isdir(out):
        raise click.ClickException(f"{out}: exists and is not a directory")
    from tqdm import tqdm

    from reccodec import sim as simmod

    try:
        beams = simmod.beam_model(sensor)
        simmod.check_target(out, sequence, force)
        with tqdm(total=scans, unit="scan", disable=not show_progress(quiet), file=sys.stderr, leave=False) as bar:
            res = simmod.write_sequence(out, scans, seed=seed, sensor=beams, sequence=sequence, force=force,
                                        nthreads=threads, min_gap=min_gap, progress=bar.update)
    except RecError as exc:
        raise click.ClickException(one_line(exc, joined=True)) from None
    except OSError as exc:
        raise click.ClickException(f"{out}: {exc.strerror or one_line(exc, joined=True)}") from None
    s = res.summary
    seq_dir = os.path.join(out, "sequences", sequence)
    rate = scans / res.scan_seconds if res.scan_seconds > 0 else float("inf")
    click.echo(f"wrote {scans} scan{'s' if scans != 1 else ''} ({beams.name}, {sum(res.points) / scans:.0f} points each) to {seq_dir}")
    click.echo(f"poses: {os.path.join(out, 'poses', sequence + '.txt')} (camera frame, calib Tr of KITTI 00)")
    click.echo(f"scene: {res.triangles} triangles built in {res.build_seconds:.2f} s; "
               f"{rate:.1f} scans/s")
    click.echo(f"drive: {s['length']:.0f} m in {s['duration']:.1f} s"
               + (f"; back within 3 m of its start at frame {s['closes_at']}" if s["closes_at"] is not None else ""))
    line = (f"loops: {s['revisits']} of {s['frames']} frames revisit a place within {s['radius']:g} m of a frame "
            f">= {s['min_gap']:g} s earlier ({s['opposite']} in the opposite direction)")
    if s["duration"] < s["min_gap"]:
        line += f"; the drive is shorter than {s['min_gap']:g} s (more --scans or a smaller --min-gap)"
    click.echo(line)

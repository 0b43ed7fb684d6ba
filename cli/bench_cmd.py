"""``reccodec bench``: rate–distortion benchmark against classical baselines."""

from __future__ import annotations

import click

from .common import show_progress


@click.command("bench")
@click.argument("files", nargs=-1, required=True)
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Output folder (created).")
@click.option("--scans", type=click.IntRange(min=1), default=None, help="Use only the first N scans (sorted by path).")
@click.option("--codecs", default=None, help="Comma-separated families, codec names or patterns (default: all).")
@click.option("--no-ssim", is_flag=True, help="Skip PointSSIM (much faster).")
@click.option("--sensor", default="kitti-hdl64", show_default=True, help="Sensor preset of the range-image codecs.")
@click.option("--repeats", type=click.IntRange(min=1), default=3, show_default=True, help="Timed calls per measurement (median).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar or notes.")
def bench_cmd(files, out_dir, scans, codecs, no_ssim, sensor, repeats, quiet):
    """Benchmark codecs on point files or directories (searched recursively).

    Writes results.json, results.md and rate–distortion plots to --out.
    """
    from reccodec.threads import one_thread_env

    # one thread, set before numpy/open3d/torch load (OpenMP and BLAS read the env at load time)
    with one_thread_env():
        from reccodec.eval.bench import single_threaded
        from reccodec.codecs import codec_ids

        learned = "recnet" in codec_ids() and (codecs is None or "recnet" in codecs)
        with single_threaded(import_torch=learned):
            _bench(files, out_dir, scans, codecs, no_ssim, sensor, repeats, quiet)


def _bench(files, out_dir, scans, codecs, no_ssim, sensor, repeats, quiet):
    from reccodec.eval.baselines import bench_codecs
    from reccodec.eval.bench import bench_config, collect_inputs, run_bench, table2_note, write_outputs
    from reccodec.errors import RecError
    from reccodec.eval.metrics import KITTI_PEAK
    from reccodec.sensor import get_sensor

    notes: list[str] = []

    def note(msg: str) -> None:
        notes.append(msg)
        if not quiet:
            click.echo(f"reccodec bench: note: {msg}", err=True)

    try:
        sens = get_sensor(sensor)
    except RecError as exc:
        raise click.BadParameter(str(exc), param_hint="--sensor") from None
    try:
        inputs = collect_inputs(files)
    except FileNotFoundError as exc:
        raise click.BadParameter(str(exc), param_hint="FILES") from None
    if not inputs:
        raise click.UsageError("no point files found in the given inputs")
    if scans is not None:
        inputs = inputs[:scans]
    names = None if codecs is None else [c for c in codecs.split(",") if c.strip()]
    try:
        chosen = bench_codecs(names, sensor=sens, note=note)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--codecs") from None
    msg = table2_note(chosen)
    if msg:
        note(msg)
    if not chosen:
        raise click.UsageError("no codec available to benchmark")
    try:
        records, scans_info, chosen = run_bench(
            inputs, chosen, sensor=sens, ssim=not no_ssim, repeats=repeats, progress=show_progress(quiet), note=note
        )
    except RecError as exc:
        raise click.ClickException(str(exc)) from None
    if not chosen:
        raise click.ClickException("every selected codec failed; nothing to report")
    config = bench_config(
        sens, ssim=not no_ssim, tau=0.5, peak=KITTI_PEAK, repeats=repeats, codecs=chosen, scans=scans_info, notes=notes
    )
    paths = write_outputs(out_dir, records, config, note)
    if not quiet:
        click.echo(f"wrote {paths['json']}, {paths['markdown']} and {len(paths['plots'])} plot(s)", err=True)

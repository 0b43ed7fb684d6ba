"""``reccodec eval-pr``: place-recognition evaluation of RecNet and Scan Context on a KITTI-layout drive."""

from __future__ import annotations

import json
import sys

import click

from reccodec.errors import one_line

from .common import EXIT_ERROR, show_progress


def _fmt(v, nd=3):
    return "-" if v is None else f"{v:.{nd}f}"


@click.command("eval-pr")
@click.argument("root", metavar="DIR_KITTI_LAYOUT")
@click.option("--protocol", "protocols", type=click.Choice(["paper", "logg3d", "ot", "all"]), multiple=True,
              default=("all",), show_default=True, help="Protocol(s); repeatable.")
@click.option("--sequence", default="00", show_default=True, help="Sequence (sequences/NAME).")
@click.option("--out", "out_dir", default=None, type=click.Path(file_okay=False),
              help="Write placerec.json, pr_<protocol>.png, pairs.png (and the latent cache) here.")
@click.option("--prefilter", type=int, default=48, show_default=True,
              help="Candidates per query reranked by the tail (0: score every candidate).")
@click.option("--rolls", type=int, default=8, show_default=True, help="Yaw rolls per query (1: no yaw search).")
@click.option("--latent-bits", type=click.Choice(["16", "8", "6", "4"]), default=None,
              help="Database latents packed at this precision (float16 or per-channel integers) instead of the prior.")
@click.option("--rate", type=click.Choice(["1", "2", "3", "4", "5"]), default=None,
              help="Database latents coded with the latent prior at this rate (default 3: what .rec files store).")
@click.option("--tail", type=click.Choice(["latest", "model"]), default="latest", show_default=True,
              help="Similarity tail: the newest retrained tail shipped for the model, or the model's own.")
@click.option("--map-seconds", type=float, default=170.0, show_default=True, help="paper: length of the map.")
@click.option("--exclude-seconds", type=float, default=30.0, show_default=True,
              help="logg3d: candidates must be this much older than the query.")
@click.option("--exclude-frames", type=int, default=100, show_default=True,
              help="ot: candidates must be this many frames older than the query.")
@click.option("--threshold", type=float, default=0.75, show_default=True,
              help="RecNet operating point ĉ ≥ threshold (the paper's 0.75 ≈ 3 m).")
@click.option("--no-pairs", is_flag=True, help="Skip the known-pairs report.")
@click.option("--cache", "cache_dir", default=None, type=click.Path(file_okay=False),
              help="Latent cache directory (default OUT/cache; none without --out).")
@click.option("--json", "as_json", is_flag=True, help="Print the JSON report on stdout.")
@click.option("-q", "--quiet", is_flag=True, help="No progress messages.")
def evalpr_cmd(root, protocols, sequence, out_dir, prefilter, rolls, latent_bits, rate, tail, map_seconds, exclude_seconds,
               exclude_frames, threshold, no_pairs, cache_dir, as_json, quiet):
    """Evaluate place recognition on DIR_KITTI_LAYOUT (real or simulated, with poses).

    Reports F1max, R@1 and R@1 % for RecNet (tail ĉ, yaw search) and the Scan Context
    baseline under the paper, LoGG3D-Net and OverlapTransformer protocols, plus score
    distributions and AUC of known pairs (consecutive scans ≤ 3 m vs scans > 20 m apart).
    """
    from reccodec.errors import RecError
    from reccodec.api import DESCRIPTOR_RATE
    from reccodec.eval.placerec import PROTOCOLS, run_eval

    protos = PROTOCOLS if "all" in protocols else tuple(dict.fromkeys(protocols))
    if latent_bits and rate:
        click.echo("reccodec: --latent-bits and --rate cannot be combined", err=True)
        sys.exit(EXIT_ERROR)
    if prefilter < 0 or not 1 <= rolls <= 64:
        click.echo("reccodec: --prefilter must be >= 0 and --rolls between 1 and 64", err=True)
        sys.exit(EXIT_ERROR)
    if not (map_seconds >= 0 and exclude_seconds >= 0 and exclude_frames >= 0 and 0 <= threshold <= 1):
        click.echo("reccodec: --map-seconds, --exclude-* must be >= 0 and --threshold in [0, 1]", err=True)
        sys.exit(EXIT_ERROR)

    def log(msg):
        if not quiet:
            click.echo(msg, err=True)

    from tqdm import tqdm

    try:
        with tqdm(unit="scan", disable=not show_progress(quiet), file=sys.stderr, leave=False, desc="encode") as bar:
            rep = run_eval(root, sequence, protos, out_dir, prefilter=prefilter or None, rolls=rolls,
                           bits=int(latent_bits) if latent_bits else 6,
                           rate=int(rate) if rate else (None if latent_bits else DESCRIPTOR_RATE), tail=None if tail == "model" else "latest", map_seconds=map_seconds, exclude_seconds=exclude_seconds,
                           exclude_frames=exclude_frames, threshold=threshold, cache_dir=cache_dir,
                           pairs=not no_pairs, progress=bar.update, log=log)
    except RecError as exc:
        click.echo(f"reccodec: {one_line(exc)}", err=True)
        sys.exit(EXIT_ERROR)
    except OSError as exc:
        click.echo(f"reccodec: {exc.filename or root}: {exc.strerror or one_line(exc)}", err=True)
        sys.exit(EXIT_ERROR)
    if as_json:
        for entry in rep["protocols"].values():
            for m in entry.values():
                if isinstance(m, dict):
                    m.pop("pr", None)
        click.echo(json.dumps(rep, indent=1, default=float))
        return
    click.echo(f"{rep['scans']} scans, {rep['duration_s']:.1f} s, model {rep['model']['id']} "
               f"({rep['model']['sha256'][:12]})")
    click.echo(f"{'protocol':8s} {'method':12s} {'queries':>7s} {'revisit':>7s} {'F1max':>6s} {'R@1':>6s} "
               f"{'R@1%':>6s} {'yaw_err':>7s}")
    for p, e in rep["protocols"].items():
        for name in [k for k in ("recnet", "recnet+place", "place", "scancontext") if k in e]:
            m = e[name]
            click.echo(f"{p:8s} {name:12s} {m['n_queries']:7d} {m['n_revisit']:7d} {_fmt(m['f1max']):>6s} "
                       f"{_fmt(m['r1']):>6s} {_fmt(m['r1pct']):>6s} {_fmt(m.get('yaw_error_deg_median'), 1):>7s}")
        if not e["n_revisit"]:
            click.echo(f"{'':8s} ({e['recnet'].get('note', 'no revisits')})")
        for name in [k for k in ("recnet", "recnet+place", "place") if k in e]:
            thr = e[name].get("at_threshold")
            if thr and e["n_revisit"]:
                click.echo(f"{'':8s} {name} at ĉ >= {thr['threshold']:g}: precision {thr['precision']:.3f}, "
                           f"recall {thr['recall']:.3f}")
    pr = rep.get("pairs")
    if pr and "recnet" in pr:
        click.echo(f"pairs: {pr['n_pos']} positives (consecutive, median {pr['pos_distance_m']['median']:.2f} m), "
                   f"{pr['n_neg']} negatives (> 20 m)")
        for name in [k for k in ("recnet", "recnet+place", "scancontext") if k in pr]:
            m = pr[name]
            line = (f"  {name:12s} AUC {_fmt(m['auc'])}  positives median {m['pos']['median']:.3f}  "
                    f"negatives median {m['neg']['median']:.3f} (p95 {m['neg']['p95']:.3f})")
            if "auc_cross_segment" in m:
                line += (f"; other-segment negatives ({pr['n_neg_cross_segment']}): AUC "
                         f"{_fmt(m['auc_cross_segment'])}, p95 {m['neg_cross_segment']['p95']:.3f}")
            click.echo(line)
    if out_dir:
        click.echo(f"wrote {out_dir}/placerec.json")

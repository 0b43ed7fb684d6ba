"""reccodec train: fit RecNet on KITTI-layout drives (real or simulated)."""

from __future__ import annotations

import json

import click

from .common import show_progress


@click.command("train")
@click.option("--data", "data", multiple=True, required=True, help="KITTI-layout root (repeatable).")
@click.option("--out", required=True, help="Checkpoint path (written atomically, resumable).")
@click.option("--steps", type=int, default=None, help="Optimizer steps (default 2000).")
@click.option("--epochs", type=float, default=None, help="Alternative to --steps: passes over the training scans.")
@click.option("--batch", type=int, default=8, show_default=True, help="Pairs per step.")
@click.option("--lr", type=float, default=1e-3, show_default=True)
@click.option("--alpha", type=float, default=0.5, show_default=True, help="Weight of the place-recognition loss.")
@click.option("--m", "m", type=float, default=10.0, show_default=True, help="Distance scale of C = exp(-d/m), metres.")
@click.option("--grad-weight", type=click.FloatRange(min=0), default=1.0, show_default=True,
              help="Weight of the range-gradient term L_d in L_rec (0: L_MSE only, the paper's Table II variant).")
@click.option("--range-loss", type=click.Choice(["mse", "l1", "metric"]), default="mse", show_default=True,
              help="Range term of L_rec: squared log-range error (the paper's), absolute error, or squared plus clipped metres.")
@click.option("--sensor", default="kitti-hdl64", show_default=True)
@click.option("--variant", type=click.Choice(["kitti", "mini", "mini-wide", "mini-fine"]), default=None, help="Model variant (default from sensor rows).")
@click.option("--holdout", default="00:80-100,198,199", show_default=True, help="Frames never trained on, SEQ:a-b,c;...")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--threads", type=int, default=2, show_default=True, help="torch CPU threads.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda.")
@click.option("--resume", default=None, help="Continue from this checkpoint.")
@click.option("--init", "init", default=None, help="Start from this checkpoint's weights (fresh optimizer).")
@click.option("--val-every", type=int, default=500, show_default=True)
def train_cmd(data, out, steps, epochs, batch, lr, alpha, m, grad_weight, range_loss, sensor, variant, holdout, seed, threads, device, resume, init, val_every):
    """Train RecNet; progress with tqdm, validation on held-out frames, checkpoints to --out."""
    from tqdm import tqdm

    from reccodec.sensor import get_sensor
    from reccodec.learn.train import TrainConfig, train

    s = get_sensor(sensor)
    if variant is None:
        variant = "mini" if s.height == 32 else "kitti"
    if steps is None:
        steps = 2000
        if epochs is not None:
            steps = -1  # resolved after the pool is loaded
    cfg = TrainConfig(data=list(data), out=out, sensor=sensor, variant=variant, steps=steps, batch=batch, lr=lr,
                      alpha=alpha, m=m, grad_weight=grad_weight, range_loss=range_loss, seed=seed, threads=threads, holdout=holdout, device=device,
                      resume=resume, init=init, val_every=val_every, epochs=epochs)
    tty = show_progress(False)
    bar = tqdm(total=None, unit="step", dynamic_ncols=True, disable=not tty)

    def progress(step, total, loss, lpr):
        if not tty:  # a log: one line every 100 steps
            if step % 100 == 0 or step == total:
                click.echo(f"step {step}/{total} loss {loss:.4f} l_pr {lpr:.4f}", err=True)
            return
        if bar.total != total:
            bar.total = total
        bar.n = step
        bar.set_postfix(loss=f"{loss:.4f}", l_pr=f"{lpr:.4f}", refresh=False)
        bar.update(0)

    res = train(cfg, progress=progress)
    bar.close()
    click.echo(json.dumps({k: v for k, v in res.items() if k != "config"} | {"config": res["config"]}, indent=1))

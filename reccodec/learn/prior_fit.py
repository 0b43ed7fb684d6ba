"""Fit a latent prior (:mod:`reccodec.codecs.recnet.prior`) and calibrate the decoder's validity threshold.

    python -m reccodec.learn.prior_fit --model recnet-kitti-v1 --id prior-recnet-kitti-v1-a \\
        --fit SIM:31 --fit SIM:32 --calib SIM:33

``--fit`` sequences give the training latents (σ and the pmf tables); ``--calib`` sequences,
never seen by the RecNet training, give the per-row validity thresholds: for image row v,
t_v minimises FP_v + w·FN_v (false returns plus w times missed returns, w = 0.8 by default so
that both kinds fall on the calibration frames) over a 0.1-spaced grid.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

__all__ = ["encode_sequences", "calibrate_rows", "validity_rates", "main"]

GRID = np.round(np.arange(-3.0, 4.0001, 0.1), 1)


def encode_sequences(specs, model) -> tuple[np.ndarray, np.ndarray]:
    """(latents N×C×W float32, occupied masks N×H×W) of ROOT:SEQ specs."""
    from .datasets import KittiSequence
    from ..projection import project

    lats, masks = [], []
    for spec in specs:
        root, _, seq = spec.rpartition(":")
        for scan in KittiSequence(root, seq):
            img = project(scan.points[:, :3], model.sensor).range
            lats.append(model.encode(img))
            masks.append(img > 0)
    return np.stack(lats), np.stack(masks)


def decoder_logits(model, latents) -> np.ndarray:
    """Validity logits N×H×W of the numpy decoder."""
    return np.stack([model.engine._run("decoder", np.asarray(z, np.float32)[:, None, :])[1] for z in latents])


def calibrate_rows(valid: np.ndarray, logits: np.ndarray, weight: float = 0.8) -> np.ndarray:
    """Per-row thresholds minimising false returns + ``weight``·missed returns (H float32)."""
    H = valid.shape[1]
    out = np.zeros(H, np.float32)
    for r in range(H):
        v, lg = valid[:, r].ravel(), logits[:, r].ravel()
        cost = [np.count_nonzero((lg > g) & ~v) + weight * np.count_nonzero((lg <= g) & v) for g in GRID]
        out[r] = GRID[int(np.argmin(cost))]
    return out


def validity_rates(valid: np.ndarray, logits: np.ndarray, thr) -> dict:
    """Per-scan means: predicted returns, false returns, missed returns and their rates."""
    t = np.asarray(thr, np.float32)
    pred = logits > (t.reshape(1, -1, 1) if t.ndim else t)
    n = len(valid)
    fp, fn = np.count_nonzero(pred & ~valid), np.count_nonzero(~pred & valid)
    return {"occupied": np.count_nonzero(valid) / n, "predicted": np.count_nonzero(pred) / n,
            "false": fp / n, "missed": fn / n,
            "false_rate": fp / max(1, np.count_nonzero(~valid)), "missed_rate": fn / max(1, np.count_nonzero(valid))}


def main(argv=None) -> None:
    from ..codecs.recnet.engine import load_model
    from ..codecs.recnet.prior import fit_prior, load_prior, save_prior

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="recnet-kitti-v1")
    ap.add_argument("--id", required=True, help="prior id, prior-<name>")
    ap.add_argument("--fit", action="append", required=True, help="ROOT:SEQUENCE of training scans")
    ap.add_argument("--calib", action="append", default=[], help="ROOT:SEQUENCE of calibration scans")
    ap.add_argument("--weight", type=float, default=0.8)
    ap.add_argument("--out", default=None, help="directory (default: the package's weights)")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    model = load_model(a.model)
    z, _ = encode_sequences(a.fit, model)
    meta = {"fit": a.fit, "calib": a.calib, "weight": a.weight}
    if a.calib:
        zc, vc = encode_sequences(a.calib, model)
        lc = decoder_logits(model, zc)
        thr = calibrate_rows(vc, lc, a.weight)
        meta["valid_logit"] = [float(v) for v in thr]
        meta["calib_rates"] = {"before": validity_rates(vc, lc, 0.0), "after": validity_rates(vc, lc, thr)}
    arrays = fit_prior(z, model, meta=meta)
    path = save_prior(arrays, a.id, a.out)
    print(f"{path} ({path.stat().st_size} bytes, {len(z)} training latents, {time.perf_counter() - t0:.0f} s)")
    if a.out is None:
        pr = load_prior(a.id)
        print(json.dumps(pr.meta.get("calib_rates", {}), indent=1))


if __name__ == "__main__":
    main()

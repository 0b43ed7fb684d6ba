"""Fit the fused place score of :mod:`reccodec.search.place` on validation drives.

    python -m reccodec.learn.place_fit --drive runs/sim915 [--drive ...]

For every query of the paper, LoGG3D and OT protocols (``eval-pr`` with ``--map-seconds 20``)
the candidates are those a search with place codes reranks: the latent prefilter's best 48 and
the place code's 100 nearest ring keys. The latent weight w is chosen by the mean F1max over
the protocols (grid ``--weights``); then (a, b) of ĉ = σ(a·f + b) by least squares against
exp(−d / 10 m) (the place loss's target, as for the descriptor tail), and (a₀, b₀) likewise for
the place similarity alone over its 100 ring-key candidates. Prints the constants to store in
``reccodec/search/place.py``.
"""

from __future__ import annotations

import argparse

import numpy as np


def _collect(root: str, prefilter: int = 48):
    """Distances, protocol masks, place similarity and descriptor cosine of every reranked pair,
    and per protocol the fused and the place-only candidates, exactly as ``eval-pr`` ranks them."""
    from ..codecs.recnet.engine import model_for_sensor
    from ..eval import placerec as P
    from ..sensor import get_sensor

    model = model_for_sensor(get_sensor("kitti-hdl64"))
    model.use_tail("latest")
    enc = P.encode_sequence(root, "00", model, 8, 6, None, None, 3)
    places = P.stored_places(enc.sc)
    pos = enc.poses[:, :3, 3]
    D = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    masks = {p: P.protocol_mask(p, enc.times, enc.frames, 20.0, 30.0, 100) for p in P.PROTOCOLS}
    _, _, _, _, (fused, _, _, sim, cos) = P.recnet_matrices(enc, model, masks, prefilter, places=places)
    place_only, _ = P.place_matrices(places, masks)
    fused_c = {p: m > -2.0 for p, m in fused.items()}  # reranked: ĉ ∈ [0, 1]; the rest pf − 4 or −inf
    place_c = {p: np.isfinite(m) for p, m in place_only.items()}
    return D, masks, sim, cos, fused_c, place_c


def main(argv=None) -> int:
    from ..eval import placerec as P
    from .train_head import fit_calibration

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drive", action="append", required=True, help="KITTI-layout drive with poses")
    ap.add_argument("--weights", default="0,0.05,0.1,0.15,0.2,0.3")
    args = ap.parse_args(argv)
    runs = [_collect(r) for r in args.drive]
    best = None
    for w in [float(v) for v in args.weights.split(",")]:
        f1 = []
        for D, masks, sim, cos, fc, _ in runs:
            for p in P.PROTOCOLS:
                lg = p == "logg3d"
                S = np.where(fc[p], sim + w * np.nan_to_num(cos), -10.0)
                f1.append(P.evaluate_matrix(S, D, masks[p], 3.0, 20.0 if lg else None, lg, None, False)["f1max"] or 0)
        print(f"w {w:g}: F1max " + " ".join(f"{v:.3f}" for v in f1) + f"  mean {np.mean(f1):.4f}")
        if best is None or np.mean(f1) > best[1]:
            best = (w, float(np.mean(f1)))
    w = best[0]
    fx, dx, px, pd = [], [], [], []
    for D, masks, sim, cos, fc, pc in runs:
        anyf = np.logical_or.reduce([fc[p] for p in P.PROTOCOLS])
        anyp = np.logical_or.reduce([pc[p] for p in P.PROTOCOLS])
        fx.append(sim[anyf] + w * cos[anyf])
        dx.append(D[anyf])
        px.append(sim[anyp])
        pd.append(D[anyp])
    a, b = fit_calibration(np.concatenate(fx), np.concatenate(dx))
    a0, b0 = fit_calibration(np.concatenate(px), np.concatenate(pd))
    print(f"LATENT_WEIGHT = {w:g}\nFUSED_AB = ({a:.4f}, {b:.4f})\nPLACE_AB = ({a0:.4f}, {b0:.4f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Retrieval training of a learned descriptor tail on a frozen encoder (cached latents).

The encoder, the codec and every stored latent stay as shipped. A
:class:`~reccodec.learn.model.DescriptorHead` H learns a global descriptor of the latent β, and
the shipped tail scores two latents by ĉ = σ(a·⟨H(β1), H(β2)⟩ + b)
(:class:`~reccodec.learn.model.DescriptorTail`). Training follows the query path of
:mod:`reccodec.search.retrieve`:

* data: KITTI-layout drives with poses, encoded by :func:`reccodec.eval.placerec.encode_sequence`
  (database latents coded by the latent prior at the default rate, as recnet files store
  them, and each scan's query latents at 8 yaw rolls of its range image);
* a query's similarity to an entry is the maximum over its rolls of the descriptor cosine;
* per step, anchors (half of them with a revisit: a scan ≥ ``gap`` s away within 3 m) are
  scored against a bank of the drive's scans: their positives, hard negatives (the nearest
  beyond ``neg`` m by the current descriptors, refreshed every ``mine_every`` steps) and
  random ones; the database side is the stored latent or, as augmentation, another roll or
  the latent of the scan thinned to every k-th point (:func:`sparse_latents`);
* loss: multi-positive InfoNCE at temperature τ, positives ≤ 3 m, entries between 3 m and
  ``neg`` m ignored.

Afterwards (a, b) are fitted so that ĉ tracks the place loss's target exp(−d/m) over the
top candidates of the training queries (so the paper's operating point ĉ = 0.75 ≈ 3 m holds).
Checkpoints (head, optimizer, step, RNG) allow exact resumes.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["HeadConfig", "load_drive", "drive_scores", "train_head", "calibrate", "export_head"]

POS_M = 3.0


@dataclass
class HeadConfig:
    drives: list[str]  # KITTI-layout roots (sequence 00) for training
    val: list[str]  # roots for validation (never the evaluation seeds)
    out: str
    cache: str
    steps: int = 1200
    batch: int = 32  # anchors per step
    hard: int = 4  # hard negatives per anchor
    rand: int = 128  # random bank entries per step
    neg: float = 8.0  # metres beyond which an entry is a negative
    gap: float = 10.0  # seconds between an anchor and its revisit positives
    tau: float = 0.05
    lr: float = 1e-3
    hidden: int = 256
    dim: int = 256
    kernel: int = 3
    drop: float = 0.1  # input dropout (training only)
    dbroll: float = 0.5  # share of bank entries taken at another roll
    noise: float = 0.02  # latent noise on the bank, in channel standard deviations
    sparse: float = 0.0  # share of bank entries taken from the thinned scans (:func:`sparse_latents`)
    mine_every: int = 50
    val_every: int = 150
    m: float = 10.0
    seed: int = 0
    log: list = field(default_factory=list)


def load_drive(root: str, model, cache: str) -> dict:
    """Encoded drive (cached): database latents, roll latents, positions, times, frames."""
    from ..eval.placerec import encode_sequence

    e = encode_sequence(root, "00", model, 8, 6, cache, None, 3)
    return {"db": e.latents.astype(np.float32), "rolls": e.rolls, "pos": e.poses[:, :3, 3].astype(np.float64),
            "times": np.asarray(e.times, np.float64), "frames": np.asarray(e.frames), "sc": e.sc, "root": root}


def sparse_latents(root: str, model, cache: str) -> np.ndarray:
    """Database latents (prior-coded at rate 3) of every scan of a drive thinned to every k-th
    point, k = 2..6 by scan index (cached): the density augmentation of the bank."""
    from ..codecs.recnet.pack import unpack_latent
    from ..codecs.recnet.prior import pack_prior_latent, prior_for_model
    from ..projection import project
    from ..search.retrieve import encode_query
    from .datasets import KittiSequence

    path = os.path.join(cache, f"sparse-{_name(root)}-{model.sha256[:8]}.npz")
    if os.path.exists(path):
        with np.load(path) as z:
            return z["db"]
    prior = prior_for_model(model)
    out = []
    for i, scan in enumerate(KittiSequence(root, "00")):
        k = 2 + (7 * i) % 5
        z = encode_query(model, project(scan.points[i % k :: k, :3], model.sensor).range, 1).latents[0]
        out.append(unpack_latent(*pack_prior_latent(z, prior, 3)))
    db = np.stack(out).astype(np.float32)
    os.makedirs(cache, exist_ok=True)
    np.savez(path + ".tmp.npz", db=db)
    os.replace(path + ".tmp.npz", path)
    return db


def _embed(head, z, chunk: int = 512) -> np.ndarray:
    import torch

    out = []
    with torch.inference_mode():
        for s in range(0, len(z), chunk):
            out.append(head(torch.from_numpy(np.asarray(z[s : s + chunk], np.float32))).numpy())
    return np.concatenate(out)


def drive_scores(head, drive: dict) -> np.ndarray:
    """N×N descriptor cosines of every scan's rolls (max over rolls) to every stored latent."""
    n, r = drive["rolls"].shape[:2]
    e = _embed(head, drive["db"])
    q = _embed(head, drive["rolls"].reshape(n * r, *drive["rolls"].shape[2:])).reshape(n, r, -1)
    return np.einsum("nrd,md->nrm", q, e).max(axis=1)


def evaluate_drive(S: np.ndarray, drive: dict, map_seconds: float = 20.0) -> dict:
    """(F1max, R@1) per protocol of a score matrix on one drive."""
    from ..eval.placerec import NEG_RADIUS, PROTOCOLS, evaluate_matrix, protocol_mask

    D = np.linalg.norm(drive["pos"][:, None] - drive["pos"][None], axis=2)
    out = {}
    for p in PROTOCOLS:
        lg = p == "logg3d"
        m = evaluate_matrix(S, D, protocol_mask(p, drive["times"], drive["frames"], map_seconds), POS_M,
                            NEG_RADIUS if lg else None, lg, None, keep_curve=False)
        out[p] = {"f1max": round(m["f1max"] or 0.0, 4), "r1": round(m["r1"] or 0.0, 4)}
    return out


def _new_head(cfg: HeadConfig, channels: int):
    from .model import DescriptorHead

    return DescriptorHead(channels, cfg.hidden, cfg.dim, cfg.kernel)


def train_head(cfg: HeadConfig, model, progress=print) -> str:
    """Train the descriptor head; writes ``cfg.out`` (head state, optimizer, step, RNG)."""
    import torch

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    drives = [load_drive(r, model, cfg.cache) for r in cfg.drives]
    vals = [load_drive(r, model, cfg.cache) for r in cfg.val]
    if cfg.sparse > 0:
        for d in drives:
            d["sparse"] = sparse_latents(d["root"], model, cfg.cache)
    head = _new_head(cfg, drives[0]["db"].shape[1])
    allz = np.concatenate([d["db"] for d in drives])
    head.mu.copy_(torch.from_numpy(allz.mean(axis=(0, 2))))
    head.sd.copy_(torch.from_numpy(allz.std(axis=(0, 2)) + 1e-3))
    del allz
    drop = torch.nn.Dropout(cfg.drop)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=1e-4)
    step = 0
    if os.path.exists(cfg.out):
        ck = torch.load(cfg.out, weights_only=False)
        head.load_state_dict(ck["head"])
        opt.load_state_dict(ck["opt"])
        step, cfg.log = ck["step"], ck["log"]
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        progress(f"resumed at step {step}")
    R = drives[0]["rolls"].shape[1]
    dist = [np.linalg.norm(d["pos"][:, None] - d["pos"][None], axis=2) for d in drives]
    dt = [np.abs(d["times"][:, None] - d["times"][None]) for d in drives]
    rev = [np.flatnonzero(((D <= POS_M) & (T >= cfg.gap)).any(1)) for D, T in zip(dist, dt)]
    sd = head.sd.numpy()[None, :, None]
    hard: list = [None] * len(drives)

    def forward(z):  # dropout on the standardised input, as a regulariser
        x = torch.from_numpy(z)
        return head(drop((x - head.mu[:, None]) / head.sd[:, None]) * head.sd[:, None] + head.mu[:, None])

    def validate():
        head.eval()
        r = {_name(d["root"]): evaluate_drive(drive_scores(head, d), d) for d in vals}
        head.train()
        return {"step": step, "val": r}

    t0 = time.perf_counter()
    while step < cfg.steps:
        for g in opt.param_groups:
            g["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        k = int(rng.integers(len(drives)))
        d, D, T = drives[k], dist[k], dt[k]
        if hard[k] is None or step % cfg.mine_every == 0:
            head.eval()
            hard[k] = drive_scores(head, d)
            head.train()
        n, B = len(d["db"]), cfg.batch
        pool = rev[k] if len(rev[k]) else np.arange(n)  # a drive without revisits: neighbours are the positives
        anchors = np.concatenate([rng.choice(pool, B // 2), rng.integers(0, n, B - B // 2)])
        bank = set(rng.integers(0, n, cfg.rand).tolist())
        for i in anchors:
            far = np.flatnonzero((T[i] >= cfg.gap) & (D[i] <= POS_M))
            if len(far):
                bank.update(rng.choice(far, min(2, len(far)), replace=False).tolist())
            near = np.flatnonzero((D[i] <= POS_M) & (T[i] > 0.5))
            if len(near):
                bank.update(rng.choice(near, 1).tolist())
            negs = np.flatnonzero(D[i] > cfg.neg)
            bank.update(negs[np.argsort(-hard[k][i, negs])[: cfg.hard]].tolist())
        bank = np.array(sorted(bank))
        other = rng.random(len(bank)) < cfg.dbroll
        zb = np.where(other[:, None, None], d["rolls"][bank, rng.integers(0, R, len(bank))].astype(np.float32),
                      d["db"][bank])
        if cfg.sparse > 0:
            zb = np.where((rng.random(len(bank)) < cfg.sparse)[:, None, None], d["sparse"][bank], zb)
        zb = (zb + cfg.noise * rng.standard_normal(zb.shape) * sd).astype(np.float32)
        zq = d["rolls"][anchors].astype(np.float32).reshape(B * R, *zb.shape[1:])
        eb, eq = forward(zb), forward(zq).reshape(B, R, -1)
        S = torch.einsum("brd,md->brm", eq, eb).amax(1) / cfg.tau
        Db = torch.from_numpy(D[anchors][:, bank])
        same = torch.from_numpy(anchors[:, None] == bank[None, :])
        pos = (Db <= POS_M) & ~same
        S = S.masked_fill(((Db > POS_M) & (Db <= cfg.neg)) | same, -1e9)
        ok = pos.any(1)
        loss = (torch.logsumexp(S, 1) - torch.logsumexp(S.masked_fill(~pos, -1e9), 1))[ok].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 25 == 0:
            progress(f"step {step} loss {loss.item():.4f} {time.perf_counter() - t0:.0f} s")
        if step % cfg.val_every == 0 or step == cfg.steps:
            cfg.log.append(validate())
            progress(str(cfg.log[-1]))
            tmp = cfg.out + ".tmp"
            torch.save({"head": head.state_dict(), "opt": opt.state_dict(), "step": step, "log": cfg.log,
                        "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "config": asdict(cfg)}, tmp)
            os.replace(tmp, cfg.out)
    return cfg.out


def calibrate(head, drives: list[dict], m: float = 10.0, k: int = 48, gap: float = 10.0) -> tuple[float, float]:
    """(a, b) with σ(a·cos + b) ≈ exp(−d/m) in least squares over each query's ``k`` best
    candidates (by cosine, at least ``gap`` s away) on ``drives``."""
    cs, ds = [], []
    for d in drives:
        S = drive_scores(head, d)
        D = np.linalg.norm(d["pos"][:, None] - d["pos"][None], axis=2)
        far = np.abs(d["times"][:, None] - d["times"][None]) >= gap
        S = np.where(far, S, -np.inf)
        top = np.argsort(-S, axis=1)[:, :k]
        rows = np.arange(len(S))[:, None]
        ok = np.isfinite(S[rows, top])
        cs.append(S[rows, top][ok])
        ds.append(D[rows, top][ok])
    return fit_calibration(np.concatenate(cs), np.concatenate(ds), m)


def fit_calibration(score: np.ndarray, dist: np.ndarray, m: float = 10.0) -> tuple[float, float]:
    """(a, b) minimising the mean of (σ(a·score + b) − exp(−dist/m))² (LBFGS, float64)."""
    import torch

    c = torch.from_numpy(np.asarray(score, np.float64))
    y = torch.exp(-torch.from_numpy(np.asarray(dist, np.float64)) / m)
    ab = torch.tensor([10.0, -5.0], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([ab], max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = ((torch.sigmoid(ab[0] * c + ab[1]) - y) ** 2).mean()
        loss.backward()
        return loss

    opt.step(closure)
    return float(ab[0].detach()), float(ab[1].detach())


def _name(root: str) -> str:
    """A drive's folder name (files record no paths of the machine that trained them)."""
    return os.path.basename(os.path.normpath(root))


def export_head(ckpt: str, model, tail_id: str, calib_drives: list[str], cache: str, out_dir=None):
    """Ship a checkpoint as a descriptor tail file ``<tail id>-<sha256[:12]>.npz`` next to the model."""
    import torch

    from ..codecs.recnet.engine import WEIGHTS_DIR, save_tail
    from .model import DescriptorTail

    ck = torch.load(ckpt, weights_only=False)
    cfg = HeadConfig(**{k: v for k, v in ck["config"].items() if k != "log"})
    head = _new_head(cfg, model.latent_shape[0])
    head.load_state_dict(ck["head"])
    head.eval()
    a, b = calibrate(head, [load_drive(r, model, cache) for r in calib_drives], cfg.m)
    tail = DescriptorTail(head, a, b)
    meta = {"kind": "descriptor", "head": {"hidden": cfg.hidden, "dim": cfg.dim, "kernel": cfg.kernel},
            "calib": [a, b], "calib_drives": [_name(r) for r in calib_drives],
            "steps": ck["step"], "log": ck["log"],
            "config": {k: ([_name(r) for r in v] if k in ("drives", "val") else v)
                       for k, v in ck["config"].items() if k not in ("log", "out", "cache")}}
    return save_tail(tail, model, tail_id, meta, WEIGHTS_DIR if out_dir is None else out_dir)


def main(argv=None) -> None:
    import argparse

    import torch

    from ..codecs.recnet.engine import load_model

    ap = argparse.ArgumentParser(description="Train a descriptor tail for retrieval on cached latents (frozen encoder).")
    ap.add_argument("--model", default="recnet-kitti-v1")
    ap.add_argument("--drive", action="append", required=True, help="training drive (KITTI layout, sequence 00)")
    ap.add_argument("--val", action="append", default=[], help="validation drive")
    ap.add_argument("--out", required=True)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--drop", type=float, default=0.1)
    ap.add_argument("--sparse", type=float, default=0.0, help="share of bank entries from thinned scans")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--export", metavar="TAIL_ID", help="export --out as a shipped tail (calibrated on --drive)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    model = load_model(a.model)
    model.use_tail(None)
    if a.export:
        print(export_head(a.out, model, a.export, a.drive, a.cache))
        return
    cfg = HeadConfig(a.drive, a.val, a.out, a.cache, steps=a.steps, lr=a.lr, hidden=a.hidden, drop=a.drop, seed=a.seed,
                     sparse=a.sparse)
    train_head(cfg, model, progress=lambda s: print(s, flush=True))


if __name__ == "__main__":
    main()

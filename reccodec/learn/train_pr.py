"""Retrieval training of the RecNet tail on a frozen encoder (cached latents).

The encoder (and so the codec and every stored latent) stays as shipped; only the similarity
tail T(|β1 − β2|) of Sec. III-D learns. Training follows the query path of
:mod:`reccodec.retrieve` exactly:

* each scan gets two independent yaw rolls (column shifts of its range image): its database
  latent β (coded with the latent prior at the default rate, as stored in recnet files) at a
  random roll, and the query's ``rolls`` latents starting at another random roll;
* for every query, candidates at least ``min_gap`` seconds away are ranked by the prefilter
  (pooled-descriptor cosine, max over rolls); the top ``k`` are the hard negatives, and every
  candidate within 3 m joins them as a positive;
* each candidate is aligned as at query time (best roll by the prefilter, residual column shift
  by cross-correlation) and scored by the tail.

Loss per query: L_pr = mean (exp(−d/m) − ĉ)² over its candidates (the paper's place loss,
m = 10 m, so ĉ = 0.75 ≈ 3 m) plus ``rank_weight`` × a listwise ranking term,
−log Σ_pos softmax(logit ĉ) over the candidates, which rewards putting a true match first.
Checkpoints (tail, optimizer, step, RNG) allow exact resumes.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["PRConfig", "cache_drive", "mine", "train_tail", "recall_at_1"]

POS_M = 3.0


@dataclass
class PRConfig:
    drives: list[str]  # ROOT:SEQ training drives
    val: list[str]  # ROOT:SEQ validation drives (never the evaluation seeds)
    out: str
    cache: str
    steps: int = 1500
    queries: int = 4  # queries per step
    k: int = 48  # hard negatives per query (the prefilter's top candidates)
    min_gap: float = 10.0  # seconds between a query and its candidates
    near_frac: float = 0.0  # share of steps' queries mined with every other scan as a candidate (neighbours too)
    scale_aug: float = 0.0  # per-pair, per-channel latent scale jitter exp(U(−a, a)) (domain robustness)
    lr: float = 3e-4
    m: float = 10.0
    rank_weight: float = 0.1
    rolls: int = 8
    rate: int = 3
    seed: int = 0
    ckpt_every: int = 100
    val_every: int = 250
    log: list = field(default_factory=list)


def cache_drive(spec: str, model, cache_dir: str, rolls: int = 8, rate: int = 3, seed: int = 0) -> dict:
    """Database latents (N×C×W, prior-coded), query roll latents (N×R×C×W float16), roll
    offsets (N×R), positions and times of one drive; cached as npz."""
    import torch

    from .datasets import KittiSequence
    from ..threads import torch_threads
    from .model import normalize_range
    from ..codecs.recnet.pack import unpack_latent
    from ..codecs.recnet.prior import pack_prior_latent, prior_for_model
    from ..projection import project

    root, _, seq = spec.rpartition(":")
    tag = f"{os.path.basename(os.path.normpath(root))}-{seq}-{model.sha256[:8]}-r{rolls}-q{rate}-s{seed}"
    path = os.path.join(cache_dir, f"prcache-{tag}.npz")
    if os.path.exists(path):
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    prior = prior_for_model(model)
    ks = KittiSequence(root, seq)
    rng = np.random.default_rng([seed, int(seq) if seq.isdigit() else 0])
    W = model.net.input_hw[1]
    db, rl, offs = [], [], []
    for scan in ks:
        img = project(scan.points[:, :3], model.sensor).range.astype(np.float32)
        r_db = int(rng.integers(W))
        r_q = int(rng.integers(W))
        o = np.array([(r_q + int(round(i * W / rolls))) % W for i in range(rolls)])
        stack = np.stack([np.roll(img, r_db, axis=1)] + [np.roll(img, int(v), axis=1) for v in o])[:, None]
        with torch_threads(1), torch.inference_mode():
            z = model.net.encode(normalize_range(torch.from_numpy(stack)))[:, :, 0, :].numpy()
        params, blob = pack_prior_latent(z[0], prior, rate)
        db.append(unpack_latent(params, blob))
        rl.append(z[1:].astype(np.float16))
        offs.append((o - r_db) % W)  # query rolls relative to the database image
    times = ks.scan_times if ks.scan_times is not None else ks.frames * 0.1
    out = {"db": np.stack(db), "rolls": np.stack(rl), "offs": np.stack(offs), "pos": ks.poses[:, :3, 3],
           "times": np.asarray(times, np.float64)}
    os.makedirs(cache_dir, exist_ok=True)
    np.savez(path + ".tmp.npz", **out)
    os.replace(path + ".tmp.npz", path)
    return out


def _aligned(db, q, idx, per):
    """Query latents aligned to database entries ``idx`` as :meth:`LatentDB._align_and_tail` does."""
    from ..search.align import best_shift

    R = len(q.latents)
    step = q.width / (R * q.col_px)
    T = int(math.ceil(step / 2)) + 1 if R > 1 else 12
    roll = np.argmax(per, axis=1)  # first best roll, as argsort(-per, stable)[:, 0]
    d = db.latents[idx].astype(np.float32)
    qq = q.latents[roll].astype(np.float32)
    t = best_shift(qq, d, T)
    W = d.shape[2]
    cols = np.arange(W)[None, :] + t[:, None]
    ok = (cols >= 0) & (cols < W)
    a = np.take_along_axis(qq, np.clip(cols, 0, W - 1)[:, None, :].repeat(qq.shape[1], 1), axis=2)
    return np.where(ok[:, None, :], a, d).astype(np.float32), d


def mine(drive: dict, model, k: int = 48, min_gap: float = 10.0, add_positives: bool = True) -> tuple:
    """Per query: (candidate indices, distances, aligned query latents, database latents)."""
    from ..search.database import LatentDB
    from ..search.encode import col_px
    from ..search.types import Query

    db = LatentDB.from_latents(model, drive["db"])
    pos, t = drive["pos"], drive["times"]
    W = model.net.input_hw[1]
    out = []
    for i in range(len(t)):
        cand = np.flatnonzero((np.abs(t - t[i]) >= min_gap) & (np.arange(len(t)) != i))
        if not len(cand):
            continue
        q = Query(drive["rolls"][i], drive["offs"][i], W, col_px(model.net))
        pf, per = db.prefilter(q, cand)
        top = cand[np.argsort(-pf[cand], kind="stable")[:k]]
        dist = np.linalg.norm(pos[cand] - pos[i], axis=1)
        if add_positives:
            top = np.union1d(top, cand[dist <= POS_M])
        d = np.linalg.norm(pos[top] - pos[i], axis=1)
        out.append((i, top, d, q, per[top]))
    return db, out


def recall_at_1(net, db, mined) -> dict:
    """Top-1 by the tail among the prefilter's candidates, over queries with a revisit (≤ 3 m)."""
    import torch

    hits = n = 0
    with torch.inference_mode():
        for i, idx, d, q, per in mined:
            if not (d <= POS_M).any():
                continue
            n += 1
            a, b = _aligned(db, q, idx, per)
            s = net.tail(torch.from_numpy(a)[:, :, None, :], torch.from_numpy(b)[:, :, None, :]).numpy()
            hits += int(d[int(np.argmax(s))] <= POS_M)
    return {"queries": n, "r1": hits / max(1, n)}


def train_tail(cfg: PRConfig, model, progress=print) -> str:
    """Train the tail; writes ``cfg.out`` (a checkpoint: tail state, optimizer, step, RNG)."""
    import copy

    import torch

    torch.manual_seed(cfg.seed)
    model.use_tail(None)  # start from the model's own tail
    net = copy.deepcopy(model.net)
    for p in net.parameters():
        p.requires_grad_(False)
    for p in net.tail.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam(net.tail.parameters(), lr=cfg.lr)
    step = 0
    rng = np.random.default_rng(cfg.seed)
    if os.path.exists(cfg.out):
        ck = torch.load(cfg.out, weights_only=False)
        net.tail.load_state_dict(ck["tail"])
        opt.load_state_dict(ck["opt"])
        step, cfg.log = ck["step"], ck["log"]
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        progress(f"resumed at step {step}")
    t0 = time.perf_counter()
    train, near = [], []
    for spec in cfg.drives:
        drive = cache_drive(spec, model, cfg.cache, cfg.rolls, cfg.rate, cfg.seed)
        db, mined = mine(drive, model, cfg.k, cfg.min_gap)
        train += [(db, m) for m in mined]
        if cfg.near_frac > 0:
            db, mined = mine(drive, model, cfg.k, 0.0)
            near += [(db, m) for m in mined]
    vals = []
    for spec in cfg.val:
        drive = cache_drive(spec, model, cfg.cache, cfg.rolls, cfg.rate, cfg.seed)
        vals.append(mine(drive, model, cfg.k, cfg.min_gap, add_positives=False))
    progress(f"{len(train)} training queries, {sum(len(m) for _, m in vals)} validation queries; "
             f"mined in {time.perf_counter() - t0:.0f} s")
    with_pos = [j for j, (_, m) in enumerate(train) if (m[2] <= POS_M).any()]

    def validate():
        net.eval()
        r = [recall_at_1(net, db, m) for db, m in vals]
        n = sum(x["queries"] for x in r)
        return {"step": step, "val_r1": sum(x["r1"] * x["queries"] for x in r) / max(1, n), "val_queries": n}

    if step == 0:
        cfg.log.append(validate())
        progress(str(cfg.log[-1]))
    sched = lambda s: cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, s / cfg.steps)))  # noqa: E731
    while step < cfg.steps:
        net.train()
        net.encoder.eval()
        net.decoder.eval()
        for g in opt.param_groups:
            g["lr"] = sched(step)
        # half the queries have a revisit, half are drawn from all (mostly negatives only)
        picks = [train[with_pos[int(rng.integers(len(with_pos)))]] if j % 2 == 0 else train[int(rng.integers(len(train)))]
                 for j in range(cfg.queries)]
        picks = [near[int(rng.integers(len(near)))] if near and rng.random() < cfg.near_frac else p for p in picks]
        A, B, D, seg = [], [], [], []
        for db, (i, idx, d, q, per) in picks:
            a, b = _aligned(db, q, idx, per)
            if cfg.scale_aug > 0:
                sc = np.exp(rng.uniform(-cfg.scale_aug, cfg.scale_aug, size=(len(a), a.shape[1], 1))).astype(np.float32)
                a, b = a * sc, b * sc
            A.append(a)
            B.append(b)
            D.append(d)
            seg.append(len(d))
        a = torch.from_numpy(np.concatenate(A))[:, :, None, :]
        b = torch.from_numpy(np.concatenate(B))[:, :, None, :]
        d = torch.from_numpy(np.concatenate(D)).float()
        c = net.tail(a, b).clamp(1e-6, 1 - 1e-6)
        l_pr = ((torch.exp(-d / cfg.m) - c) ** 2).mean()
        l_rank = torch.zeros(())
        nr = 0
        for cs, ds in zip(torch.split(c, seg), torch.split(d, seg)):
            pos = ds <= POS_M
            if pos.any() and (~pos).any():
                lg = torch.logit(cs)
                l_rank = l_rank + torch.logsumexp(lg, 0) - torch.logsumexp(lg[pos], 0)
                nr += 1
        loss = l_pr + cfg.rank_weight * l_rank / max(1, nr)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 25 == 0:
            progress(f"step {step} loss {loss.item():.4f} l_pr {l_pr.item():.4f} l_rank {(l_rank / max(1, nr)).item():.3f} "
                     f"{time.perf_counter() - t0:.0f} s")
        if step % cfg.val_every == 0 or step == cfg.steps:
            cfg.log.append(validate())
            progress(str(cfg.log[-1]))
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            tmp = cfg.out + ".tmp"
            torch.save({"tail": net.tail.state_dict(), "opt": opt.state_dict(), "step": step, "log": cfg.log,
                        "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "config": asdict(cfg)}, tmp)
            os.replace(tmp, cfg.out)
    return cfg.out


def export_tail(ckpt: str, model, tail_id: str, out_dir=None):
    """Ship a checkpoint's tail as float16 ``<tail id>-<sha256[:12]>.npz`` next to the model."""
    import copy

    import torch

    from ..codecs.recnet.engine import WEIGHTS_DIR, save_tail

    ck = torch.load(ckpt, weights_only=False)
    model.use_tail(None)
    tail = copy.deepcopy(model.net.tail)
    tail.load_state_dict(ck["tail"])
    meta = {"steps": ck["step"], "log": ck["log"], "config": ck["config"]}
    return save_tail(tail, model, tail_id, meta, WEIGHTS_DIR if out_dir is None else out_dir)


def main(argv=None) -> None:
    import argparse

    import torch

    from ..codecs.recnet.engine import load_model

    ap = argparse.ArgumentParser(description="Train the RecNet tail for retrieval on cached latents (frozen encoder).")
    ap.add_argument("--model", default="recnet-kitti-v1")
    ap.add_argument("--drive", action="append", required=True, help="ROOT:SEQ training drive")
    ap.add_argument("--val", action="append", default=[], help="ROOT:SEQ validation drive")
    ap.add_argument("--out", required=True)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--rank-weight", type=float, default=0.1)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--near-frac", type=float, default=0.0)
    ap.add_argument("--scale-aug", type=float, default=0.0)
    ap.add_argument("--min-gap", type=float, default=10.0)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = PRConfig(a.drive, a.val, a.out, a.cache, steps=a.steps, rank_weight=a.rank_weight, lr=a.lr, seed=a.seed,
                   near_frac=a.near_frac, scale_aug=a.scale_aug, min_gap=a.min_gap)
    train_tail(cfg, load_model(a.model), progress=lambda s: print(s, flush=True))


if __name__ == "__main__":
    main()

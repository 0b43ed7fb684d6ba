"""Training RecNet on KITTI-layout drives (real or simulated), on CPU or CUDA.

Each step draws B pairs (scan a, scan b, distance d between their origins): b is either
another scan of the same drive (d from the poses) or a re-projection of a from a viewpoint
moved by a known offset (d = |offset|, occlusion holes included). Both legs share a random
yaw roll (a circular column shift) and mirror flip. The loss is eq. (2)–(5)::

    L = L_rec(a) + L_rec(b) + α·(exp(−d/m) − ĉ)²

with L_rec masked to valid pixels plus a validity BCE (see :mod:`reccodec.learn.losses`). The latent
sees uniform noise of one 8-bit quantization step half the time, so the decoder tolerates the
8-bit latent mode. Checkpoints hold model, optimizer, step and RNG state for exact resumes.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import augment
from .datasets import KittiSequence
from .losses import masked_reconstruction_loss, place_loss
from ..eval.metrics import chamfer, correspondence
from .model import build_model, denormalize_range, normalize_range
from ..projection import project, unproject
from ..sensor import Sensor, get_sensor

__all__ = ["TrainConfig", "Pool", "load_pool", "train", "evaluate_model", "parse_holdout"]


@dataclass
class TrainConfig:
    data: list[str]
    out: str
    sensor: str = "kitti-hdl64"
    variant: str = "kitti"
    steps: int = 2000
    batch: int = 8
    lr: float = 1e-3
    alpha: float = 0.5
    m: float = 10.0
    grad_weight: float = 1.0  # weight of L_∂ in L_rec (0: the paper's L_MSE-only variant, Table II)
    range_loss: str = "mse"  # the range term of L_rec: "mse" (the paper's), "l1" or "metric" (losses.py)
    seed: int = 0
    threads: int = 2
    holdout: str = "00:80-100,198,199"
    val_every: int = 500
    ckpt_every: int = 250
    pair_max_dist: float = 30.0
    noise_prob: float = 0.5
    device: str = "auto"
    resume: str | None = None
    init: str | None = None  # start from these weights with a fresh optimizer and schedule
    epochs: float | None = None
    log: list = field(default_factory=list)


def parse_holdout(spec: str) -> dict[str, set[int]]:
    """``"00:80-100,198,199;01:5"`` → {"00": {80..100, 198, 199}, "01": {5}}."""
    out: dict[str, set[int]] = {}
    for part in filter(None, (p.strip() for p in (spec or "").split(";"))):
        seq, _, frames = part.partition(":")
        s = out.setdefault(seq.strip(), set())
        for tok in filter(None, (t.strip() for t in frames.split(","))):
            a, _, b = tok.partition("-")
            s.update(range(int(a), int(b or a) + 1))
    return out


@dataclass
class Item:
    image: np.ndarray  # H×W float32 range
    pose: np.ndarray | None
    points: np.ndarray | None  # kept for re-projection (real scans)
    drive: int
    name: str


class Pool:
    """Range images of all training (or held-out) scans, grouped by drive."""

    def __init__(self, items: list[Item]):
        self.items = items
        self.by_drive: dict[int, list[int]] = {}
        for i, it in enumerate(items):
            self.by_drive.setdefault(it.drive, []).append(i)

    def __len__(self) -> int:
        return len(self.items)


def _sequences(root: str) -> list[str]:
    d = os.path.join(root, "sequences")
    if not os.path.isdir(d):
        raise FileNotFoundError(f"{root}: no sequences/ folder (KITTI layout expected)")
    return sorted(s for s in os.listdir(d) if os.path.isdir(os.path.join(d, s, "velodyne")))


def load_pool(roots, sensor: Sensor, holdout: dict[str, set[int]], held_out: bool, keep_points_max: int = 200):
    """Project every scan of every KITTI-layout root; ``held_out`` selects the held-out frames.

    Hold-outs apply by sequence id (``00`` protects real KITTI 00; give simulated drives other ids).
    """
    items: list[Item] = []
    drive = 0
    for root in roots:
        for seq in _sequences(root):
            ks = KittiSequence(root, seq)
            hold = holdout.get(seq, set())
            for f in ks.frames:
                if (int(f) in hold) != held_out:
                    continue
                scan = ks.read(int(f))
                img = project(scan.points, sensor).range
                keep = scan.points[:, :3].copy() if len(items) < keep_points_max else None
                items.append(Item(img, scan.pose, keep, drive, f"{root}:{seq}:{int(f):06d}"))
            drive += 1
    return Pool(items)


def _pair(pool: Pool, rng: np.random.Generator, sensor: Sensor, cfg: TrainConfig):
    drives = sorted(pool.by_drive)  # drive-balanced: a short real drive is not drowned by simulation
    members = pool.by_drive[drives[int(rng.integers(len(drives)))]]
    ia = int(members[int(rng.integers(len(members)))])
    a = pool.items[ia]
    choice = rng.random()
    if a.points is not None and choice < 0.4:
        off = np.zeros(3)
        dist = rng.uniform(0.0, 6.0)
        ang = rng.uniform(0, 2 * math.pi)
        off[:2] = dist * np.array([math.cos(ang), math.sin(ang)])
        ib = augment.reproject(a.points, off, sensor).range_image.range
        d = float(np.linalg.norm(off))
        img_a = a.image
    else:
        same = pool.by_drive[a.drive]
        ib_i = int(same[rng.integers(len(same))])
        b = pool.items[ib_i]
        img_a, ib = a.image, b.image
        if a.pose is not None and b.pose is not None:
            d = float(np.linalg.norm(a.pose[:3, 3] - b.pose[:3, 3]))
        else:
            d = 0.0 if ib_i == ia else cfg.pair_max_dist
    # shared yaw roll and flip; random pixel dropout on each leg
    shift = int(rng.integers(sensor.width))
    flip = rng.random() < 0.5
    out = []
    for img in (img_a, ib):
        x = augment.yaw_shift_image(img, shift)
        if flip:
            x = augment.flip_image(x)
        if rng.random() < 0.3:
            x = x * (rng.random(x.shape) > rng.uniform(0.0, 0.1))
        out.append(np.ascontiguousarray(x, dtype=np.float32))
    return out[0], out[1], min(d, cfg.pair_max_dist)


def _batch(pool, rng, sensor, cfg, device):
    xa, xb, ds = [], [], []
    for _ in range(cfg.batch):
        a, b, d = _pair(pool, rng, sensor, cfg)
        xa.append(a)
        xb.append(b)
        ds.append(d)
    ta = torch.from_numpy(np.stack(xa)).to(device)
    tb = torch.from_numpy(np.stack(xb)).to(device)
    return ta, tb, torch.tensor(ds, dtype=torch.float32, device=device)


def quantization_noise(z: torch.Tensor) -> torch.Tensor:
    """Uniform noise of one per-channel 8-bit step (scale = max|z_c|/127)."""
    scale = z.detach().abs().amax(dim=(2, 3), keepdim=True) / 127.0
    return z + (torch.rand_like(z) - 0.5) * scale


def _leg_loss(model, r: torch.Tensor, z: torch.Tensor, grad_weight: float = 1.0, range_loss: str = "mse"):
    pred, logit = model.decode(z)
    target = normalize_range(r)
    return masked_reconstruction_loss(target, (r > 0), pred, logit, grad_weight=grad_weight, range_loss=range_loss)


def decode_range(model, z: torch.Tensor) -> torch.Tensor:
    """Latent → range image in metres, 0 where the validity logit says no return."""
    pred, logit = model.decode(z)
    r = denormalize_range(pred)
    return torch.where(logit > 0, r, torch.zeros_like(r))


@torch.no_grad()
def evaluate_model(model, pool: Pool, sensor: Sensor, max_scans: int = 32) -> dict:
    """Corr@0.5m (both directions) and Chamfer against the projected cloud, on ``pool``."""
    model.eval()
    res = {"corr_proj_to_rec": [], "corr_rec_to_proj": [], "chamfer": []}
    for it in pool.items[:max_scans]:
        x = torch.from_numpy(it.image[None, None]).float()
        z = model.encode(normalize_range(x))
        r = decode_range(model, z)[0].cpu().numpy()
        a = unproject(it.image, sensor)
        b = unproject(r, sensor)
        res["corr_proj_to_rec"].append(correspondence(a, b, 0.5))
        res["corr_rec_to_proj"].append(correspondence(b, a, 0.5))
        res["chamfer"].append(chamfer(a, b))
    model.train()
    return {k: float(np.mean(v)) for k, v in res.items()}


def train(cfg: TrainConfig, progress=None) -> dict:
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    device = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if cfg.device == "auto" else cfg.device))
    sensor = get_sensor(cfg.sensor)
    hold = parse_holdout(cfg.holdout)
    t0 = time.time()
    train_pool = load_pool(cfg.data, sensor, hold, held_out=False)
    val_pool = load_pool(cfg.data, sensor, hold, held_out=True)
    if len(train_pool) == 0:
        raise ValueError("no training scans found")
    if cfg.steps < 0:  # --epochs: passes over the training scans
        cfg.steps = max(1, int(math.ceil(cfg.epochs * len(train_pool) / cfg.batch)))
    model = build_model(cfg.variant).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.05)
    step = 0
    history: list[dict] = []
    if cfg.init and not cfg.resume:
        model.load_state_dict(torch.load(cfg.init, map_location=device, weights_only=False)["model"])
    if cfg.resume:
        ck = torch.load(cfg.resume, map_location=device, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        step = ck["step"]
        rng.bit_generator.state = ck["np_rng"]
        torch.set_rng_state(ck["torch_rng"])
        history = ck.get("history", [])
    model.train()
    load_s = time.time() - t0
    t_train = time.time()
    run_loss = None
    while step < cfg.steps:
        ra, rb, d = _batch(train_pool, rng, sensor, cfg, device)
        za = model.encode(normalize_range(ra[:, None]))
        zb = model.encode(normalize_range(rb[:, None]))
        if torch.rand(()) < cfg.noise_prob:
            za, zb = quantization_noise(za), quantization_noise(zb)
        l_rec = (_leg_loss(model, ra, za, cfg.grad_weight, cfg.range_loss)
                 + _leg_loss(model, rb, zb, cfg.grad_weight, cfg.range_loss))
        c_hat = model.similarity(za, zb)
        l_pr = place_loss(c_hat, d, cfg.m)
        loss = l_rec + cfg.alpha * l_pr
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        sched.step()
        step += 1
        lv = float(loss.detach())
        run_loss = lv if run_loss is None else 0.98 * run_loss + 0.02 * lv
        if progress:
            progress(step, cfg.steps, run_loss, float(l_pr.detach()))
        if step % cfg.val_every == 0 or step == cfg.steps:
            v = evaluate_model(model, val_pool, sensor) if len(val_pool) else {}
            history.append({"step": step, "loss": run_loss, "l_pr": float(l_pr.detach()), **v,
                            "train_s": time.time() - t_train})
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            _save_ckpt(cfg, model, opt, sched, step, rng, history)
    return {"steps": step, "history": history, "train_s": time.time() - t_train, "load_s": load_s,
            "train_scans": len(train_pool), "val_scans": len(val_pool),
            "config": {k: v for k, v in asdict(cfg).items() if k != "log"}}


def _save_ckpt(cfg, model, opt, sched, step, rng, history):
    ck = {"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "step": step,
          "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "history": history,
          "variant": cfg.variant, "sensor": cfg.sensor, "grad_weight": cfg.grad_weight,
          "range_loss": cfg.range_loss}
    tmp = cfg.out + ".tmp"
    torch.save(ck, tmp)
    os.replace(tmp, cfg.out)


def export_weights(ckpt_path: str, model_id: str, out_dir=None, meta: dict | None = None):
    """Write a checkpoint's model as shipped float16 weights (see :mod:`reccodec.codecs.recnet.engine`)."""
    from ..codecs.recnet.engine import WEIGHTS_DIR, save_weights

    ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    net = build_model(ck["variant"])
    net.load_state_dict(ck["model"])
    info = {"steps": ck["step"], "history": ck.get("history", []), "grad_weight": ck.get("grad_weight", 1.0),
            "range_loss": ck.get("range_loss", "mse")}
    info.update(meta or {})
    return save_weights(net, model_id, get_sensor(ck["sensor"]), info, Path(out_dir) if out_dir else WEIGHTS_DIR)

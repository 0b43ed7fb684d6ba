"""Yaw alignment of latents: the residual linear column shift between a query roll and a
database latent (normalised cross-correlation over their overlap), the yaw it reports, and a
channels-last copy of the tail for its batched convolutions."""

from __future__ import annotations

import numpy as np

__all__ = ["wrap_deg", "cum_energy", "best_shift", "best_shift_from_features", "tail_nhwc"]


def wrap_deg(a):
    """Angles (degrees) wrapped into (−180, 180]."""
    a = np.mod(np.asarray(a, dtype=np.float64) + 180.0, 360.0) - 180.0
    return np.where(a == -180.0, 180.0, a)


def cum_energy(xc: np.ndarray) -> np.ndarray:
    """n×(W+1) cumulative per-column energies of centred n×C×W latents (float64)."""
    e = np.einsum("ncw,ncw->nw", xc, xc)
    return np.concatenate([np.zeros((len(xc), 1)), np.cumsum(e, axis=1, dtype=np.float64)], axis=1)


_SHIFT_TABLES: dict = {}


def _shift_table(W: int, T: int):
    """Shifts in tie-break order (smaller |t| first, then the negative one) with, per shift,
    the flat indices j·W + (j − t) of the overlap's diagonal of a W×W Gram matrix."""
    key = (W, T)
    if key not in _SHIFT_TABLES:
        ts = np.array(sorted(range(-T, T + 1), key=lambda v: (abs(v), v)), np.int64)
        flat = np.zeros((len(ts), W), np.int64)
        mask = np.zeros((len(ts), W), np.float32)
        for k, t in enumerate(ts):
            j = np.arange(max(0, t), min(W, W + t))
            flat[k, : len(j)] = j * W + j - t
            mask[k, : len(j)] = 1.0
        lo, hi = np.maximum(0, ts), np.minimum(W, W + ts)
        _SHIFT_TABLES[key] = (ts, flat, mask, lo, hi)
    return _SHIFT_TABLES[key]


def best_shift_from_features(qT: np.ndarray, nq: np.ndarray, roll: np.ndarray, d: np.ndarray, T: int) -> np.ndarray:
    """:func:`best_shift` of d against query rolls ``roll``, from the query's precomputed
    features (R×W×C centred, transposed; R×(W+1) cumulative energies: :meth:`Query.features`)."""
    n, _, W = d.shape
    dc = d - d.mean(axis=2, keepdims=True)
    G = np.empty((n, W, W), np.float32)  # G[j, i] = q_j · d_i
    for r in np.unique(roll):
        sel = np.flatnonzero(roll == r)
        G[sel] = np.matmul(qT[r], dc[sel])
    nd = cum_energy(dc)
    ts, flat, mask, lo, hi = _shift_table(W, int(min(T, W - 8)))
    num = np.einsum("nkw,kw->nk", G.reshape(n, -1)[:, flat], mask)
    nqr = nq[roll]
    den = np.sqrt((nqr[:, hi] - nqr[:, lo]) * (nd[:, hi - ts] - nd[:, lo - ts]))
    c = num / np.maximum(den, 1e-12)
    return ts[np.argmax(c, axis=1)]  # first maximum: ties keep the smaller shift


def best_shift(q: np.ndarray, d: np.ndarray, T: int) -> np.ndarray:
    """Linear column shift t ∈ [−T, T] maximising the normalised cross-correlation of
    q[:, j] and d[:, j − t] over their overlap (per-channel centred), for n×C×W batches."""
    q = np.asarray(q, np.float32)
    qc = q - q.mean(axis=2, keepdims=True)
    qT = np.ascontiguousarray(qc.transpose(0, 2, 1))
    return best_shift_from_features(qT, cum_energy(qc), np.arange(len(q)), np.asarray(d, np.float32), T)


_TAILS: dict = {}


def tail_nhwc(tail):
    """An inference copy of ``tail`` with channels-last weights (its convolutions run ~25 %
    faster on the CPU); rebuilt when the tail's parameters change."""
    import copy

    import torch

    if tail.training:
        return tail
    key = (id(tail), tuple(p._version for p in tail.parameters()))
    hit = _TAILS.get(id(tail))
    if hit is None or hit[0] != key or hit[1] is not tail:
        fast = copy.deepcopy(tail).eval().to(memory_format=torch.channels_last)
        fast.requires_grad_(False)
        _TAILS.clear()  # one tail in use at a time
        _TAILS[id(tail)] = hit = (key, tail, fast)
    return hit[2]

"""Search descriptors of RecNet latents (Sec. III-D): the pooled prefilter descriptor, its
int8 rows with exact integer dot products, and the yaw-invariant coarse pass of large maps."""

from __future__ import annotations

import numpy as np

__all__ = ["pooled_descriptor", "CoarseIndex", "quantize_rows", "dot_int8"]

_BLOCKS = 16  # coarse column pooling of the prefilter descriptor (4 latent columns each)


# --------------------------------------------------------------------------- descriptors
def pooled_descriptor(latents: np.ndarray, blocks: int = _BLOCKS) -> np.ndarray:
    """Prefilter descriptor of N×C×W latents: per-channel means of ``blocks`` groups of
    adjacent columns (coarse column pooling), N×C·blocks float32."""
    z = np.asarray(latents, dtype=np.float32)
    if z.ndim == 2:
        z = z[None]
    n, c, w = z.shape
    blocks = max(1, min(int(blocks), w))
    return z[:, :, : w - w % blocks].reshape(n, c, blocks, -1).mean(axis=3).reshape(n, c * blocks)


def _normalize_rows(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(n, 1e-12)


# --------------------------------------------------------------------------- coarse pass
def _guard_sd(sd: np.ndarray) -> np.ndarray:
    top = float(sd.max()) if sd.size else 1.0
    return np.where(sd > 1e-6 * max(top, 1e-12), sd, max(top, 1.0))


class CoarseIndex:
    """Per-channel latent means of every entry (N×C float32): the yaw-invariant first pass.

    Standardised over the database (running float64 sums, so appends cost O(C)), compared with
    the query's rolls by cosine, max over rolls; the row norms are cached until the next append.
    """

    def __init__(self, dim: int):
        self._rows = np.zeros((64, dim), np.float32)
        self._n = 0
        self._sum = np.zeros(dim, np.float64)
        self._sq = np.zeros(dim, np.float64)
        self._norm: np.ndarray | None = None

    def __len__(self) -> int:
        return self._n

    @staticmethod
    def describe(latents: np.ndarray) -> np.ndarray:
        return pooled_descriptor(latents, blocks=1)

    def add(self, latents: np.ndarray) -> None:
        """Append the coarse descriptors of k×C×W latents."""
        rows = self.describe(latents)
        k = len(rows)
        if self._n + k > len(self._rows):
            grown = np.zeros((max(2 * len(self._rows), self._n + k), self._rows.shape[1]), np.float32)
            grown[: self._n] = self._rows[: self._n]
            self._rows = grown
        self._rows[self._n : self._n + k] = rows
        self._n += k
        r = rows.astype(np.float64)
        self._sum += r.sum(axis=0)
        self._sq += np.square(r).sum(axis=0)
        self._norm = None

    @property
    def nbytes(self) -> int:
        return self._n * self._rows.shape[1] * 4

    def _stats(self) -> tuple[np.ndarray, np.ndarray]:
        mu = self._sum / max(self._n, 1)
        sd = _guard_sd(np.sqrt(np.maximum(self._sq / max(self._n, 1) - mu * mu, 0.0)))
        return mu.astype(np.float32), sd.astype(np.float32)

    def scores(self, latents: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Cosine similarity (max over the query's rolls) of entries ``idx`` to the query latents."""
        mu, sd = self._stats()
        if self._norm is None:
            norm = np.empty(self._n, np.float32)
            for s in range(0, self._n, 4096):
                u = (self._rows[s : min(s + 4096, self._n)] - mu) / sd
                norm[s : s + len(u)] = np.sqrt(np.einsum("ij,ij->i", u, u))
            self._norm = np.maximum(norm, 1e-12)
        q = (pooled_descriptor(latents, blocks=1) - mu) / sd
        q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
        w = (q / sd).astype(np.float32)  # R×C: u·q = x·w − μ·w
        whole = len(idx) == self._n and (self._n == 0 or (idx[0] == 0 and idx[-1] == self._n - 1))
        x = self._rows[: self._n] if whole else self._rows[idx]  # idx ascending and unique
        dots = x @ w.T - (w @ mu)[None, :]
        return (dots / self._norm[idx, None]).max(axis=1)

    def top(self, latents: np.ndarray, cand: np.ndarray, keep: int) -> np.ndarray:
        """The ``keep`` best of ``cand`` (ascending indices)."""
        if len(cand) <= keep:
            return cand
        s = self.scores(latents, cand)
        return np.sort(cand[np.argpartition(-s, keep - 1)[:keep]])


# --------------------------------------------------------------------------- compact descriptors
def quantize_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric int8 rows: x ≈ q · scale[:, None] (|q| ≤ 127, one float32 scale per row)."""
    x = np.asarray(x, np.float32)
    scale = np.maximum(np.abs(x).max(axis=1) if x.size else np.zeros(len(x), np.float32), 1e-30) / 127.0
    q = np.clip(np.rint(x / scale[:, None]), -127, 127).astype(np.int8)
    return q, scale.astype(np.float32)


def _split_query(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A D×R float matrix as int8 D×2R columns [hi, lo] and scales: w ≈ s·(hi + lo/254), so the
    query side keeps ~15 bits while the products stay int8 × int8."""
    w = np.asarray(w, np.float64)
    s = np.maximum(np.abs(w).max(axis=0), 1e-30) / 127.0
    hi = np.clip(np.rint(w / s), -127, 127)
    lo = np.clip(np.rint((w / s - hi) * 254.0), -127, 127)
    return np.concatenate([hi, lo], axis=1).astype(np.int8), s


def _int_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact int32 a @ b of int8 matrices (torch's int8 kernel where it has one)."""
    import torch

    if len(a) > 16:
        try:
            return torch._int_mm(torch.from_numpy(a), torch.from_numpy(np.ascontiguousarray(b))).numpy()
        except (RuntimeError, AttributeError, TypeError):
            pass
    out = np.empty((len(a), b.shape[1]), np.int32)
    bf = b.astype(np.float64)
    for s in range(0, len(a), 1024):  # exact: |sums| < 2^53
        out[s : s + 1024] = (a[s : s + 1024].astype(np.float64) @ bf).astype(np.int32)
    return out


def dot_int8(rows: np.ndarray, scale: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(rows · scale) @ w.T for int8 ``rows`` (N×D, per-row ``scale``) and float w (R×D), float32 N×R."""
    R = len(w)
    if len(rows) == 0:
        return np.zeros((0, R), np.float32)
    q8, s = _split_query(np.asarray(w).T)
    pad = -q8.shape[1] % 8
    if pad:
        q8 = np.concatenate([q8, np.zeros((q8.shape[0], pad), np.int8)], axis=1)
    acc = _int_mm(np.ascontiguousarray(rows), q8)
    dots = (acc[:, :R] + acc[:, R : 2 * R] / 254.0) * s[None, :]
    return (dots * scale[:, None]).astype(np.float32)

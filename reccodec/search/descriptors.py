"""Search descriptors of RecNet latents (Sec. III-D): the pooled prefilter descriptor, its
int8 rows with exact integer dot products, and the yaw-invariant coarse pass of large maps."""

from __future__ import annotations

import numpy as np

__all__ = ["pooled_descriptor", "learned_descriptor", "CoarseIndex", "PackedRows", "quantize_rows", "dot_int8",
           "to_half", "to_single", "normalize_rows", "guard_sd", "running_stats"]

_BLOCKS = 16  # coarse column pooling of the prefilter descriptor (4 latent columns each)


# --------------------------------------------------------------------------- descriptors
def pooled_descriptor(latents: np.ndarray, blocks: int = _BLOCKS) -> np.ndarray:
    """Prefilter descriptor of N×C×W latents: per-channel means of ``blocks`` groups of
    adjacent columns (coarse column pooling), N×C·blocks float32 holding float16 values (the
    precision the latents are kept at), so a database may store them in half the bytes."""
    z = np.asarray(latents, dtype=np.float32)
    if z.ndim == 2:
        z = z[None]
    n, c, w = z.shape
    blocks = max(1, min(int(blocks), w))
    d = z[:, :, : w - w % blocks].reshape(n, c, blocks, -1).mean(axis=3).reshape(n, c * blocks)
    return to_single(to_half(d))


def learned_descriptor(tail, latents: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Learned prefilter descriptor H(β) (:class:`~reccodec.learn.model.DescriptorHead`) of N×C×W
    latents: N×D unit rows, float32 holding float16 values like :func:`pooled_descriptor`."""
    import torch

    z = np.asarray(latents)
    if z.ndim == 2:
        z = z[None]
    out = []
    with torch.inference_mode():
        for s in range(0, len(z), chunk):
            out.append(tail.embed(torch.from_numpy(np.ascontiguousarray(z[s : s + chunk], np.float32))).numpy())
    d = np.concatenate(out) if out else np.zeros((0, tail.head.fc.out_features), np.float32)
    return to_single(to_half(d))


def to_half(x: np.ndarray) -> np.ndarray:
    """float32 → float16, rounded as numpy rounds (torch converts many times faster)."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).half().numpy()


def to_single(x: np.ndarray) -> np.ndarray:
    """float16 → float32, exact."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(x)).float().numpy()


def normalize_rows(x: np.ndarray) -> np.ndarray:
    """Rows of ``x`` scaled to unit length (rows of norm below 1e-12 divided by 1e-12)."""
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(n, 1e-12)


# --------------------------------------------------------------------------- coarse pass
def guard_sd(sd: np.ndarray) -> np.ndarray:
    """Per-dimension standard deviations safe to divide by: values at or below 1e-6 of the
    largest (constant dimensions) are replaced by max(largest, 1)."""
    top = float(sd.max()) if sd.size else 1.0
    return np.where(sd > 1e-6 * max(top, 1e-12), sd, max(top, 1.0))


def running_stats(total: np.ndarray, sq: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and (guarded) standard deviation, float32, from running float64 sums of n rows."""
    mu = total / max(n, 1)
    sd = guard_sd(np.sqrt(np.maximum(sq / max(n, 1) - mu * mu, 0.0)))
    return mu.astype(np.float32), sd.astype(np.float32)


class CoarseIndex:
    """Per-channel latent means of every entry (N×C, float16 values held as float16): the
    yaw-invariant first pass.

    Standardised over the database (running float64 sums, so appends cost O(C)), compared with
    the query's rolls by cosine, max over rolls. Rows are scored in blocks of ``BLOCK`` through
    reused buffers, so a query's working memory does not grow with the map; the standardised
    rows' norms (one float32 per entry) are cached until the next append.
    """

    BLOCK = 2048

    def __init__(self, dim: int):
        self._rows = np.zeros((64, dim), np.float16)  # lossless: pooled_descriptor gives float16 values
        self._dim = dim
        self._n = 0
        self._sum = np.zeros(dim, np.float64)
        self._sq = np.zeros(dim, np.float64)
        self._norm: np.ndarray | None = None
        self._work = None

    def __len__(self) -> int:
        return self._n

    @staticmethod
    def describe(latents: np.ndarray) -> np.ndarray:
        return pooled_descriptor(latents, blocks=1)

    def add(self, latents: np.ndarray) -> None:
        """Append the coarse descriptors of k×C×W latents."""
        rows = self.describe(latents)
        self._store(to_half(rows))
        self._n += len(rows)
        r = rows.astype(np.float64)
        self._sum += r.sum(axis=0)
        self._sq += np.square(r).sum(axis=0)
        self._norm = None

    def _store(self, rows: np.ndarray) -> None:
        k = len(rows)
        if self._n + k > len(self._rows):
            grown = np.zeros((max(2 * len(self._rows), self._n + k), self._dim), np.float16)
            grown[: self._n] = self._rows[: self._n]
            self._rows = grown
        self._rows[self._n : self._n + k] = rows

    def _block(self, s: int, k: int) -> np.ndarray:
        """Rows s … s+k−1 (float16)."""
        return self._rows[s : s + k]

    @property
    def nbytes(self) -> int:
        """Bytes of rows held in memory."""
        return self._n * self._dim * 2

    def scores(self, latents: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Cosine similarity (max over the query's rolls) of entries ``idx`` to the query latents."""
        import torch

        mu, sd = running_stats(self._sum, self._sq, self._n)
        q = (self.describe(latents) - mu) / sd
        q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
        w = torch.from_numpy((q / sd).astype(np.float32).T.copy())  # C×R: u·q = x·w − μ·w
        wmu = torch.from_numpy(mu) @ w
        mu_t, isd = torch.from_numpy(mu), torch.from_numpy((1.0 / sd).astype(np.float32))
        if self._work is None:  # reused: fresh multi-MB buffers would page-fault on every query
            self._work = tuple(torch.empty((self.BLOCK, self._dim), dtype=torch.float32) for _ in range(2))
        out = np.empty(self._n, np.float32)
        norm = self._norm if self._norm is not None else np.empty(self._n, np.float32)
        with torch.inference_mode():
            for s in range(0, self._n, self.BLOCK):
                k = min(self.BLOCK, self._n - s)
                x, u = self._work[0][:k], self._work[1][:k]
                x.copy_(torch.from_numpy(self._block(s, k)))
                if self._norm is None:
                    torch.sub(x, mu_t, out=u).mul_(isd)
                    norm[s : s + k] = torch.linalg.vector_norm(u, dim=1).clamp_min_(1e-12).numpy()
                dots = (x @ w - wmu).amax(dim=1).numpy()
                out[s : s + k] = dots / norm[s : s + k]
        self._norm = norm
        return out[np.asarray(idx, dtype=np.int64)]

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


_QSTEP = 127  # query split: w ≈ s·(a0 + a1/127 + a2/127²), every |a| ≤ 63 (the int8 GEMM's 7-bit activations)


def _split_query(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A D×R float matrix as int8 D×3R columns [a0, a1, a2] (|a| ≤ 63) and scales s (R):
    w ≈ s·(a0 + a1/127 + a2/127²), ~20 bits of the query against int8 database rows."""
    w = np.asarray(w, np.float64)
    s = np.maximum(np.abs(w).max(axis=0), 1e-30) / 63.0
    r, parts = w / s, []
    for _ in range(3):
        a = np.clip(np.rint(r), -63, 63)
        parts.append(a)
        r = (r - a) * _QSTEP
    return np.concatenate(parts, axis=1).astype(np.int8), s


_FAST: list = []  # [bool]: torch's quantized int8 GEMM gives exact products here (checked once)


def _quantized_ops():
    """Whether torch's dynamic int8 linear (FBGEMM / oneDNN) is here and gives exact products."""
    if not _FAST:
        _FAST.append(False)
        try:
            rng = np.random.default_rng(0)
            a = rng.integers(-127, 128, (64, 512)).astype(np.int8)
            b = rng.integers(-63, 64, (512, 5)).astype(np.int8)
            b[:3, 0] = (63, -63, 63)
            got = _packed_mm(_pack(a), b)
            _FAST[0] = bool(np.array_equal(got, _exact_mm(a, b)))
        except Exception:  # no quantized engine, an API change: the exact float64 path serves
            _FAST[0] = False
    return _FAST[0]


def _pack(q8: np.ndarray):
    """int8 rows (N×D) prepacked as the weight of an int8 linear (per-row scale 1, zero point 0)."""
    import warnings

    import torch

    n = len(q8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the quantized tensor API is deprecated; without it the float64 path serves
        w = torch._make_per_channel_quantized_tensor(torch.from_numpy(np.ascontiguousarray(q8)),
                                                     torch.ones(n, dtype=torch.float64),
                                                     torch.zeros(n, dtype=torch.long), 0)
        return torch.ops.quantized.linear_prepack(w, None)


def _packed_mm(packed, b: np.ndarray) -> np.ndarray:
    """rows @ b (N×K float32) for prepacked int8 rows and int8 b (D×K, |b| ≤ 63). A sentinel
    input row spanning ±63.5 pins the activation scale to 1 (7-bit range, zero point 64), so
    every product is an exact integer sum, rounded once to float32."""
    import torch

    x = np.zeros((b.shape[1] + 1, b.shape[0]), np.float32)
    x[:-1] = b.T
    x[-1, :2] = (-63.5, 63.5)
    with torch.inference_mode():
        out = torch.ops.quantized.linear_dynamic(torch.from_numpy(x), packed, True)
    return np.ascontiguousarray(out.numpy()[:-1].T)


def _exact_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b of int8 matrices as exact float64 sums (|sums| < 2^53), rounded once to float32."""
    out = np.empty((len(a), b.shape[1]), np.float32)
    bf = b.astype(np.float64)
    for s in range(0, len(a), 1024):
        out[s : s + 1024] = a[s : s + 1024].astype(np.float64) @ bf
    return out


class PackedRows:
    """int8 rows kept for fast exact products with split queries (prepacked once when the
    quantized kernel is exact here, else multiplied in float64)."""

    def __init__(self, q8: np.ndarray):
        self.q8 = np.ascontiguousarray(q8)
        self._packed = None

    def __len__(self) -> int:
        return len(self.q8)

    @property
    def fast(self) -> bool:
        """Whether products go through the prepacked int8 kernel."""
        return len(self.q8) > 16 and _quantized_ops()

    def mm(self, b: np.ndarray) -> np.ndarray:
        if self.fast:
            if self._packed is None:
                self._packed = _pack(self.q8)
            return _packed_mm(self._packed, b)
        return _exact_mm(self.q8, b)


def _int_mm(a, b: np.ndarray) -> np.ndarray:
    """a @ b (float32 of the exact integer sums) for int8 rows ``a`` (array or :class:`PackedRows`)
    and a split query ``b``."""
    return a.mm(b) if isinstance(a, PackedRows) else _exact_mm(a, b)  # packing costs more than one product


def dot_int8(rows, scale: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(rows · scale) @ w.T for int8 ``rows`` (N×D array or :class:`PackedRows`, per-row
    ``scale``) and float w (R×D): float32 N×R."""
    R = len(w)
    if len(rows) == 0:
        return np.zeros((0, R), np.float32)
    q8, s = _split_query(np.asarray(w).T)
    acc = _int_mm(rows, q8).astype(np.float64)
    dots = (acc[:, :R] + acc[:, R : 2 * R] / _QSTEP + acc[:, 2 * R :] / _QSTEP**2) * s[None, :]
    return (dots * scale[:, None]).astype(np.float32)

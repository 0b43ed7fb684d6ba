"""General coder for points no laser takes: a uniform xyz grid, sorted, delta-coded.

Points are quantised to a cubic grid of step s (half-diagonal √3·s/2 ≤ e), sorted by (x, y, z)
cell and coded as deltas: Δx ≥ 0, then Δy and Δz with a context telling whether the coordinates
before them were equal. Any finite cloud fits (merged maps, shuffled files, solid-state scans);
cells beyond 2^38 steps from the origin are left to the raw section.
"""

from __future__ import annotations

import numpy as np

from ..tables import LEVEL_P, quantize_table
from .coder import NTOK, TNRAW, Decoder, Encoder, Tables, tokenize, zigzag

LIMIT = 1 << 38
_CHUNK = 1 << 18  # points or cells a pass takes at a time: the temporaries stay small


def grid(p: np.ndarray, step: float, origin: np.ndarray, dtype=np.int64) -> tuple[np.ndarray, np.ndarray]:
    """(cells N×3, ok mask) for points p: round((p − origin) / step), in chunks; ``dtype`` int32
    where the caller knows every cell fits it."""
    n = len(p)
    cells, ok = np.empty((n, 3), dtype), np.empty(n, bool)
    for s in range(0, n, _CHUNK):
        q = np.subtract(p[s:s + _CHUNK], origin, dtype=np.float64)
        q /= step
        np.round(q, out=q)
        okc = (q >= 0).all(axis=1) & (q < LIMIT).all(axis=1)
        q[~okc] = 0
        cells[s:s + len(q)] = q
        ok[s:s + len(q)] = okc
    return cells, ok


def cells_xyz(q: np.ndarray, step: float, origin: np.ndarray) -> np.ndarray:
    """origin + q·step (float64)."""
    out = q.astype(np.float64)
    out *= step
    out += origin
    return out


def sort_order(q: np.ndarray) -> np.ndarray:
    """The stable order of the cells by (x, y, z): one sort of a packed key where it fits 63 bits."""
    if len(q):
        bits = [int(q[:, j].max()).bit_length() for j in range(3)]
        if sum(bits) <= 63 and int(q.min()) >= 0:
            key = np.left_shift(q[:, 0], bits[1] + bits[2], dtype=np.int64)
            key |= np.left_shift(q[:, 1], bits[2], dtype=np.int64)
            key |= q[:, 2]
            return np.argsort(key, kind="stable")
    return np.lexsort((q[:, 2], q[:, 1], q[:, 0]))


def _streams(q: np.ndarray):
    d = np.diff(q, axis=0, prepend=np.zeros((1, 3), np.int64))
    cy = (d[:, 0] == 0).astype(np.int64)
    cz = cy * (1 + (d[:, 1] == 0))
    return d, cy, cz


def fit_tables(q: np.ndarray, bits: list | None = None) -> list[Tables]:
    """The token tables of the sorted cells ``q``, an axis at a time. With ``bits`` (a list),
    appends the ideal size in bits of :func:`encode` under them: each token's −log2 of its table
    probability plus its low bits (the ANS stream comes within a few words of it). The token
    histograms are counted in chunks of cells (the same counts as one pass)."""
    n = len(q)
    hs = [np.zeros(K * NTOK, np.int64) for K in (1, 2, 3)]
    for s in range(0, n, _CHUNK):
        c = np.asarray(q[s:s + _CHUNK], dtype=np.int64)
        prev = np.asarray(q[s - 1:s], dtype=np.int64) if s else np.zeros((1, 3), np.int64)
        d = np.diff(c, axis=0, prepend=prev)
        same_x = d[:, 0] == 0
        for a, K in ((0, 1), (1, 2), (2, 3)):
            tok = tokenize(zigzag(d[:, a]))[0]
            if a == 1:
                tok += same_x * NTOK
            elif a == 2:
                tok += same_x * (1 + (d[:, 1] == 0)) * NTOK
            hs[a] += np.bincount(tok, minlength=K * NTOK)
            del tok
    out, total = [], 0.0
    for a, K in ((0, 1), (1, 2), (2, 3)):
        h = hs[a].reshape(K, NTOK)  # as Tables.fit
        t = Tables([quantize_table(hk) for hk in h])
        out.append(t)
        if bits is not None and n:
            for k, lv in enumerate(t.levels):
                w = LEVEL_P[lv]
                used = h[k, :len(lv)] > 0
                if used.any():
                    total += float(np.sum(h[k, :len(lv)][used] * -np.log2(w[used] / w.sum())))
            total += float(np.sum(h.sum(axis=0) * TNRAW))
    if bits is not None:
        bits.append(total)
    return out


def encode(enc: Encoder, q: np.ndarray, tables: list[Tables]) -> None:
    d, cy, cz = _streams(q)
    enc.values(d[:, 0], None, tables[0])
    enc.values(d[:, 1], cy, tables[1])
    enc.values(d[:, 2], cz, tables[2])


def decode(dec: Decoder, n: int, tables: list[Tables]) -> np.ndarray:
    dx = dec.values(n, tables[0])
    cy = (dx == 0).astype(np.int64)
    dy = dec.values(cy, tables[1])
    cz = cy * (1 + (dy == 0))
    dz = dec.values(cz, tables[2])
    return np.stack([np.cumsum(dx), np.cumsum(dy), np.cumsum(dz)], axis=1)

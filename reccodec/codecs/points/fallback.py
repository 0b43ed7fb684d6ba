"""General coder for points no laser takes: a uniform xyz grid, sorted, delta-coded.

Points are quantised to a cubic grid of step s (half-diagonal √3·s/2 ≤ e), sorted by (x, y, z)
cell and coded as deltas: Δx ≥ 0, then Δy and Δz with a context telling whether the coordinates
before them were equal. Any finite cloud fits (merged maps, shuffled files, solid-state scans);
cells beyond 2^38 steps from the origin are left to the raw section.
"""

from __future__ import annotations

import numpy as np

from .coder import Decoder, Encoder, Tables, tokenize, zigzag

LIMIT = 1 << 38


def grid(p: np.ndarray, step: float, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cells N×3 int64, ok mask) for points p."""
    q = np.round((p - origin) / step)
    ok = np.all((q >= 0) & (q < LIMIT), axis=1)
    return np.where(ok[:, None], q, 0).astype(np.int64), ok


def cells_xyz(q: np.ndarray, step: float, origin: np.ndarray) -> np.ndarray:
    return origin + q.astype(np.float64) * step


def sort_order(q: np.ndarray) -> np.ndarray:
    return np.lexsort((q[:, 2], q[:, 1], q[:, 0]))


def _streams(q: np.ndarray):
    d = np.diff(q, axis=0, prepend=np.zeros((1, 3), np.int64))
    cy = (d[:, 0] == 0).astype(np.int64)
    cz = cy * (1 + (d[:, 1] == 0))
    return d, cy, cz


def fit_tables(q: np.ndarray) -> list[Tables]:
    d, cy, cz = _streams(q)
    tx, _ = tokenize(zigzag(d[:, 0]))
    ty, _ = tokenize(zigzag(d[:, 1]))
    tz, _ = tokenize(zigzag(d[:, 2]))
    return [Tables.fit(tx, np.zeros(len(q), np.int64), 1), Tables.fit(ty, cy, 2), Tables.fit(tz, cz, 3)]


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

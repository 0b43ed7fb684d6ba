"""Ring-wise predictive geometry: each point as (ring, column, range, elevation and azimuth offsets).

Per point of laser k (origin lifted by the offset o_k):

- column c = round((φ - φ0_k) / Δ) on the laser's azimuth grid (phase φ0_k);
- range R = round(r / s_r), so |r - R·s_r| ≤ s_r / 2;
- azimuth offset Y = round((φ - φ0_k - c·Δ) · ρ·cos θ_k / s_t) and elevation offset
  X = round((θ - θ_k - a·cos φ̂ - b·sin φ̂) · ρ / s_t), with ρ = (R + ½)·s_r ≥ r: tangential
  distances in steps of s_t, so each is off by at most s_t / 2.

With s_r² + 2·s_t² ≤ (2e)², every point lies within e of its input (checked per point by the
encoder after float32 rounding; a point that misses goes to the fallback).
"""

from __future__ import annotations

import numpy as np


def lg(v: np.ndarray) -> np.ndarray:
    """floor(log2(1 + |v|)), exact integer arithmetic below 2^53."""
    return np.frexp(np.abs(v).astype(np.float64) + 1.0)[1].astype(np.int64) - 1


class Frame:
    """The geometric constants both sides share."""

    def __init__(self, el_deg, off, phase, tilt, s_r: float, s_t: float, daz: float):
        self.el = np.radians(np.asarray(el_deg, dtype=np.float64))
        self.off = np.asarray(off, dtype=np.float64)
        self.phase = np.asarray(phase, dtype=np.float64)
        self.tilt = np.asarray(tilt, dtype=np.float64)
        self.s_r, self.s_t, self.daz = float(s_r), float(s_t), float(daz)
        self.ncol = int(np.ceil(2 * np.pi / self.daz))
        self.cos_el = np.cos(self.el)

    def quantize(self, p: np.ndarray, ring: np.ndarray, phi: np.ndarray | None = None):
        """(c, R, X, Y, err) for points p (N×3 float64) of the given rings (azimuths ``phi``);
        err bounds each point's distance to its decoded position (before float32 rounding)."""
        x, y = p[:, 0], p[:, 1]
        zz = p[:, 2] - self.off[ring]
        rxy = np.sqrt(x * x + y * y)
        r = np.sqrt(rxy * rxy + zz * zz)
        cphi, sphi = x / rxy, y / rxy
        R = np.round(r / self.s_r)
        rho = (R + 0.5) * self.s_r
        phi = np.arctan2(y, x) if phi is None else phi
        u = np.mod(phi - self.phase[ring] + self.daz / 2, 2 * np.pi) - self.daz / 2
        c = np.clip(np.floor(u / self.daz + 0.5), 0, self.ncol - 1)
        sy = rho * self.cos_el[ring] / self.s_t
        du = u - c * self.daz
        Y = np.round(du * sy)
        dphi = du - Y / sy  # azimuth error
        th_m = self.el[ring] + self.tilt[0] * cphi + self.tilt[1] * sphi
        dth = np.arctan2(zz, rxy) - th_m
        X = np.round(dth * rho / self.s_t)
        # elevation error: quantisation plus the tilt model seen at the decoded azimuth
        eth = np.abs(dth - X * self.s_t / rho) + np.hypot(self.tilt[0], self.tilt[1]) * np.abs(dphi)
        # |p - p^|^2 = dr^2 + 2 r r^ (1 - cos g) <= dr^2 + r r^ (dth^2 + cos th cos th^ dphi^2)
        rh = R * self.s_r
        cth = rxy / np.maximum(r, 1e-300)
        err2 = (r - rh) ** 2 + r * rh * (eth * eth + cth * np.minimum(cth + eth, 1.0) * dphi * dphi)
        return c.astype(np.int64), R.astype(np.int64), X.astype(np.int64), Y.astype(np.int64), np.sqrt(err2)

    def xyz(self, ring, c, R, X, Y) -> np.ndarray:
        """The decoded points (float64)."""
        R = R.astype(np.float64)
        rho = (R + 0.5) * self.s_r
        sy = rho * self.cos_el[ring] / self.s_t
        phi = self.phase[ring] + c.astype(np.float64) * self.daz + Y.astype(np.float64) / sy
        cp, sp = np.cos(phi), np.sin(phi)
        th = self.el[ring] + X.astype(np.float64) * self.s_t / rho
        if self.tilt[0] or self.tilt[1]:
            th += self.tilt[0] * cp + self.tilt[1] * sp
        r = R * self.s_r
        rxy = r * np.cos(th)
        out = np.empty((len(R), 3))
        out[:, 0] = rxy * cp
        out[:, 1] = rxy * sp
        out[:, 2] = self.off[ring] + r * np.sin(th)
        return out


# --------------------------------------------------------------------------- contexts


class RingLayout:
    """Rings in coding order, their point ranges, references and decoding steps.

    Ring 0 is decoded first on its own; then steps of ``lanes`` consecutive rings, each ring
    referring to the ring ``lanes`` places before it (rings 1..lanes to ring 0), or further up
    when that one is empty. A step depends only on earlier steps, so it decodes as one batch.
    """

    def __init__(self, counts: np.ndarray):
        self.counts = counts.astype(np.int64)
        L = len(self.counts)
        self.start = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        self.n = int(self.start[-1])
        self.rings = np.flatnonzero(self.counts).tolist()
        self.lanes = G = max(1, -(-L // 64))
        ref = []
        for i in range(L):
            j = -1 if i == 0 else (0 if i <= G else i - G)
            while j > 0 and self.counts[j] == 0:
                j = j - G if j > G else 0
            ref.append(j if j >= 0 and self.counts[j] > 0 else -1)
        self.ref = ref
        bounds = [0, 1] + list(range(1 + G, L, G)) + [L] if L > 1 else [0, L]
        bounds = sorted(set(min(b, L) for b in bounds))
        self.steps = [(bounds[k], bounds[k + 1]) for k in range(len(bounds) - 1)]


def range_contexts(dc, B, hasB, first, treset: int, dtyp: int):
    """(reset mask, context class) of range residuals over whole rings; B = reference-ring ranges."""
    reset = first | (dc > treset)
    Bp = np.empty_like(B)
    Bp[1:] = B[:-1]
    Bp[first] = B[first]
    act = np.minimum(lg(B - Bp), 7)
    dcb = np.where(reset, 2, dc > dtyp)
    rb = (B >= 512).astype(np.int64) + (B >= 2048)
    return reset, np.where(hasB, act * 9 + dcb * 3 + rb, N_RCTX - 1)


def reference_index(lay, c: np.ndarray) -> np.ndarray:
    """Per ring point: the index of the point of its reference ring whose column is nearest
    (ties: the left one), or -1 without a reference. Points are sorted by ring, then column."""
    L = len(lay.counts)
    pos = np.repeat(np.arange(L, dtype=np.int64), lay.counts)
    ref = np.asarray(lay.ref + [-1], dtype=np.int64)[pos] if L else pos
    jref = np.full(len(c), -1, dtype=np.int64)
    has = np.flatnonzero(ref >= 0)
    if len(has) == 0:
        return jref
    key = (pos << 32) | c
    a = ref[has]
    cq = c[has]
    j = np.searchsorted(key, (a << 32) | cq)
    lo, hi = lay.start[a], lay.start[a + 1] - 1
    jl = np.clip(j - 1, lo, hi)
    jr = np.clip(j, lo, hi)
    jref[has] = np.where(np.abs(c[jl] - cq) <= np.abs(c[jr] - cq), jl, jr)
    return jref


N_RCTX = 8 * 9 + 1


def offset_contexts(eR: np.ndarray, reset: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Contexts of the elevation and azimuth offsets: range jump, reset, range octave (4 classes)."""
    rb = np.clip(lg(R) - 8, 0, 3)
    return (np.minimum(lg(eR), 3) + 4 * reset) * 4 + rb


N_OCTX = 32

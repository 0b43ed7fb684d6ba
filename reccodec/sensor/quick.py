"""The first look of ``--sensor auto`` and of the ``points`` codec: which preset's laser table a
cloud's elevations agree with, from a few thousand points and no ring ids.

Points are drawn at random (:data:`SAMPLE` of them, a fixed draw for a given cloud, so no
period of the file's order aliases with it) and their elevations compared with each preset's
lasers: a point's residual to its nearest laser, as a share ``r`` of that laser's neighbour
spacing, scores ``1 − 12 r²``. Points between lasers score −2, points on them +1, an elevation
spread that knows nothing of the table 0 on average. Far points weigh most (near returns smear:
laser origin offsets, motion in a de-skewed scan). A preset wins when its score stands out
(:data:`MIN_SCORE`, :data:`MARGIN` over the runner-up) and its lasers within the cloud's
elevation span hold points (:data:`COVERAGE`). Where none wins, the mount's tilt is searched
(:func:`.cluster.search_tilt`) and the presets are scored again with it removed.

No per-point Python, no clustering: a handful of vectorised passes over the sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .core import PRESETS
from .cluster import search_tilt
from .lasers import neighbour_gaps, rotate, tilt_matrix
from .refine import sinusoid

__all__ = ["Look", "first_look", "sample", "preset_scores", "comb_score", "azimuth_cover", "refine_tilt", "rotation_tilt", "SAMPLE", "MIN_SCORE", "MARGIN", "COVERAGE", "STRONG"]

#: Points a first look draws.
SAMPLE = 4000
#: The least score a preset wins with ...
MIN_SCORE = 0.15
#: ... at this multiple of the runner-up's at least.
MARGIN = 1.6
#: A straight look this sure is taken without looking for a tilt.
STRONG = 0.5
#: Share of a preset's lasers within the cloud's elevation span that must hold points.
COVERAGE = 0.7
#: Horizontal range (m) beyond which points carry the score (where 300 or more are).
FAR = 12.0
#: Points of the sample the tilt is searched on (the refinement against a preset uses all).
TILT_SEARCH_POINTS = 2000
#: The tilt search's smoothing (degrees) round by round.
TILT_SIGMAS = (2.0, 1.0, 0.5, 0.3)
#: Tilts below this (degrees) leave a preset's table as it is; above, the table carries it.
SMALL_TILT = 1.0


@dataclass
class Look:
    """What a first look found: ``preset`` (a name or None), its ``score`` and the runner-up's,
    the share of the sampled points on the preset's lasers (``share``), the mount's ``tilt``
    (roll, pitch degrees, or None) and the ``sample`` it looked at (N×3 float64, finite)."""

    preset: str | None
    score: float
    runner_up: float
    share: float
    tilt: tuple[float, float] | None
    sample: np.ndarray
    points: int

    def summary(self) -> str:
        if self.preset is None:
            return f"no preset's lasers agree (best score {self.score:.2f})"
        n = len(PRESETS[self.preset].lasers)
        s = (f"{n} rings of preset {self.preset} in the elevations of {len(self.sample)} of {self.points} points, "
             f"{100 * self.share:.1f}% of them on a ring (score {self.score:.2f}, next {self.runner_up:.2f})")
        if self.tilt is not None:
            s += f", tilt {self.tilt[0]:+.2f}/{self.tilt[1]:+.2f} deg"
        return s


def sample(points: np.ndarray, m: int = SAMPLE) -> np.ndarray:
    """About ``m`` finite points of the N×3 (or wider) array ``points`` away from the origin, as
    float64: the same draw for the same cloud."""
    xyz = np.asarray(points)
    n = len(xyz)
    idx = _draw(n, m) if n > m else np.arange(n)
    with np.errstate(invalid="ignore", over="ignore"):
        p = xyz[idx, :3].astype(np.float64)
        r2 = np.einsum("ij,ij->i", p, p)
    return p[np.isfinite(r2) & (r2 > 1e-6)]


_DRAWS: dict = {}


def _draw(n: int, m: int) -> np.ndarray:
    """``default_rng(n).integers(0, n, m)``, kept for the last few (n, m)."""
    idx = _DRAWS.get((n, m))
    if idx is None:
        if len(_DRAWS) >= 8:
            _DRAWS.clear()  # (atomic, where threads share the cache)
        idx = _DRAWS[(n, m)] = np.random.default_rng(n).integers(0, n, m)
        idx.flags.writeable = False
    return idx


_TABLES: dict = {}
#: Elevation grid (degrees) of the nearest-laser lookup.
_BIN = 0.005
_NBIN = int(180.0 / _BIN) + 1


def _tables() -> dict:
    """Per preset with a table (one per distinct table): elevations (ascending), offsets (or
    None), neighbour gaps, fan edges, and the nearest laser of every cell of a fine elevation
    grid over ±90 degrees."""
    if not _TABLES:
        seen = set()
        centres = -90.0 + (np.arange(_NBIN) + 0.5) * _BIN
        for name, s in PRESETS.items():
            t = s.lasers
            if t is None or t in seen:
                continue
            seen.add(t)
            o = np.argsort(np.asarray(t.elevations))  # ascending
            e = np.asarray(t.elevations, dtype=np.float64)[o]
            off = t.offset_array()[o]
            g = neighbour_gaps(e)
            lut = np.searchsorted(0.5 * (e[1:] + e[:-1]), centres).astype(np.int32)
            _TABLES[name] = (e, off if np.any(off) else None, g, e[0] - 0.5 * g[0], e[-1] + 0.5 * g[-1], lut)
    return _TABLES


_CELLS: dict = {}


def _cells(name: str):
    """Per cell of preset ``name``'s lookup grid, its nearest laser's elevation and gap."""
    c = _CELLS.get(name)
    if c is None:
        e, _, g, _, _, lut = _tables()[name]
        c = _CELLS[name] = (e[lut], g[lut])
    return c


def _cell(el: np.ndarray) -> np.ndarray:
    c = el + 90.0
    c *= 1.0 / _BIN
    np.maximum(c, 0.0, out=c)
    np.minimum(c, _NBIN - 1.0, out=c)
    return c.astype(np.int64)


class _View:
    """A sample's elevations as the scores see them: per point the horizontal range, height,
    elevation (degrees), its cell of the lookup grid and its weight."""

    def __init__(self, p: np.ndarray):
        self.p = p
        self.rho = rho = np.hypot(p[:, 0], p[:, 1])
        self.z = z = p[:, 2]
        self.el = np.degrees(np.arctan2(z, rho))
        self.cell = _cell(self.el)
        far = rho > FAR
        w = np.minimum(rho, 60.0) ** 2
        self.w = w * far if np.count_nonzero(far) >= 300 else w
        self.wsum = max(float(self.w.sum()), 1e-12)
        self._dodeg = None

    @property
    def dodeg(self) -> np.ndarray:
        """The apparent elevation seen from a laser origin o above: el − o·ρ/(ρ² + z²), first order."""
        if self._dodeg is None:
            rho, z = self.rho, self.z
            self._dodeg = np.degrees(rho / np.maximum(rho * rho + z * z, 1e-12))
        return self._dodeg

    def residuals(self, name: str):
        """(nearest laser, residual as a share of its spacing, inside the fan) per point."""
        e, off, g, lo, hi, lut = _tables()[name]
        k = lut[self.cell]
        a = self.el
        if off is not None:
            a = self.el - off[k] * self.dodeg
            k = lut[_cell(a)]
        r = e[k]
        np.subtract(a, r, out=r)
        r /= g[k]
        inside = a > lo
        inside &= a < hi
        return k, r, inside


def preset_scores(p: np.ndarray, names=None) -> list[tuple[float, float, bool, str]]:
    """(score, share on a laser, coverage met, name) per preset table (``names``: these only)
    for the points ``p`` (N×3, sensor frame), best first. The score's kernel is 1 − 12 r² (r: the
    residual as a share of the laser's spacing, |r| ≤ ½), whose mean over a spread uniform
    across the lasers is 0."""
    return _scores(_View(p), names)


def _scores(v: _View, names=None) -> list[tuple[float, float, bool, str]]:
    """:func:`preset_scores` of a sample's view."""
    p = v.p
    srt = np.sort(v.el[:: max(1, len(v.el) // 512)])
    lo_el, hi_el = (float(srt[int(0.01 * (len(srt) - 1))]), float(srt[int(0.99 * (len(srt) - 1))])) if len(srt) else (0, 0)
    out = []
    for name in names or _tables():
        k, r2, inside = v.residuals(name)
        r2 *= r2  # in place: min(r², ¼), then 1 − 12·that
        np.minimum(r2, 0.25, out=r2)
        on = r2 <= 0.0625
        on &= inside
        r2 *= 12.0
        np.subtract(1.0, r2, out=r2)
        score = float((v.w * inside) @ r2) / v.wsum
        share = float(np.count_nonzero(on)) / max(len(p), 1)
        # the lasers inside the cloud's span hold points (a table with twice the lasers of the
        # sensor would score as well, with every other laser empty)
        e = _tables()[name][0]
        span = (e >= lo_el) & (e <= hi_el)
        held = np.zeros(len(e), dtype=bool)
        held[k[on]] = True
        ns = int(np.count_nonzero(span))
        cov = bool(ns == 0 or np.count_nonzero(held & span) >= COVERAGE * ns)
        out.append((score, share, cov, name))
    out.sort(key=lambda v: -v[0])
    return out


def azimuth_cover(p: np.ndarray, sectors: int = 72) -> float:
    """Share of a turn of azimuth the points ``p`` (N×3) cover: the share of ``sectors`` equal
    sectors holding at least a fifth of their even share of the points."""
    if len(p) == 0:
        return 0.0
    sec = ((np.arctan2(p[:, 1], p[:, 0]) + math.pi) * (sectors / (2 * math.pi))).astype(np.int64)
    cnt = np.bincount(np.minimum(sec, sectors - 1), minlength=sectors)
    return float(np.count_nonzero(cnt >= 0.2 * len(p) / sectors)) / sectors


def comb_score(p: np.ndarray, table) -> float:
    """The score of :func:`preset_scores` for any :class:`~reccodec.sensor.LaserTable` (tilt and
    offsets applied): about 0 for elevations that know nothing of its lasers (a solid-state
    sensor's pattern), well above :data:`MIN_SCORE` for a spinning sensor's rings."""
    a, rho = table.assign_rho(p, ranges=False)
    far = rho > FAR
    w = np.minimum(rho, 60.0) ** 2
    if np.count_nonzero(far) >= 300:
        w = w * far
    g = table.spacing()
    ok = a.row >= 0
    r = np.where(ok, a.residual, 0.0) / g[np.maximum(a.row, 0)]
    return float((w * ok) @ (1.0 - 12.0 * np.minimum(r * r, 0.25))) / max(float(w.sum()), 1e-12)


def _winner(scores) -> tuple[str | None, float, float, float]:
    best = scores[0]
    second = scores[1][0] if len(scores) > 1 else 0.0
    ok = best[0] >= MIN_SCORE and best[0] >= MARGIN * max(second, 0.0) and best[2]
    return (best[3] if ok else None), best[0], second, best[1]


def first_look(points: np.ndarray, tilted: bool = True) -> Look:
    """The preset whose lasers a cloud's elevations agree with, if any (:class:`Look`). With
    ``tilted``, a cloud no preset fits clearly straight (:data:`STRONG`) is looked at again with
    its mount's tilt removed, and the better of the two looks is taken; the tilt is returned
    where it is found, whether or not a preset then fits."""
    p = sample(points)
    n = len(np.asarray(points))
    if len(p) < 50:
        return Look(None, 0.0, 0.0, 0.0, None, p, n)
    v0 = _View(p)
    name, score, second, share = _winner(_scores(v0))
    straight = Look(name, score, second, share, None, p, n)
    if (name is not None and score >= STRONG) or not tilted:
        return straight
    frames = _Frames(p)
    if (name is not None and score >= 0.5 * STRONG
            and math.hypot(*_refine_tilt(frames, (0.0, 0.0), name, rounds=1)) < 0.5 * SMALL_TILT):
        return straight  # a fair score, and its residuals show no tilt
    tilt = _tilt(p, v0)
    if tilt is None:
        return straight
    # the search's tilt is good to a few tenths of a degree; each preset's lasers whose fan
    # spans the cloud's elevations take it the rest
    srt = np.sort(_Frames._frame(p[:: max(1, len(p) // 512)], tilt)[2])
    lo_el, hi_el = float(srt[int(0.02 * (len(srt) - 1))]), float(srt[int(0.98 * (len(srt) - 1))])
    cands = []
    for cand, (_, _, _, lo, hi, _) in _tables().items():
        if lo_el < lo - 1.0 or hi_el > hi + 1.0 or (hi_el - lo_el) < 0.6 * (hi - lo):
            continue
        cands.append((abs(lo_el - lo) + abs(hi_el - hi), cand))
    cands = [c for _, c in sorted(cands)]  # the fans closest to the cloud's span first
    best = None
    # first each candidate from the search's tilt; then, where none is sure, from the best of a
    # grid about it (the search missed by more than the lasers' spacing)
    for start in ("search", "grid"):
        for cand in cands:
            t = _refine_tilt(frames, tilt if start == "search" else _grid_tilt(frames, tilt, cand), cand)
            view = frames.view(t)
            sc = _scores(view, [cand])[0]
            if best is None or sc[0] > best[0][0]:
                best = (sc, t, view)
            if best[0][0] >= STRONG:
                break
        if best is not None and best[0][0] >= STRONG:
            break
    if best is None:
        return straight if name is not None else Look(None, score, second, share, tilt, p, n)
    (top, share_t, cov, cand), t, view = best
    if name is not None and top <= score:
        return straight
    rest = [o for o in _tables() if o != cand]
    second = max([o[0] for o in (_scores(view, rest) if rest else [])] + [0.0])
    ok = top >= MIN_SCORE and top >= MARGIN * max(second, 0.0) and cov
    return Look(cand if ok else None, top, second, share_t, t, p, n)


def _key(tilt) -> tuple:
    """A tilt as a cache key that tells −0.0 from 0.0 (their rotations differ in zeros' signs)."""
    r, p = float(tilt[0]), float(tilt[1])
    return (r, p, math.copysign(1.0, r), math.copysign(1.0, p))


class _Frames:
    """A sample seen through the rotations a first look tries: per tilt the rotated points,
    their horizontal ranges and elevations, of all points or of those that can lie beyond
    :data:`FAR` (3-D range over it, which a rotation keeps), each computed once."""

    def __init__(self, p: np.ndarray):
        self.p = p
        r2 = np.einsum("ij,ij->i", p, p)
        self.far_idx = np.flatnonzero(r2 > (0.999 * FAR) ** 2)
        self.pf = p[self.far_idx]
        self._full: dict = {}
        self._far: dict = {}
        self._views: dict = {}

    @staticmethod
    def _frame(p, tilt):
        q = rotate(p, tilt_matrix(tilt))
        rho = np.hypot(q[:, 0], q[:, 1])
        return q, rho, np.degrees(np.arctan2(q[:, 2], rho))

    def rotated(self, tilt):
        """(points, ρ, elevation degrees) of the whole sample rotated by ``tilt``."""
        key = _key(tilt)
        f = self._full.get(key)
        if f is None:
            f = self._full[key] = self._frame(self.p, key[:2])
        return f

    def far(self, tilt):
        """:meth:`rotated` of the points that can lie beyond FAR (rows of ``far_idx``)."""
        key = _key(tilt)
        f = self._far.get(key)
        if f is None:
            full = self._full.get(key)
            if full is not None:
                f = tuple(v[self.far_idx] for v in full)
            else:
                f = self._frame(self.pf, key[:2])
            self._far[key] = f
        return f

    def view(self, tilt) -> _View:
        key = _key(tilt)
        v = self._views.get(key)
        if v is None:
            v = self._views[key] = _View(rotate(self.p, tilt_matrix(key[:2])))
        return v


def refine_tilt(p: np.ndarray, tilt, name: str, rounds: int = 3):
    """``tilt`` (roll, pitch degrees) refined against preset ``name``'s lasers: the sinusoid in
    azimuth that the sample's residuals to their nearest lasers share, taken off, up to
    ``rounds`` times (the points within a third of a spacing of a laser, far ones only)."""
    return _refine_tilt(_Frames(np.asarray(p, dtype=np.float64)), tilt, name, rounds)


def _refine_tilt(frames: _Frames, tilt, name: str, rounds: int = 3):
    roll, pitch = tilt
    e, off, g, lo, hi, lut = _tables()[name]
    for _ in range(rounds):
        q, rho, el = frames.far((roll, pitch))
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        k = lut[_cell(el)]
        if off is not None:
            el = el - off[k] * np.degrees(rho / np.maximum(rho * rho + z * z, 1e-12))
            k = lut[_cell(el)]
        res = el - e[k]
        near = np.flatnonzero((np.abs(res) <= 0.35 * g[k]) & (rho > FAR) & (el > lo) & (el < hi))
        if len(near) < 50:
            break
        ab = sinusoid(x[near], y[near], rho[near], res[near])
        if ab is None:
            break
        roll, pitch = roll - float(ab[0]), pitch + float(ab[1])
        if math.hypot(*ab) < 0.01:
            break
    return (roll, pitch)


_GRIDS: dict = {}


def grid_tilt(p: np.ndarray, tilt, name: str, span: float = 0.9, step: float = 0.15, m: int = 400):
    """The tilt of a grid (±``span`` degrees in ``step``s of roll and pitch about ``tilt``) that
    scores best against preset ``name``'s lasers, on ``m`` of the far points: a small change of
    tilt moves a point's elevation by Δroll·sin φ − Δpitch·cos φ, so one rotation serves the
    whole grid."""
    return _grid_tilt(_Frames(np.asarray(p, dtype=np.float64)), tilt, name, span, step, m)


def _grid_tilt(frames: _Frames, tilt, name: str, span: float = 0.9, step: float = 0.15, m: int = 400):
    q, rho, el = frames.far(tilt)
    far = np.flatnonzero(rho > FAR)
    if len(far) < 100:
        q, rho, el = frames.rotated(tilt)
        far = np.arange(len(q))
    far = far[:: max(1, len(far) // m)]
    q, rho, el = q[far], rho[far], el[far]
    s, c = q[:, 1] / rho, q[:, 0] / rho
    e, off, g, lo, hi, lut = _tables()[name]
    if off is not None:
        k0 = lut[_cell(el)]
        el = el - off[k0] * np.degrees(rho / (rho * rho + q[:, 2] ** 2))
    ce, cg = _cells(name)
    grid = _GRIDS.get((span, step))
    if grid is None:
        d = np.arange(-span, span + 1e-9, step)
        grid = _GRIDS[(span, step)] = tuple(v.ravel() for v in np.meshgrid(d, d, indexing="ij"))
    dr, dp = grid
    # el + Δroll·s − Δpitch·c, in place (the same sums)
    a = np.multiply.outer(dr, s)
    a += el
    a -= np.multiply.outer(dp, c)
    # |Δ| <= span·(|sin| + |cos|): well inside ±90 degrees the cells need no clamping
    reach = span * 1.5 + 0.01
    if len(el) and float(el.min()) - reach > -89.0 and float(el.max()) + reach < 89.0:
        cell = a + 90.0
        cell *= 1.0 / _BIN
        cell = cell.astype(np.int64)
    else:
        cell = _cell(a)
    r = ce[cell]
    np.subtract(a, r, out=r)
    r /= cg[cell]
    inside = (a > lo) & (a < hi)
    r *= r
    np.minimum(r, 0.25, out=r)
    r *= 12.0
    np.subtract(1.0, r, out=r)
    r *= inside
    score = np.sum(r, axis=1)
    i = int(np.argmax(score))
    return rotation_tilt(tilt_matrix((float(dr[i]), float(dp[i]))) @ tilt_matrix(tilt))


def _tilt(p: np.ndarray, view: "_View | None" = None):
    """The mount's tilt (roll, pitch degrees) from the sampled points, or None: the first-order
    search, then once more with that rotation removed (the shift is first order in the tilt).
    ``view``: the sample's :class:`_View`, whose ranges and elevations it reuses."""
    step = max(1, len(p) // TILT_SEARCH_POINTS)
    p = p[::step]
    rho = np.hypot(p[:, 0], p[:, 1]) if view is None else view.rho[::step]
    el = None if view is None else view.el[::step]
    tilt = search_tilt(rho, p[:, 2], np.arctan2(p[:, 1], p[:, 0]), sigmas=TILT_SIGMAS, el=el)
    if tilt is None or math.hypot(*tilt) < 2.0:
        return tilt
    R = tilt_matrix(tilt)
    q = rotate(p, R)
    more = search_tilt(np.hypot(q[:, 0], q[:, 1]), q[:, 2], np.arctan2(q[:, 1], q[:, 0]), max_deg=3.0,
                        min_tilt=0.0, sigmas=TILT_SIGMAS[-2:])
    if more is None:
        return tilt
    # compose: the residual rotation after the first, as (roll, pitch) of the product
    return rotation_tilt(tilt_matrix(more) @ R)


def rotation_tilt(R: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) degrees of the R_y(pitch)·R_x(roll) that takes the cloud's up axis where
    ``R`` does (a spinning sensor's yaw is immaterial: only its spin axis counts)."""
    # the sensor's spin axis in the cloud frame is R^T·ẑ; R_y(b)·R_x(a) maps the axis
    # (sin b·cos a... ) solved from its last row: R[2] = (-sin b, cos b·sin a, cos b·cos a)
    n = R[2] / np.linalg.norm(R[2])
    pitch = -math.asin(max(-1.0, min(1.0, float(n[0]))))
    roll = math.atan2(float(n[1]), float(n[2]))
    return (math.degrees(roll), math.degrees(pitch))

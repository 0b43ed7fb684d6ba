"""Per-laser table of a spinning LiDAR: elevations, vertical origin offsets, azimuth step, tilt.

A laser k fires along elevation ``e_k`` from an origin ``o_k`` metres above the sensor origin,
so a return at horizontal range ρ and height z belongs to it when ``atan2(z − o_k, ρ) ≈ e_k``
(the *apparent* elevation of a near return is higher than ``e_k`` when ``o_k > 0``). This is
how MPEG G-PCC's predictive geometry describes a spinning LiDAR. ``tilt`` (roll, pitch in
degrees) is the rotation ``R = R_y(pitch)·R_x(roll)`` that takes the cloud's frame to the
sensor's, for sensors mounted tilted on the vehicle.

One :class:`LaserTable` serves the sensor model (projection rows, ``--sensor auto``), the
simulator's beams and the ``points`` codec, which codes against any table and carries it in
its payload. :func:`nearest_lasers` is the one ring assigner: :meth:`LaserTable.assign` and the
``points`` codec's per-ring refit both use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import CodecError, SensorError

__all__ = ["LaserTable", "LaserTableError", "Assignment", "nearest_lasers", "nearest_laser_angles", "tilt_matrix", "rotate", "MAX_LASERS"]

#: The most lasers a table may have (the ``points`` payload's limit too).
MAX_LASERS = 1024


class LaserTableError(SensorError, CodecError):
    """An impossible laser table. It is a :class:`SensorError` (a sensor's table, ``--sensor``)
    and a :class:`CodecError` (a table the ``points`` codec was given) alike, so callers that
    catch either see it."""


def tilt_matrix(tilt: "tuple[float, float] | None") -> np.ndarray:
    """R = R_y(pitch)·R_x(roll) (cloud frame → sensor frame) for ``tilt`` = (roll, pitch) degrees."""
    if tilt is None:
        return np.eye(3)
    a, b = math.radians(tilt[0]), math.radians(tilt[1])
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    return ry @ rx


def rotate(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``p @ R.T`` for an N×3 array, column by column (no BLAS call: fast and thread-free)."""
    p = np.asarray(p, dtype=np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    out = np.empty((len(p), 3))
    for i in range(3):
        out[:, i] = R[i, 0] * x + R[i, 1] * y + R[i, 2] * z
    return out


def nearest_lasers(el: np.ndarray, off: np.ndarray, rxy: np.ndarray, z: np.ndarray,
                   iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The nearest laser of every point by apparent elevation, and that elevation (degrees).

    ``el`` (degrees) and ``off`` (metres) are the lasers' elevations and origin heights, in any
    order; ``rxy`` and ``z`` the points' horizontal range and height. A point goes to the laser
    whose elevation cell (halfway to its neighbours) holds ``atan2(z, ρ)``, then, ``iterations``
    times, the cell holding ``atan2(z − o_k, ρ)`` seen from that laser's origin. Returns the
    laser index per point (every point gets one, non-finite ones included; the caller sets its
    own tolerance or fan edges) and ``atan2(z − o_k, ρ)`` in degrees.
    """
    k, a = nearest_laser_angles(el, off, rxy, z, iterations)
    return k, np.degrees(a)


def nearest_laser_angles(el, off, rxy, z, iterations: int = 2, angles: bool = True):
    """:func:`nearest_lasers` with the angle ``atan2(z − o_k, ρ)`` in radians (None without
    ``angles``).

    The cells are looked up by slope: ``(z − o)/ρ`` against the tangents of the cells' edges
    (arctan is monotonic), and a point within rounding of an edge, or with no finite slope, is
    placed by its angle in degrees as the cells are defined; so every point gets the laser the
    angle gives, with one arctan2 per point at most (for the angles returned)."""
    el = np.asarray(el, dtype=np.float64)
    off = np.asarray(off, dtype=np.float64)
    shape = np.broadcast_shapes(np.shape(rxy), np.shape(z))
    if np.shape(rxy) != shape or np.shape(z) != shape or len(shape) != 1:
        k, r = nearest_laser_angles(el, off, np.broadcast_to(rxy, shape).ravel(), np.broadcast_to(z, shape).ravel(),
                                    iterations, angles)
        return k.reshape(shape), None if r is None else r.reshape(shape)
    order = np.argsort(-el, kind="stable")  # top first; the identity for a sorted table
    e, o = el[order], off[order]
    n = len(e)
    # a lookup grid pays for itself on clouds several times its size
    grid = min(_Cells.GRID, np.size(z) // 4)
    cells = _Cells(0.5 * (e[::-1][1:] + e[::-1][:-1]), grid)
    slopes = cells.slopes(grid)
    offsets = bool(np.any(o))

    def place(d):  # the laser (index into e) whose cell holds atan2(d, ρ) in degrees
        if slopes is None:
            return n - 1 - cells.count(np.degrees(np.arctan2(d, rxy)))
        with np.errstate(divide="ignore", invalid="ignore"):
            s = d / rxy
        j, unsure = slopes.count(s, EDGE_SLACK)
        if unsure is not None:
            i = np.flatnonzero(unsure)
            if len(i):
                j[i] = cells.count(np.degrees(np.arctan2(d[i], rxy[i])))
        return n - 1 - j

    with np.errstate(invalid="ignore"):
        k = place(z)
        for _ in range(iterations if offsets else 0):
            kn = place(z - o[k])
            if np.array_equal(kn, k):
                break  # no laser moved: the rounds after change nothing
            k = kn
        r = (np.arctan2(z - o[k], rxy) if offsets else np.arctan2(z, rxy)) if angles else None
    return order[k], r


#: How near (in slope) a cell edge a point must lie to be placed by its angle instead.
EDGE_SLACK = 1e-10


class _Cells:
    """The count of ascending ``mids`` below each value, ``searchsorted(mids, a)``. Where the
    mids are distinct, a lookup on a grid of a quarter of their closest gap gives the count of
    mids below a quarter cell under a value's cell, and one comparison with the next mid the
    rest (NaN goes to the last cell and past every mid, as the search puts it); otherwise (or
    where the grid would pass ``grid`` cells) a binary search."""

    GRID = 1 << 16  # the most grid cells

    def __init__(self, mids: np.ndarray, grid: int = GRID):
        self.mids = mids = np.asarray(mids, dtype=np.float64)
        self.lut = None
        m = len(mids)
        if m < 2:
            return
        gap = float(np.min(np.diff(mids)))
        lo, hi = float(mids[0]), float(mids[-1])
        if not gap > 0 or not np.isfinite(lo + hi):
            return
        step = gap / 4.0
        cells = int((hi - lo) / step) + 9
        if cells > grid:
            return
        self.lo = lo - 4.0 * step
        self.inv = 1.0 / step
        self.top = cells - 1.0
        self.lut = np.searchsorted(mids, self.lo + (np.arange(cells) - 0.25) * step).astype(np.intp)
        self.ext = np.concatenate([[-np.inf], mids, [np.inf]])  # ext[j + 1] = mids[j]
        self.next = self.ext[self.lut + 1]

    def count(self, a: np.ndarray, slack: float | None = None):
        """The count of mids below each of ``a``; with ``slack``, also the mask of values within
        ``slack`` of a mid or not finite (their count is left to the caller)."""
        if self.lut is None:
            j = np.searchsorted(self.mids, a)
            return j if slack is None else (j, np.ones(len(j), bool))
        c = a - self.lo
        c *= self.inv
        np.fmin(c, self.top, out=c)  # NaN: the last cell
        np.fmax(c, 0.0, out=c)
        c = c.astype(np.intp)
        j = self.lut[c]
        j += self.next[c] < a
        if slack is None:
            return j
        with np.errstate(invalid="ignore"):
            sure = (a - self.ext[j] > slack) & (self.ext[j + 1] - a > slack)
        return j, ~sure

    def slopes(self, grid: int = GRID) -> "_Cells | None":
        """The cells of the tangents of these mids (degrees), where all lie within ±80 degrees."""
        if self.lut is None or not np.all(np.abs(self.mids) < 80.0):
            return None
        t = _Cells(np.tan(np.radians(self.mids)), grid)
        return t if t.lut is not None else None


def neighbour_gaps(e: np.ndarray) -> np.ndarray:
    """Per laser (any order), the smaller gap to an elevation neighbour (same unit as ``e``); the
    outer lasers have one neighbour, a single laser gets 1."""
    e = np.asarray(e, dtype=np.float64)
    if len(e) == 1:
        return np.ones(1)
    o = np.argsort(-e, kind="stable")
    g = -np.diff(e[o])
    out = np.empty(len(e))
    out[o] = np.minimum(np.concatenate((g[:1], g)), np.concatenate((g, g[-1:])))
    return out


@dataclass
class Assignment:
    """Nearest laser per point: ``row`` (index into the table, top first; −1 outside the fan),
    ``residual`` (degrees, apparent elevation minus the laser's), ``range`` (metres from the
    laser's origin) and ``xyz`` in the sensor frame (tilt removed)."""

    row: np.ndarray
    residual: np.ndarray
    range: np.ndarray
    xyz: np.ndarray


@dataclass(frozen=True)
class LaserTable:
    """Lasers sorted top first: ``elevations`` (degrees), ``offsets`` (metres, or None for a
    common origin), ``azimuth_step`` (degrees per firing) and optional ``tilt``.

    ``ordered=False`` accepts elevations in any order, repeats included: the ``points`` codec's
    per-ring refit keeps the lasers in ring-id order, and a table a user hands the codec needs
    no order either. :meth:`assign`, :attr:`edges` and :meth:`spacing` work in either case; a
    :class:`~reccodec.sensor.Sensor` whose rows are its lasers needs an ordered table. The flag
    takes no part in equality and is not stored by :meth:`to_dict`.

    The azimuth step defaults to 0.2 degrees; writers that know the sensor's pass its own. An
    impossible table raises :class:`LaserTableError`.
    """

    elevations: tuple[float, ...]
    offsets: tuple[float, ...] | None = None
    azimuth_step: float = 0.2
    tilt: tuple[float, float] | None = None
    ordered: bool = field(default=True, compare=False, repr=False)

    def __post_init__(self) -> None:
        try:
            el = tuple(float(v) for v in self.elevations)
            off = None if self.offsets is None else tuple(float(v) for v in self.offsets)
            step = float(self.azimuth_step)
            tilt = None if self.tilt is None else tuple(float(v) for v in self.tilt)
        except (TypeError, ValueError):
            raise LaserTableError("a laser table needs numeric elevations, offsets, azimuth step and tilt") from None
        e = np.asarray(el, dtype=np.float64)
        if not (1 <= len(e) <= MAX_LASERS):
            raise LaserTableError(f"a laser table needs 1..{MAX_LASERS} elevations")
        if not np.all(np.isfinite(e)) or np.any(np.abs(e) >= 90.0):
            raise LaserTableError("laser elevations must be finite and within (-90, 90) degrees")
        if self.ordered and np.any(np.diff(e) >= 0):
            raise LaserTableError("laser elevations must be distinct and sorted top first")
        if off is not None:
            o = np.asarray(off, dtype=np.float64)
            if o.shape != e.shape or not np.all(np.isfinite(o)) or np.any(np.abs(o) > 10.0):
                raise LaserTableError("laser offsets must be one finite value (|o| <= 10 m) per laser")
        if not (math.isfinite(step) and 0.001 <= step <= 10.0):
            raise LaserTableError("laser azimuth step must lie in [0.001, 10] degrees")
        if tilt is not None and not (len(tilt) == 2 and all(math.isfinite(t) and abs(t) <= 45 for t in tilt)):
            raise LaserTableError("laser tilt must be two finite angles within 45 degrees")
        object.__setattr__(self, "elevations", el)
        object.__setattr__(self, "offsets", off)
        object.__setattr__(self, "azimuth_step", step)
        object.__setattr__(self, "tilt", tilt)

    def __len__(self) -> int:
        return len(self.elevations)

    @property
    def lasers(self) -> int:
        return len(self.elevations)

    @property
    def edges(self) -> tuple[float, float]:
        """(top, bottom) edges of the fan: half a neighbour spacing beyond the outer lasers."""
        e = self.elevations if self.ordered else tuple(sorted(self.elevations, reverse=True))
        if len(e) == 1:
            return e[0] + 0.5, e[0] - 0.5
        return e[0] + 0.5 * (e[0] - e[1]), e[-1] - 0.5 * (e[-2] - e[-1])

    @property
    def columns(self) -> int:
        """Firings per revolution, 360 / azimuth step."""
        return max(1, int(round(360.0 / self.azimuth_step)))

    def offset_array(self) -> np.ndarray:
        """The offsets as an array, zeros for a common origin."""
        if self.offsets is None:
            return np.zeros(len(self.elevations))
        return np.asarray(self.offsets, dtype=np.float64)

    def to_dict(self) -> dict:
        d = {"elevations": [float(v) for v in self.elevations], "azimuth_step": float(self.azimuth_step)}
        if self.offsets is not None:
            d["offsets"] = [float(v) for v in self.offsets]
        if self.tilt is not None:
            d["tilt"] = [float(v) for v in self.tilt]
        return d

    @classmethod
    def from_dict(cls, d: dict, ordered: bool = True) -> "LaserTable":
        """Inverse of :meth:`to_dict` (``azimuth_step`` defaults to 0.2 degrees)."""
        if not isinstance(d, dict):
            raise LaserTableError("bad laser table (not a map)")
        try:
            offs = d.get("offsets")
            tilt = d.get("tilt")
            return cls(
                elevations=tuple(float(v) for v in d["elevations"]),
                offsets=None if offs is None else tuple(float(v) for v in offs),
                azimuth_step=float(d.get("azimuth_step", 0.2)),
                tilt=None if tilt is None else (float(tilt[0]), float(tilt[1])),
                ordered=ordered,
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise LaserTableError(f"bad laser table: {exc}") from None

    @classmethod
    def coerce(cls, obj, ordered: bool = True) -> "LaserTable":
        """A table from a LaserTable (returned as is), a dict (:meth:`from_dict`), or any object
        with ``elevations``, ``azimuth_step`` and optionally ``offsets`` and ``tilt``."""
        if isinstance(obj, cls):
            return obj
        if isinstance(obj, dict):
            return cls.from_dict(obj, ordered)
        try:
            return cls(tuple(obj.elevations), getattr(obj, "offsets", None), float(obj.azimuth_step),
                       getattr(obj, "tilt", None), ordered)
        except LaserTableError:
            raise
        except Exception:
            raise LaserTableError(f"not a laser table: {type(obj).__name__}") from None

    def with_tilt(self, tilt) -> "LaserTable":
        return LaserTable(self.elevations, self.offsets, self.azimuth_step, tilt, self.ordered)

    def assign(self, xyz: np.ndarray, iterations: int = 2) -> Assignment:
        """Nearest laser for every point of an N×3 array by apparent elevation (offsets applied).

        A point belongs to the laser whose elevation is nearest to ``atan2(z − o_k, ρ)``
        (:func:`nearest_lasers`, ``iterations`` refinements of the origin); points beyond the
        fan's :attr:`edges` (or non-finite) get row −1.
        """
        return self.assign_rho(xyz, iterations)[0]

    def assign_rho(self, xyz: np.ndarray, iterations: int = 2, ranges: bool = True) -> tuple[Assignment, np.ndarray]:
        """:meth:`assign` and the points' horizontal range in the sensor frame; without
        ``ranges`` the assignment's ``range`` is None (not computed)."""
        p = np.asarray(xyz, dtype=np.float64)[:, :3]
        if self.tilt is not None:
            p = rotate(p, tilt_matrix(self.tilt))
        rho = np.hypot(p[:, 0], p[:, 1])
        z = p[:, 2]
        e = np.asarray(self.elevations, dtype=np.float64)
        offs = self.offset_array()
        n = len(e)
        k, el = nearest_lasers(e, offs, rho, z, iterations)
        with np.errstate(invalid="ignore"):
            top, bottom = self.edges
            ok = np.isfinite(el) & (el < top) & (el >= bottom)
        k = np.where(ok, k, -1)
        kc = np.clip(k, 0, n - 1)
        res = np.where(ok, el - e[kc], np.nan)
        rng = np.hypot(rho, z - offs[kc]) if ranges else None
        return Assignment(k.astype(np.int64), res, rng, p), rho

    def within(self, xyz: np.ndarray, tol, iterations: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, ρ, points in the sensor frame): per point its :meth:`assign` row where its
        residual is within ``tol`` degrees (per laser) of that laser, else −1. The test is made
        on slopes, ``(z − o_k)/ρ`` against the tangents of the bounds, and by the angle for the
        points within rounding of a bound: the same rows as testing :meth:`assign`'s residuals,
        with no arctangent for most points."""
        e = np.asarray(self.elevations, dtype=np.float64)
        tol = np.broadcast_to(np.asarray(tol, dtype=np.float64), e.shape)
        top, bottom = self.edges
        lo, hi = np.maximum(e - tol, bottom), np.minimum(e + tol, top)
        if not (np.all(np.abs(lo) < 80.0) and np.all(np.abs(hi) < 80.0)):
            a, rho = self.assign_rho(xyz, iterations, ranges=False)
            with np.errstate(invalid="ignore"):
                on = (a.row >= 0) & (np.abs(a.residual) <= tol[np.maximum(a.row, 0)])
            return np.where(on, a.row, -1), rho, a.xyz
        p = np.asarray(xyz, dtype=np.float64)[:, :3]
        if self.tilt is not None:
            p = rotate(p, tilt_matrix(self.tilt))
        rho = np.hypot(p[:, 0], p[:, 1])
        z = p[:, 2]
        offs = self.offset_array()
        k = nearest_laser_angles(e, offs, rho, z, iterations, angles=False)[0]
        offsets = bool(np.any(offs))
        slo, shi = np.tan(np.radians(lo)), np.tan(np.radians(hi))
        with np.errstate(invalid="ignore", divide="ignore"):
            sl = (z - offs[k]) / rho if offsets else z / rho
            a, b = slo[k], shi[k]
            inside = (sl > a + EDGE_SLACK) & (sl < b - EDGE_SLACK)
            unsure = ~inside & ~((sl < a - EDGE_SLACK) | (sl > b + EDGE_SLACK))
            i = np.flatnonzero(unsure)
            if len(i):
                ki = k[i]
                el = np.degrees(np.arctan2(z[i] - offs[ki], rho[i]) if offsets else np.arctan2(z[i], rho[i]))
                ok = np.isfinite(el) & (el < top) & (el >= bottom)
                inside[i] = ok & (np.abs(el - e[ki]) <= tol[ki])
        return np.where(inside, k, -1).astype(np.int64), rho, p

    def spacing(self) -> np.ndarray:
        """Per laser, the smaller gap to a neighbour (degrees)."""
        return neighbour_gaps(np.asarray(self.elevations, dtype=np.float64))

"""Which sensor a cloud was taken with: :func:`get_sensor` resolves a name, a map or ``auto``;
:func:`estimate_sensor` is ``auto``: a preset whose table agrees with the fit
(:func:`.fit.fit_lasers`), else the fitted table with one range-image row per laser, else
uniform rows over the cloud's field of view. The range, RecNet and ``points`` codecs, the
simulator and the command line all resolve sensors here.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from ..errors import SensorError
from .core import PRESETS, Sensor
from .lasers import LaserTable, neighbour_gaps, rotate, tilt_matrix
from .cluster import cluster
from .fit import fit_lasers
from .quick import MIN_SCORE, SMALL_TILT, Look, azimuth_cover, comb_score, first_look, sample
from .refine import MIN_POINTS, LaserFit
from .presets import ALIASES, PATTERN_SPECS
from .snap import matching_preset, uniform_estimate

__all__ = ["get_sensor", "estimate_sensor", "estimate_table", "preset_names", "ring_share", "needs_refit"]

MIN_SHARE = 0.8  # a fitted table gives the range image its rows only when it holds this share
QUICK_POINTS = 4000  # about this many points, in file order, a first look of a fit takes
MIN_TURN = 0.5  # share of a turn of azimuth a cloud fitted from its elevations alone must cover
CLUSTER_POINTS = 8000  # points the elevation histogram of a cloud with no preset and no order is fitted on
# the once-per-stream check (ring_share): a later frame's far points on the stream's rings
CHECK_POINTS = 1000  # points looked at
CHECK_RANGE = 12.0  # metres of horizontal range at least (near returns smear: origin offsets, motion)
CHECK_TOL = 0.15  # share of a laser's neighbour spacing a point lies within to be on it
REFIT_RATIO = 0.55  # a frame whose share falls below this share of the fitted frame's is refitted


def preset_names() -> list[str]:
    return list(PRESETS)


def get_sensor(spec: "str | Sensor | dict", points: np.ndarray | None = None, ring: np.ndarray | None = None) -> Sensor:
    """Resolve a preset name, ``auto`` (needs ``points``; ``ring`` ids when the file has them),
    a dict, or a ``Sensor``."""
    if isinstance(spec, Sensor):
        return spec
    if isinstance(spec, dict):
        return Sensor.from_dict(spec)
    name = str(spec).strip().lower()
    name = ALIASES.get(name, name)
    if name == "auto":
        if points is None:
            raise SensorError("--sensor auto needs a point cloud to estimate from")
        return estimate_sensor(points, ring=ring)
    if name in PRESETS:
        return PRESETS[name]
    if any(p["name"] == name for p in PATTERN_SPECS):
        raise SensorError(f"{name} scans a non-repetitive pattern with no laser rings, so it has no range-image "
                          "geometry; use --sensor auto (the points codec needs no sensor)")
    raise SensorError(f"unknown sensor {spec!r}; choose one of: auto, {', '.join(PRESETS)}")


def _fit(points: np.ndarray, ring, look: Look, full: bool, stride: int | None = None) -> LaserFit:
    """The laser fit of a cloud no preset fits: from its ring field or its firing order where it
    has them (a first look on every k-th point; ``full``: then on every point), else from the
    elevation histogram of a sample of :data:`CLUSTER_POINTS` points with the first look's
    tilt. SensorError where no rings are found, or where a cloud with neither ring ids nor firing
    order covers less than :data:`MIN_TURN` of a turn in azimuth (a solid-state sensor's
    forward-looking pattern: a spinning sensor's rings go round, and a cropped scan of one still
    shows a preset's lasers to the first look), or where the lasers its elevation histogram
    gives explain its elevations no better than chance (:func:`.quick.comb_score`: a merge of
    scans, random points). ``stride``: :func:`_quick_stride` of the cloud, where known."""
    fit = None
    if ring is not None or (_quick_stride(points) if stride is None else stride) == 0:
        k = max(1, len(points) // QUICK_POINTS)
        try:
            fit = fit_lasers(points, ring, stride=k) if k > 1 else fit_lasers(points, ring)
        except SensorError:
            fit = None
        if fit is not None and fit.method == "clustering":
            fit = None  # no ring ids and no firing order after all: the sample's histogram
        elif fit is not None and full and k > 1:
            fit = fit_lasers(points, ring)
    if fit is None:
        if len(look.sample) < MIN_POINTS:
            raise SensorError(f"--sensor auto needs at least {MIN_POINTS} valid points to estimate a sensor")
        turn = azimuth_cover(look.sample)
        if turn < MIN_TURN:
            raise SensorError(f"--sensor auto found no laser rings in this cloud (no ring ids, no firing order, no "
                              f"preset's lasers, and {360 * turn:.0f} deg of azimuth: a forward-looking pattern)")
        rough = cluster(look.sample, tilt=look.tilt, search=False, refine=False)
        if rough is None or comb_score(look.sample, rough.table) < MIN_SCORE:
            raise SensorError("--sensor auto found no laser rings in this cloud (its elevation histogram's "
                              "peaks explain its elevations no better than chance)")
        p = look.sample if len(look.sample) >= CLUSTER_POINTS or len(look.sample) == len(points) else sample(points, CLUSTER_POINTS)
        fit = cluster(p, tilt=look.tilt, search=False)
        if fit is None or comb_score(look.sample, fit.table) < MIN_SCORE:
            raise SensorError("--sensor auto found no laser rings in this cloud (the fitted lasers explain its "
                              "elevations no better than chance)")
        # the azimuth gaps of a random 1-in-m sample are about m·ln 2 firings (median of a geometric)
        m = len(points) / max(len(p), 1)
        t = fit.table
        if m > 1.5:
            step = min(max(t.azimuth_step / (m * math.log(2.0)), 0.001), 10.0)
            fit.table = LaserTable(t.elevations, t.offsets, step, t.tilt)
            fit.notes.append(f"fitted on {len(p)} of {len(points)} points")
    return fit


def _check(points) -> np.ndarray:
    xyz = np.asarray(points)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise SensorError("--sensor auto needs an N×3 point array")
    return xyz


def estimate_sensor(points: np.ndarray, ring: np.ndarray | None = None) -> Sensor:
    """The sensor of a cloud: a preset whose table agrees with its elevations
    (:func:`.quick.first_look`), else the fitted table with one range-image row per laser, else
    (no rings found) uniform rows over the FOV."""
    xyz = _check(points)
    look = first_look(xyz)
    if look.preset is not None:
        s = PRESETS[look.preset]
        if look.tilt is None or math.hypot(*look.tilt) <= SMALL_TILT:
            return _preset(s, look.summary())
        return _rows(s.lasers.with_tilt(look.tilt), f"{look.summary()}; the preset's lasers, tilted")
    # no ring ids and no firing order: the fit is the elevation histogram's, full or not, and
    # estimate_table would find the same table again
    stride = _quick_stride(xyz) if ring is None else None
    histogram = ring is None and stride != 0
    try:
        fit = _fit(xyz, ring, look, full=True, stride=stride)
    except SensorError as exc:
        if histogram:
            _remember(xyz, None)
        return uniform_estimate(xyz, str(exc))
    desc = fit.summary()
    match = matching_preset(fit)
    if match is not None:
        return _preset(PRESETS[match], desc)
    if fit.share < MIN_SHARE or fit.rings < 4:
        if histogram:
            _remember(xyz, fit.table)
        return uniform_estimate(xyz, desc)
    return _rows(fit.table, desc)


#: The last cloud whose sensor came without a table from the elevation histogram: (its digest,
#: the table :func:`estimate_table` gives it), so that the table is not fitted twice.
_LAST: tuple | None = None
_MISS = object()


def _digest(xyz: np.ndarray) -> tuple:
    p = np.ascontiguousarray(xyz[:, :3])
    return p.shape, p.dtype.str, hashlib.sha1(p, usedforsecurity=False).digest()


def _remember(xyz: np.ndarray, table: LaserTable | None) -> None:
    global _LAST
    _LAST = (_digest(xyz), table)


def _recall(xyz: np.ndarray, ring):
    last = _LAST
    if last is None or ring is not None or last[0] != _digest(xyz):
        return _MISS
    return last[1]


def _rows(t: LaserTable, desc: str) -> Sensor:
    top, bottom = t.edges
    width = int(min(max(t.columns, 256), 4096))
    return Sensor("auto", round(float(top), 4), round(float(bottom), 4), t.lasers, width,
                  description=desc, lasers=t, laser_rows=True)


def estimate_table(points: np.ndarray, ring: np.ndarray | None = None) -> LaserTable | None:
    """The laser table of a cloud that comes without one (the ``points`` codec's case): a
    preset's (tilted where the mount is) where the cloud's elevations agree with it, else the
    fitted table whatever its share; None where no rings are found."""
    xyz = _check(points)
    known = _recall(xyz, ring)
    if known is not _MISS:
        return known
    look = first_look(xyz)
    if look.preset is not None:
        t = PRESETS[look.preset].lasers
        return t if look.tilt is None or math.hypot(*look.tilt) <= SMALL_TILT else t.with_tilt(look.tilt)
    try:
        fit = _fit(xyz, ring, look, full=False)
    except SensorError:
        return None
    match = matching_preset(fit)
    return PRESETS[match].lasers if match is not None else fit.table


def ring_share(sensor: Sensor, points: np.ndarray) -> float:
    """The share of a cloud's far points (horizontal range over CHECK_RANGE m, where 200 or more
    of a fixed draw of points are) within CHECK_TOL of the neighbour spacing of a laser of
    ``sensor``'s table, or inside its FOV for a sensor without one. The once-per-stream check:
    a few thousand points, a fraction of a millisecond."""
    from .refine import TOL_MAX, TOL_MIN

    xyz = np.asarray(points)
    if xyz.ndim != 2 or xyz.shape[1] < 3 or len(xyz) == 0:
        return 0.0
    q = xyz[np.random.default_rng(len(xyz)).integers(0, len(xyz), min(len(xyz), 3 * CHECK_POINTS)), :3]
    q = q.astype(np.float64)
    q = q[np.isfinite(q).all(axis=1)]
    rho = np.hypot(q[:, 0], q[:, 1])
    far = rho > CHECK_RANGE
    if np.count_nonzero(far) >= 200:
        q, rho = q[far], rho[far]
    q, rho = q[:CHECK_POINTS], rho[:CHECK_POINTS]
    if len(q) == 0:
        return 0.0
    t = sensor.lasers
    if t is None:
        el = np.degrees(np.arctan2(q[:, 2], rho))
        return float(np.mean((el <= sensor.fov_up) & (el >= sensor.fov_down)))
    if t.tilt is not None:
        q = rotate(q, tilt_matrix(t.tilt))
        rho = np.hypot(q[:, 0], q[:, 1])
    # LaserTable.assign's test, lean: the nearest laser by elevation, once more from its origin
    e = np.asarray(t.elevations, dtype=np.float64)
    order = np.argsort(-e, kind="stable")
    e, o = e[order], t.offset_array()[order]
    mids = 0.5 * (e[::-1][1:] + e[::-1][:-1])
    tol = np.clip(CHECK_TOL * neighbour_gaps(e), TOL_MIN, TOL_MAX)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = 1.0 / rho
        el = np.degrees(np.arctan(q[:, 2] * inv))
        k = len(e) - 1 - np.searchsorted(mids, el)
        if np.any(o):
            el = np.degrees(np.arctan((q[:, 2] - o[k]) * inv))
            k = len(e) - 1 - np.searchsorted(mids, el)
        return float(np.mean(np.abs(el - e[k]) <= tol[k]))


def needs_refit(share: float, fitted: float) -> bool:
    """Whether a frame whose :func:`ring_share` is ``share`` needs its own fit, the stream's
    sensor having had ``fitted`` on the frame it was fitted on."""
    return share < REFIT_RATIO * fitted


def _quick_stride(points) -> int:
    """0 where the file is in firing order (consecutive points close in azimuth, and the azimuth
    running one way along a ring, or standing still down a column of an organised cloud; a
    solid-state pattern sweeps to and fro), else every how many points a first look takes for
    about QUICK_POINTS of them (1: few points)."""
    xyz = np.asarray(points)
    k = max(1, len(xyz) // QUICK_POINTS)
    if len(xyz) < 256 or xyz.ndim != 2 or xyz.shape[1] < 3:
        return k
    head = xyz[:4096, :3].astype(np.float64)
    with np.errstate(invalid="ignore"):
        d = np.diff(np.degrees(np.arctan2(head[:, 1], head[:, 0])))
        de = np.abs(np.diff(np.degrees(np.arctan2(head[:, 2], np.hypot(head[:, 0], head[:, 1])))))
    near = np.abs(d) < 5.0
    d, de = d[near], de[near]
    if len(d) < 0.8 * (len(head) - 1):
        return k
    one_way = max(np.count_nonzero(d > 0), np.count_nonzero(d < 0)) >= 0.9 * len(d)
    # down a column the azimuth stands still while the elevation steps from laser to laser
    columns = np.count_nonzero((np.abs(d) < 0.01) & (de > 0.05)) >= 0.5 * len(d)
    return 0 if one_way or columns else k


def _preset(s: Sensor, desc: str) -> Sensor:
    return Sensor(s.name, s.fov_up, s.fov_down, s.height, s.width, s.max_range,
                  description=f"{desc}; matches preset {s.name}", lasers=s.lasers)

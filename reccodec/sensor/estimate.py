"""Which sensor a cloud was taken with: :func:`get_sensor` resolves a name, a map or ``auto``;
:func:`estimate_sensor` is ``auto``: a preset whose table agrees with the fit
(:func:`.fit.fit_lasers`), else the fitted table with one range-image row per laser, else
uniform rows over the cloud's field of view. The range, RecNet and ``points`` codecs, the
simulator and the command line all resolve sensors here.
"""

from __future__ import annotations

import numpy as np

from ..errors import SensorError
from ..numeric import median
from .core import PRESETS, Sensor
from .lasers import LaserTable, neighbour_gaps, rotate, tilt_matrix
from .fit import fit_lasers
from .presets import ALIASES
from .snap import matching_preset, uniform_estimate

__all__ = ["get_sensor", "estimate_sensor", "estimate_table", "preset_names", "ring_share", "needs_refit"]

MIN_SHARE = 0.8  # a fitted table gives the range image its rows only when it holds this share
QUICK_POINTS = 4000  # about this many points, in file order, try the presets first
QUICK_SPAN = 4.0  # degrees of azimuth at most between two of them along a ring (firing order)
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
    raise SensorError(f"unknown sensor {spec!r}; choose one of: auto, {', '.join(PRESETS)}")


def quick_preset(points: np.ndarray, ring: np.ndarray | None = None):
    """(preset name, fit) when a fit on a subsample of ``points`` agrees with a preset's table,
    else (None, that fit or None)."""
    k = _quick_stride(points)
    if k < 2:
        return None, None
    try:
        quick = fit_lasers(points, ring, stride=k)
    except SensorError:
        return None, None
    return matching_preset(quick), quick


def estimate_sensor(points: np.ndarray, ring: np.ndarray | None = None) -> Sensor:
    """The sensor of a cloud: a preset whose table agrees with the fit, else the fitted table
    with one range-image row per laser, else (no rings found) uniform rows over the FOV."""
    # a fit on every k-th point decides most scans (a preset agrees); the full fit runs only
    # when none does, since then its table becomes the sensor
    match, quick = quick_preset(points, ring)
    if match is not None:
        return _preset(PRESETS[match], quick.summary())
    try:
        # an unordered cloud's first look is its clustering already; more points add little
        fit = quick if quick is not None and quick.method == "clustering" else fit_lasers(points, ring)
    except SensorError as exc:
        if "N×3" in str(exc):
            raise
        return uniform_estimate(points, str(exc))
    desc = fit.summary()
    match = matching_preset(fit)
    if match is not None:
        return _preset(PRESETS[match], desc)
    if fit.share < MIN_SHARE or fit.rings < 4:
        return uniform_estimate(points, desc)
    t = fit.table
    top, bottom = t.edges
    width = int(min(max(t.columns, 256), 4096))
    return Sensor("auto", round(float(top), 4), round(float(bottom), 4), t.lasers, width,
                  description=desc, lasers=t, laser_rows=True)


def estimate_table(points: np.ndarray, ring: np.ndarray | None = None) -> LaserTable | None:
    """The laser table of a cloud that comes without one (the ``points`` codec's case): a
    preset's where the fitted rings agree with it, else the fitted table whatever its share;
    None where no rings are found."""
    match, quick = quick_preset(points, ring)
    if match is not None:
        return PRESETS[match].lasers
    try:
        fit = quick if quick is not None and quick.method == "clustering" else fit_lasers(points, ring)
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
    """Every how many points in file order the first fit looks: about QUICK_POINTS of them, in
    a file in firing order no more than QUICK_SPAN degrees of azimuth apart along a ring."""
    xyz = np.asarray(points)
    k = len(xyz) // QUICK_POINTS
    if k < 2 or xyz.ndim != 2 or xyz.shape[1] < 3:
        return 1
    head = xyz[:4096, :2].astype(np.float64)
    with np.errstate(invalid="ignore"):
        d = np.abs(np.diff(np.degrees(np.arctan2(head[:, 1], head[:, 0]))))
    d = d[d < 5.0]
    if len(d) < 0.8 * (len(head) - 1):
        return k  # no firing order: any k-th point will do
    return max(1, min(k, int(QUICK_SPAN / max(median(d), 1e-6))))


def _preset(s: Sensor, desc: str) -> Sensor:
    return Sensor(s.name, s.fov_up, s.fov_down, s.height, s.width, s.max_range,
                  description=f"{desc}; matches preset {s.name}", lasers=s.lasers)

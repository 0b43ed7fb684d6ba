"""``--sensor auto``'s choice of sensor: a preset whose table agrees with the fit, or, with no
usable table, uniform rows over the cloud's field of view."""

from __future__ import annotations

import math

import numpy as np

from ..errors import SensorError
from .core import PRESETS, Sensor
from .refine import MIN_POINTS, LaserFit

__all__ = ["matching_preset", "uniform_estimate"]


def matching_preset(fit: LaserFit) -> str | None:
    """The preset whose laser table the fitted rings agree with: no more than a few lasers
    missing (sky, the ego car), 85 % of the fitted lasers within half the preset's spacing of
    distinct preset lasers at the rings' ranges (a de-skewed moving scan bends its near rings),
    and any tilt under one degree."""
    t = fit.table
    if t.tilt is not None and math.hypot(*t.tilt) > 1.0:
        return None
    e = np.asarray(t.elevations)
    rk = fit.ranges if fit.ranges is not None else np.full(len(e), 20.0)
    fa = np.degrees(np.arctan2(rk * np.tan(np.radians(e)) + t.offset_array(), rk))
    best = None
    for name, s in PRESETS.items():
        pt = s.lasers
        if pt is None or name == "hdl64":
            continue
        n = len(pt)
        slack = max(2, n // 4)  # lasers unseen: sky above, the ego car below
        if not (n - slack <= len(e) <= n + 2):
            continue
        pe = np.asarray(pt.elevations)
        pa = np.degrees(np.arctan2(rk[:, None] * np.tan(np.radians(pe))[None] + pt.offset_array()[None], rk[:, None]))
        g = -np.diff(pe)
        gap = 0.5 * (np.concatenate((g[:1], g)) + np.concatenate((g, g[-1:])))
        j = np.argmin(np.abs(fa[:, None] - pa), axis=1)
        err = np.abs(fa - pa[np.arange(len(e)), j])
        ok = err <= np.maximum(0.5 * gap[j], 0.1)
        if (np.count_nonzero(ok) >= 0.85 * len(e) and len(np.unique(j[ok])) >= 0.85 * len(e)
                and len(np.unique(j[ok])) >= n - slack):
            score = float(err[ok].mean())
            if best is None or score < best[0]:
                best = (score, name)
    return None if best is None else best[1]


_STANDARD_ROWS = (16, 32, 64, 128)
COUNT_POINTS = 8000  # about this many points count the rings


def uniform_estimate(points: np.ndarray, why: str) -> Sensor:
    """No usable laser table: uniform rows over the FOV, as eq. (1) projects.

    Rings are counted within narrow azimuth slices and the count snapped to 16/32/64/128; the
    FOV spans the 0.05 % to 99.95 % elevation quantiles padded by half a row; a preset with
    that row count whose FOV agrees is used instead.
    """
    xyz = np.asarray(points)
    k = max(1, len(xyz) // COUNT_POINTS)  # rings are counted on every k-th point, in k times wider slices
    xyz = xyz[::k, :3].astype(np.float64)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    r = np.linalg.norm(xyz, axis=1)
    xyz, r = xyz[r > 1e-3], r[r > 1e-3]
    if len(r) == 0:
        raise SensorError("--sensor auto needs points away from the origin to estimate a sensor")
    elev = np.degrees(np.arcsin(np.clip(xyz[:, 2] / r, -1.0, 1.0)))
    if len(r) < MIN_POINTS:
        # too few to count rings: 64 uniform rows over the points' elevations
        lo, hi = float(elev.min()) - 1.0, float(elev.max()) + 1.0
        return Sensor("auto", round(min(hi, 90.0), 2), round(max(lo, -90.0), 2), 64, 1024,
                      description=f"{len(r)} points, too few to fit lasers; uniform 64 rows over {lo:+.2f}..{hi:+.2f} deg")
    lo, hi = np.quantile(elev, [0.0005, 0.9995])
    rows = _count_rings(xyz, elev, 0.5 * k)
    rows = min(_STANDARD_ROWS, key=lambda n: abs(math.log(n / max(rows, 1))))
    pad = 0.5 * (hi - lo) / max(rows - 1, 1)
    fov_up, fov_down = min(round(float(hi + pad), 2), 90.0), max(round(float(lo - pad), 2), -90.0)
    if fov_up <= fov_down:
        fov_up = fov_down + 0.01
    width = {16: 1800, 32: 1024, 64: 900, 128: 1024}[rows]
    desc = f"{why}; uniform {rows} rows from elevations {lo:+.2f}..{hi:+.2f} deg"
    for s in PRESETS.values():
        if s.height != rows or s.name == "hdl64":
            continue
        if fov_up > s.fov_up + 1.0 or fov_down < s.fov_down - 1.0:
            continue
        if min(fov_up, s.fov_up) - max(fov_down, s.fov_down) < 0.7 * s.fov:
            continue
        return Sensor(s.name, s.fov_up, s.fov_down, s.height, s.width, s.max_range,
                      description=f"{desc}; FOV matches preset {s.name}", lasers=s.lasers)
    return Sensor("auto", fov_up, fov_down, rows, width, description=desc)


def _count_rings(xyz: np.ndarray, elev: np.ndarray, width: float = 0.5) -> int:
    """Distinct elevations (gaps over 0.2 deg) inside ``width``-degree azimuth slices, 95th percentile."""
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    sl = np.floor((az + 180.0) / width).astype(np.int64)
    # sorted by slice, then elevation (lexsort's order: a stable sort by slice of the elevation order)
    order = np.argsort(elev)
    lo, hi = (int(sl.min()), int(sl.max())) if len(sl) else (0, 0)
    key = sl[order].astype(np.int16) if -32768 <= lo and hi < 32768 else sl[order]
    order = order[np.argsort(key, kind="stable")]
    s, e = sl[order], elev[order]
    new = np.ones(len(e), dtype=bool)
    new[1:] = (s[1:] != s[:-1]) | (np.diff(e) > 0.2)
    counts = np.bincount(s, weights=new)
    counts = counts[counts > 0]
    return int(round(float(np.percentile(counts, 95))))

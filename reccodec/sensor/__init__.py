"""Sensor model: vertical field of view, range-image resolution (eq. 1 of the paper) and the
per-laser table of a spinning LiDAR.

A :class:`Sensor` fixes how a scan is projected to an H×W range image. Presets are keyed by
stable names and carry their laser tables; ``auto`` fits the table from a cloud
(:func:`fit_lasers`) and snaps to a preset when the data agrees with it.
"""

from __future__ import annotations

from .core import PROJECTION_LASERS, Sensor
from .fit import LaserFit, estimate_sensor, fit_lasers
from .lasers import Assignment, LaserTable, tilt_matrix
from .presets import HDL64E_TABLE, PRESETS, get_sensor, preset_names

__all__ = [
    "Sensor",
    "PRESETS",
    "get_sensor",
    "estimate_sensor",
    "preset_names",
    "LaserTable",
    "LaserFit",
    "Assignment",
    "fit_lasers",
    "tilt_matrix",
    "HDL64E_TABLE",
    "PROJECTION_LASERS",
]

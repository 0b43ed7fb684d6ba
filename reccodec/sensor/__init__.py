"""Sensor model: vertical field of view, range-image resolution (eq. 1 of the paper) and the
per-laser table of a spinning LiDAR.

A :class:`Sensor` fixes how a scan is projected to an H×W range image. Presets are keyed by
stable names and carry their laser tables; ``auto`` fits the table from a cloud
(:func:`fit_lasers`) and snaps to a preset when the data agrees with it.

Modules, each importing only those before it: :mod:`.lasers` (:class:`LaserTable`, the one
ring assigner), :mod:`.presets` (data), :mod:`.core` (:class:`Sensor`, :data:`PRESETS`),
:mod:`.refine` (fitting a table to ring labels), :mod:`.cluster` (the elevation clusterer),
:mod:`.fit` (:func:`fit_lasers`), :mod:`.snap` (matching a fit to a preset), :mod:`.quick`
(the first look: which preset's lasers a sample's elevations agree with, tilt included) and
:mod:`.estimate` (:func:`get_sensor`, :func:`estimate_sensor`). Solid-state sensors with a
non-repetitive pattern (:data:`.presets.PATTERN_SPECS`) have no table: the fit finds no rings.
"""

from __future__ import annotations

from .core import PRESETS, PROJECTION_LASERS, Sensor
from .estimate import estimate_sensor, estimate_table, get_sensor, needs_refit, preset_names, ring_share
from .fit import fit_lasers
from .lasers import Assignment, LaserTable, LaserTableError, nearest_lasers, tilt_matrix
from .presets import HDL64E_TABLE
from .refine import LaserFit

__all__ = [
    "Sensor",
    "PRESETS",
    "get_sensor",
    "estimate_sensor",
    "estimate_table",
    "preset_names",
    "ring_share",
    "needs_refit",
    "LaserTable",
    "LaserTableError",
    "LaserFit",
    "Assignment",
    "fit_lasers",
    "nearest_lasers",
    "tilt_matrix",
    "HDL64E_TABLE",
    "PROJECTION_LASERS",
]

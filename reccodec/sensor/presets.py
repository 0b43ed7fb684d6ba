"""Sensor presets as data: the laser tables of the sensors reccodec knows and each preset's
range-image geometry (:data:`PRESET_SPECS`, keyed by stable names; :data:`ALIASES` maps other
spellings). :mod:`.core` makes them :class:`~reccodec.sensor.Sensor` objects
(``reccodec.sensor.PRESETS``); the simulator's beams use the same tables.
"""

from __future__ import annotations

import numpy as np

from .lasers import LaserTable

__all__ = ["PRESET_SPECS", "PATTERN_SPECS", "ALIASES", "HDL64E_TABLE", "HDL32E_TABLE", "VLP16_TABLE"]


# Velodyne HDL-64E S2 as in KITTI, fitted to KITTI 00's rings (firing order, cone fits of
# z against horizontal range, medians over 13 scans): elevations (deg) and the laser origins'
# heights (m). The upper block (32 lasers, ~1/3 deg apart) sits ~0.2 m above the sensor
# origin, so close returns appear higher than the laser's own elevation. Lower-block lasers
# whose fit put the origin below the sensor's keep their elevation seen on the ground (1.73 m
# down) with the origin at 0; lasers closer than 0.05 deg are spread to 0.05.
_HDL64E_ELEVATIONS = (
    1.941, 1.581, 1.311, 0.882, 0.591, 0.189, -0.081, -0.458, -0.807, -1.212, -1.5, -1.833, -2.208, -2.536,
    -2.86, -3.221, -3.515, -3.906, -4.181, -4.539, -4.864, -5.202, -5.552, -5.904, -6.265, -6.606, -6.92,
    -7.203, -7.58, -7.949, -8.196, -8.578, -8.9, -9.412, -9.874, -10.256, -10.605, -11.336, -11.878, -12.135,
    -12.67, -13.056, -13.355, -13.819, -14.247, -14.574, -15.122, -15.356, -15.978, -16.439, -16.971, -17.44,
    -18.164, -18.746, -18.973, -19.495, -20.058, -20.692, -21.057, -21.681, -21.731, -22.365, -22.966, -23.591,
)
_HDL64E_OFFSETS = (
    0.21, 0.208, 0.208, 0.207, 0.206, 0.207, 0.207, 0.208, 0.206, 0.208, 0.206, 0.204, 0.203, 0.2, 0.199, 0.199,
    0.194, 0.192, 0.191, 0.189, 0.189, 0.188, 0.186, 0.188, 0.186, 0.185, 0.183, 0.182, 0.18, 0.178, 0.177,
    0.175, 0.104, 0.101, 0.098, 0.093, 0.078, 0.087, 0.09, 0.07, 0.075, 0.068, 0.044, 0.04, 0.023, 0.011, 0.013,
    0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.02, 0.0, 0.0,
)


def _hdl64e_table() -> LaserTable:
    # 2156 firings per turn at 10 Hz (0.167 deg on average)
    return LaserTable(_HDL64E_ELEVATIONS, _HDL64E_OFFSETS, 360.0 / 2156)


def _linear(top: float, bottom: float, n: int, columns: int) -> LaserTable:
    return LaserTable(tuple(np.round(np.linspace(top, bottom, n), 4).tolist()), None, 360.0 / columns)


def _row_centres(fov_up: float, fov_down: float, n: int, columns: int) -> LaserTable:
    # uniform beams at the row centres of the preset's image (Ouster: evenly spaced beams)
    step = (fov_up - fov_down) / n
    return LaserTable(tuple(float(fov_up - (i + 0.5) * step) for i in range(n)), None, 360.0 / columns)


#: Velodyne HDL-64E S2 as in KITTI (the simulator's beam model uses the same table).
HDL64E_TABLE = _hdl64e_table()
#: Published Velodyne angles: HDL-32E −30.67..+10.67 deg in 4/3-degree steps, VLP-16 −15..+15 in 2.
HDL32E_TABLE = _linear(10.67, -30.67, 32, 2048)
VLP16_TABLE = _linear(15.0, -15.0, 16, 1800)

def _spec(name, fov_up, fov_down, height, width, description, lasers) -> dict:
    return {"name": name, "fov_up": fov_up, "fov_down": fov_down, "height": height, "width": width,
            "description": description, "lasers": lasers}


#: Each preset's :class:`~reccodec.sensor.Sensor` fields, in the order presets are listed.
PRESET_SPECS: tuple[dict, ...] = (
    # The OverlapNet / RecNet convention for KITTI's Velodyne HDL-64E.
    _spec("kitti-hdl64", 3.0, -25.0, 64, 900, "Velodyne HDL-64E, KITTI, 64x900 (paper)", HDL64E_TABLE),
    # Same sensor at close to its native azimuth resolution (~0.17 deg at 10 Hz).
    _spec("hdl64", 3.0, -25.0, 64, 2048, "Velodyne HDL-64E, full resolution 64x2048", HDL64E_TABLE),
    _spec("hdl32", 10.67, -30.67, 32, 1024, "Velodyne HDL-32E", HDL32E_TABLE),
    # The paper's LTU variant (Ouster OS1-32 at 32x450).
    _spec("os1-32", 16.6, -16.6, 32, 450, "Ouster OS1-32 (paper's LTU variant)", _row_centres(16.6, -16.6, 32, 1024)),
    _spec("os1-64", 16.6, -16.6, 64, 1024, "Ouster OS1-64", _row_centres(16.6, -16.6, 64, 1024)),
    _spec("os1-128", 22.5, -22.5, 128, 1024, "Ouster OS1-128", _row_centres(22.5, -22.5, 128, 1024)),
    _spec("vlp16", 15.0, -15.0, 16, 1800, "Velodyne VLP-16 (Puck)", VLP16_TABLE),
)

#: Other spellings of preset names.
ALIASES = {"kitti": "kitti-hdl64", "hdl64e": "hdl64", "hdl-64e": "hdl64", "hdl32e": "hdl32", "vlp-16": "vlp16",
           "avia": "livox-avia", "mid40": "livox-mid40", "mid-40": "livox-mid40"}


#: Solid-state sensors with a non-repetitive scan pattern: no lasers, no rings, so no
#: :class:`~reccodec.sensor.Sensor` (a range image of rows) and no laser table; the simulator
#: draws their rays from this data, and ``--sensor auto`` finds no rings in their clouds.
#: ``rosette``: a Risley-prism pair, the beam deflected by the sum of two vectors turning at
#: ``prism_hz`` (opposite senses, an irrational ratio: the petals never repeat), scaled to the
#: ``fov`` (horizontal, vertical degrees) about the forward axis; ``rays`` per frame at
#: ``rate_hz`` (a frame integrates the pattern over 1/rate_hz s; the real units fire
#: 100-240 k points/s, their drivers publish frames integrated as long as asked).
PATTERN_SPECS: tuple[dict, ...] = (
    {"name": "livox-avia", "pattern": "rosette", "fov": (70.4, 77.2), "rays": 240000, "rate_hz": 10.0,
     "prism_hz": (153.31, -97.13), "max_range": 190.0, "min_range": 1.0,
     "description": "Livox Avia-like solid state, non-repetitive rosette, 70.4x77.2 deg"},
    {"name": "livox-mid40", "pattern": "rosette", "fov": (38.4, 38.4), "rays": 100000, "rate_hz": 10.0,
     "prism_hz": (121.57, -77.73), "max_range": 260.0, "min_range": 1.0,
     "description": "Livox Mid-40-like solid state, rosette, 38.4 deg circular"},
)

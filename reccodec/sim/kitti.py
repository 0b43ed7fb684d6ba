"""KITTI conventions the simulator writes: sequence 00's calibration, frame period, mount height."""

from __future__ import annotations


import numpy as np

from ..errors import RecError


# KITTI conventions

#: KITTI odometry sequence 00 calibration (P0..P3 camera matrices, Tr velodyne -> left camera).
KITTI00_CALIB = (
    "P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 "
    "7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 "
    "1.000000000000e+00 0.000000000000e+00\n"
    "P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 "
    "7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 "
    "1.000000000000e+00 0.000000000000e+00\n"
    "P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 "
    "7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 "
    "1.000000000000e+00 3.779761000000e-03\n"
    "P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 "
    "7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 "
    "1.000000000000e+00 4.915215000000e-03\n"
    "Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 "
    "-7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 "
    "9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01\n"
)


def _tr_from_calib(text: str) -> np.ndarray:
    for line in text.splitlines():
        if line.startswith("Tr:"):
            tr = np.eye(4)
            tr[:3, :4] = np.array(line.split()[1:13], dtype=np.float64).reshape(3, 4)
            return tr
    raise RecError("calibration has no Tr line")


#: KITTI 00's velodyne -> left camera transform as 4x4.
KITTI00_TR = _tr_from_calib(KITTI00_CALIB)

FRAME_PERIOD = 0.1  # s, 10 Hz
MOUNT_HEIGHT = 1.73  # m, KITTI's Velodyne above the road

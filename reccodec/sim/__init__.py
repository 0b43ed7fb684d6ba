"""Procedural LiDAR simulator: outdoor street scenes, raycast scans, KITTI-layout output.

The paper trains RecNet on KITTI 03-10 and evaluates on 00 (Sec. IV); here only 60 real scans
exist, so training data is made by simulation. A scene is a closed block network (ground with
slopes, road camber and curbs, façades with recessed windows and doors, parked cars, poles,
trees, bushes and hedges, walls and fences) built as one open3d triangle mesh and raycast with
``open3d.t.geometry.RaycastingScene``, one scan per pose. The drive follows a fixed route over
the blocks that closes loops and revisits streets in both directions, so place-recognition
pairs (the similarity loss, eq. 5) exist at known distances.

Sensor model (:class:`BeamModel`, :class:`Simulator`): per-laser elevations and vertical origin
offsets from the presets' laser tables (the HDL-64E table is fitted to KITTI 00), KITTI's firing azimuths, the sensor 1.73 m
above the road and slightly tilted on the car, the ego car's roof hiding the lowest beams,
2 cm range noise, ground unevenness, leaf penetration, dropouts on glass, dark and grazing
surfaces, no return into the sky or beyond 120 m, and a rolling shutter: each column is fired
from the pose at its own time and the cloud is de-skewed to the frame's pose, as in KITTI.

Output is the KITTI odometry layout, so one loader reads sim and real data alike:
``sequences/XX/velodyne/NNNNNN.bin`` (float32 x, y, z, reflectance), ``poses/XX.txt`` (left
camera poses, ``T_world_cam = T_world_velo · Tr⁻¹``), ``sequences/XX/calib.txt`` (KITTI 00's
calibration) and ``sequences/XX/times.txt``. Everything is a pure function of the seed.
"""

from .beams import BeamModel, HDL64E, PatternModel, beam_model, pattern_model, Simulator
from .kitti import KITTI00_CALIB, KITTI00_TR
from .scene import CityLayout, Scene, build_scene, MATERIALS
from .trajectory import plan_trajectory, Trajectory, loop_summary
from .writer import write_sequence, check_target, SimResult

__all__ = [
    "BeamModel",
    "PatternModel",
    "pattern_model",
    "HDL64E",
    "beam_model",
    "CityLayout",
    "Scene",
    "build_scene",
    "plan_trajectory",
    "Trajectory",
    "Simulator",
    "loop_summary",
    "write_sequence",
    "check_target",
    "SimResult",
    "KITTI00_CALIB",
    "KITTI00_TR",
    "MATERIALS",
]

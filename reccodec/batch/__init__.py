"""Batch work over many scans: archives of whole drives.

build:    :mod:`.inputs` (KITTI sequence or point files → items with poses) → :mod:`.engine`
          (frames encoded in input order by a local process pool or a Dask cluster) →
          :mod:`.create` (streamed to ``OUT.part`` → index + footer → rename; ``--resume``)
read:     :mod:`.extract` (a python slice of frames back to point files; ``merge``: every frame
          moved by its pose into one world map). Opening an archive is
          :class:`reccodec.container.RecFile`.
"""

from ..container import RecFile, entry_for, is_archive, walk_frames
from .create import PART_SUFFIX, CreateResult, create_archive, peek_sensor, resolve_sensor
from .engine import EncodeConfig, encode_item
from .extract import VoxelMap, extract, map_accumulator, merge, parse_frames, transform
from .inputs import Item, collect_inputs, kitti_sequence_dir, load_poses

__all__ = [
    "Item", "collect_inputs", "kitti_sequence_dir", "load_poses", "EncodeConfig", "encode_item",
    "create_archive", "CreateResult", "resolve_sensor", "peek_sensor", "RecFile", "walk_frames", "parse_frames", "extract",
    "merge", "VoxelMap", "transform", "map_accumulator", "entry_for", "is_archive", "PART_SUFFIX",
]

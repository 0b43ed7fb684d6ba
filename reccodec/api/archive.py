"""A `.rec` file opened for reading: :func:`reccodec.open` (frames, poses, iteration, search, merge)."""

from __future__ import annotations

import os
from typing import Iterator

import numpy as np

from ..cloud import Cloud
from ..container import RecFile
from ..errors import InputError, RecError, one_line
from .decode import decompress

__all__ = ["Archive", "open_archive"]


def open_archive(path, recover: bool = False) -> "Archive":
    """Open a `.rec` file (one frame or a whole archive); ``recover`` walks the frames of a
    file whose index is missing (an interrupted write)."""
    return Archive(RecFile.open(path, recover=recover))


class Archive:
    """Frames of a `.rec` by index, each decoded to a :class:`~reccodec.Cloud` on demand.

    ``len(a)`` frames; ``a[i]`` or ``a.frame(i)`` decodes frame i (``a[2:5]`` a list);
    iterating decodes them in order; ``a.header(i)`` reads a header alone; ``a.poses`` is an
    N×4×4 array (NaN where a frame has none); ``a.search(query)`` ranks the frames by place
    (never decoding geometry); ``a.merge()`` is every frame moved by its pose into one cloud.
    """

    def __init__(self, rec: RecFile):
        self.rec = rec
        self.path = rec.path

    def close(self) -> None:
        self.rec.close()

    def __enter__(self) -> "Archive":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self.rec)

    def __repr__(self) -> str:
        return f"<reccodec.Archive {self.path!r}: {len(self)} frame{'s' if len(self) != 1 else ''}>"

    def _index(self, i: int) -> int:
        n = len(self)
        j = int(i) + n if int(i) < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"frame {i} out of range ({n} frames)")
        return j

    def frame(self, i: int) -> Cloud:
        """Frame i decoded; errors name the frame."""
        i = self._index(i)
        try:
            return decompress(self.rec.read_frame(i))
        except RecError as exc:
            raise type(exc)(f"frame {i}: {one_line(exc)}") from None

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self.frame(j) for j in range(*i.indices(len(self)))]
        return self.frame(i)

    def __iter__(self) -> Iterator[Cloud]:
        for i in range(len(self)):
            yield self.frame(i)

    def header(self, i: int) -> dict:
        """Frame i's header (codec, sensor, counts, meta), read without its payload."""
        return self.rec.info(self._index(i)).header

    def pose(self, i: int) -> np.ndarray | None:
        return self.rec.pose(self._index(i))

    @property
    def poses(self) -> np.ndarray:
        """N×4×4 T_world_sensor per frame (all NaN where a frame has no pose)."""
        out = np.full((len(self), 4, 4), np.nan)
        for i in range(len(self)):
            p = self.rec.pose(i)
            if p is not None:
                out[i] = p
        return out

    @property
    def timestamps(self) -> np.ndarray:
        """Seconds per frame (NaN where unknown)."""
        out = np.full(len(self), np.nan)
        for i, e in enumerate(self.rec.entries):
            t = e.get("timestamp")
            if t is None and isinstance(e.get("stamp_ns"), int):
                t = e["stamp_ns"] * 1e-9
            if isinstance(t, (int, float)) and not isinstance(t, bool):
                out[i] = float(t)
        return out

    def search(self, query, k: int = 5, exclude_self: bool = True) -> list:
        """The ``k`` frames most like ``query`` (best first, as :class:`reccodec.search.Match`:
        ``index``, ``score``, ``yaw_deg``, ``distance_m``): from the descriptors in the headers
        alone, the fused RecNet latent + place code where the frames have latents, the place
        code otherwise. ``query``: a frame index of this archive (left out of the candidates
        with ``exclude_self``), a :class:`~reccodec.Cloud` or an N×3 array."""
        from ..search import search_frame, search_points

        if isinstance(query, (int, np.integer)):
            i = self._index(query)
            return search_frame(self.path, i, [self.path], k=k, exclude={(os.path.abspath(self.path), i)} if exclude_self else None)
        xyz = query.xyz if isinstance(query, Cloud) else np.asarray(query)
        if xyz.ndim != 2 or xyz.shape[1] < 3:
            raise InputError(f"a query is a frame index, a Cloud or an N×3 array, not shape {xyz.shape}")
        return search_points(xyz[:, :3], [self.path], k=k)

    def merge(self, voxel: float | None = None, frames: str | None = None) -> Cloud:
        """Every frame (or the ``frames`` slice, ``"100:200"``) decoded and moved by its pose into
        one world cloud, voxel-downsampled when ``voxel`` (metres) is given."""
        from ..batch.extract import merge_map

        pts, inten, bad = merge_map(self.rec, voxel=voxel, frames=frames)
        if bad:
            raise RecError(f"{self.path}: frame {bad[0]} does not decode ({len(bad)} bad frames)")
        return Cloud(pts, inten)

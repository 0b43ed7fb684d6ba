"""A `.rec` file opened for reading: :func:`reccodec.open` (frames, poses, iteration, search, merge)."""

from __future__ import annotations

import os
from dataclasses import replace
from typing import Iterator

import numpy as np

from ..cloud import Cloud, stamp_seconds
from ..container import RecFile
from ..errors import InputError, RecError, one_line
from .decode import decompress

__all__ = ["Archive", "ArchiveWriter", "open_archive"]


def open_archive(path, mode: str = "r", *, recover: bool = False, options=None, **kw):
    """``mode="r"``: open a `.rec` file (one frame or a whole archive) as an :class:`Archive`;
    ``recover`` walks the frames of a file whose index is missing (an interrupted write).
    ``mode="w"``: an :class:`ArchiveWriter` that compresses each appended scan with ``options``
    (as :func:`reccodec.compress`) into a new archive at ``path``."""
    if mode == "r":
        if options is not None or kw:
            raise TypeError("compress options go with mode 'w'")
        return Archive(RecFile.open(path, recover=recover))
    if mode in ("w", "x"):
        return ArchiveWriter(path, options, exclusive=mode == "x", **kw)
    raise ValueError(f"mode must be 'r', 'w' or 'x', not {mode!r}")


class ArchiveWriter:
    """A new archive, one compressed frame per :meth:`append` (the sensor is fitted once, on the
    first scan, and checked on every later one, as in :class:`~reccodec.Encoder`; the frames
    that were refitted to another sensor are listed in the index meta as ``refits``). Frames go to ``PATH.part``, renamed to
    ``PATH`` by :meth:`close`; leaving a ``with`` block by an exception removes the part file,
    so no half-written archive is ever left at ``PATH``."""

    def __init__(self, path, options=None, exclusive: bool = False, **kw):
        from ..container import ArchiveWriter as _Frames
        from .stream import Encoder

        self.path = os.fspath(path)
        if exclusive and os.path.lexists(self.path):
            raise FileExistsError(self.path)
        self.encoder = Encoder(options, **kw)
        self._part = self.path + ".part"
        self._f = open(self._part, "wb")  # noqa: SIM115 (closed by close/abort)
        self._meta = {"codec": self.encoder.options.codec}  # the index's; filled in by the first frame
        self._w = _Frames(self._f, meta=self._meta)

    def append(self, cloud, *, pose=None, stamp: float | None = None, intensity=None, source: dict | None = None) -> int:
        """Compress ``cloud`` (as :func:`reccodec.compress` takes it) as the next frame, with its
        4×4 ``pose`` (T_world_sensor) and ``stamp`` (seconds) when known; returns its index."""
        from ..container import entry_for, unpack_frame

        meta = {}
        if pose is not None:
            P = np.asarray(pose, dtype=np.float64)
            if P.shape != (4, 4) or not np.isfinite(P).all():
                raise InputError(f"a pose is a finite 4×4 matrix, not shape {P.shape}")
            meta["pose"] = P.ravel().tolist()
        if stamp is not None:
            meta["timestamp"] = float(stamp)
        meta["frame"] = len(self._w)
        data = self.encoder.compress(cloud, intensity=intensity, source=source, meta=meta)
        frame, _ = unpack_frame(data)
        if not len(self._w):
            self._meta.update(codec=frame.header["codec"], sensor=frame.header["sensor"].get("name"))
        if self.encoder.refits:
            self._meta["refits"] = [dict(r) for r in self.encoder.refits]
        hlen = int.from_bytes(data[8:12], "little")
        return self._w.add(frame.header, frame.payload, entry_for(frame.header, hlen, len(data)))

    def __len__(self) -> int:
        return len(self._w)

    def close(self) -> None:
        if self._f is None:
            return
        self._w.close()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        self._f = None
        os.replace(self._part, self.path)

    def abort(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
            try:
                os.unlink(self._part)
            except OSError:
                pass

    def __enter__(self) -> "ArchiveWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class Archive:
    """Frames of a `.rec` by index, each decoded to a :class:`~reccodec.Cloud` on demand.

    ``len(a)`` frames; ``a[i]`` or ``a.frame(i)`` decodes frame i (``a[2:5]`` a list);
    iterating decodes them in order; ``a.header(i)`` reads a header alone; ``a.poses`` is an
    N×4×4 array (NaN where a frame has none); ``a.search(query)`` ranks the frames by place
    (from their headers' descriptors, never decoding the frames it ranks); ``a.merge()`` is every frame moved by its pose into one cloud.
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
        return np.array([np.nan if (t := stamp_seconds(e)) is None else t for e in self.rec.entries], np.float64)

    def search(self, query, k: int = 5, exclude_self: bool = True) -> list:
        """The ``k`` frames most like ``query`` (best first, as :class:`reccodec.search.Match`:
        ``index`` (the frame number), ``score``, ``yaw_deg``, ``distance_m``): from the descriptors in the headers
        alone, the fused RecNet latent + place code where the frames have latents, the place
        code otherwise. ``query``: a frame index of this archive (left out of the candidates
        with ``exclude_self``), a :class:`~reccodec.Cloud` or an N×3 array."""
        from ..search import search_frame, search_points

        if isinstance(query, (int, np.integer)):
            i = self._index(query)
            found = search_frame(self.path, i, [self.path], k=k, exclude=None if exclude_self else set())
        else:
            xyz = query.xyz if isinstance(query, Cloud) else np.asarray(query)
            if xyz.ndim != 2 or xyz.shape[1] < 3:
                raise InputError(f"a query is a frame index, a Cloud or an N×3 array, not shape {xyz.shape}")
            found = search_points(xyz[:, :3], [self.path], k=k)
        return [replace(m, index=m.entry.frame) for m in found]  # frame numbers of this archive

    def merge(self, voxel: float | None = None, frames: str | None = None) -> Cloud:
        """Every frame (or the ``frames`` slice, ``"100:200"``) decoded and moved by its pose into
        one world cloud, voxel-downsampled when ``voxel`` (metres) is given."""
        from ..batch.extract import merge_map

        pts, inten, bad = merge_map(self.rec, voxel=voxel, frames=frames)
        if bad:
            raise RecError(f"{self.path}: frame {bad[0]} does not decode ({len(bad)} bad frames)")
        return Cloud(pts, inten)

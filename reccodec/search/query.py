"""Searching `.rec` files for a query: the query from a frame or from points, ranked by the fused
latent + place score where the frames carry RecNet latents, by place codes alone otherwise.

This is what ``reccodec query`` and :meth:`reccodec.Archive.search` run; nothing here decodes
the geometry of a database frame.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["SearchResult", "search_frame", "search_points", "frame_has_latent"]


@dataclass
class SearchResult:
    """The ranking of one query: ``matches`` (best first), the database searched, the query, and
    the search time in seconds (the database read not included)."""

    matches: list
    db: object
    query: object
    seconds: float


def frame_has_latent(path: str, frame: int) -> bool:
    from ..container import RecFile

    with RecFile.open(path) as rf:
        if not 0 <= frame < len(rf):
            raise InputError(f"{path}: no frame {frame} (the file has {len(rf)})")
        return isinstance(rf.frames[frame].header.get("latent"), dict)


def search_frame(path, frame: int, db_paths, k: int = 5, *, prefilter: int | None = None,
                 rolls: int | None = None, latent_only: bool = False, exclude: set | None = None,
                 details: bool = False):
    """Rank the frames of ``db_paths`` against frame ``frame`` of the `.rec` at ``path``.
    ``exclude``: (absolute path, frame) pairs left out (the query itself, by default).
    Returns the matches, or a :class:`SearchResult` with ``details``."""
    from .database import DEFAULT_PREFILTER, LatentDB
    from .encode import DEFAULT_ROLLS, query_from_rec

    prefilter = DEFAULT_PREFILTER if prefilter is None else prefilter
    rolls = DEFAULT_ROLLS if rolls is None else rolls
    path = os.fspath(path)
    if exclude is None:
        exclude = {(os.path.abspath(path), int(frame))}
    if frame_has_latent(path, frame):
        q, model = query_from_rec(path, frame, rolls=rolls)
        db = LatentDB.from_paths(db_paths, model, exclude=exclude)
        if not (len(db) == 0 and db.model is None and q.place is not None):
            return _ranked(db, q, k, prefilter, latent_only, details, db_paths)
    return _places_for_frame(path, frame, db_paths, k, exclude, details)


def search_points(xyz, db_paths, k: int = 5, *, prefilter: int | None = None, rolls: int | None = None,
                  latent_only: bool = False, label: str = "points", details: bool = False):
    """Rank the frames of ``db_paths`` against an N×3 scan (projected and encoded with the
    database's RecNet model; place codes alone when the database has no latents)."""
    from .database import DEFAULT_PREFILTER, LatentDB
    from .encode import DEFAULT_ROLLS, query_from_points
    from .fused import PlaceDB, place_query
    from .place import place_heights

    prefilter = DEFAULT_PREFILTER if prefilter is None else prefilter
    rolls = DEFAULT_ROLLS if rolls is None else rolls
    xyz = np.asarray(xyz)
    db = LatentDB.from_paths(db_paths)
    if db.model is None:
        db = PlaceDB.from_paths(db_paths)
        q = place_query(place_heights(xyz), label=label)
        return _ranked(db, q, k, None, False, details, db_paths)
    q = query_from_points(db.model, xyz, rolls, label=label)
    return _ranked(db, q, k, prefilter, latent_only, details, db_paths)


def _places_for_frame(path, frame, db_paths, k, exclude, details):
    from ..container import RecFile
    from .entries import frame_entry
    from .fused import PlaceDB, place_query

    with RecFile.open(path) as rf:
        e = frame_entry(rf, frame)
    if e.place is None:
        raise InputError(f"{path}: frame {frame} has neither a latent descriptor nor a usable place code")
    q = place_query(e.place, pose=e.pose, timestamp=e.timestamp, label=e.label, path=e.path, frame=frame)
    db = PlaceDB.from_paths(db_paths, exclude=exclude)
    return _ranked(db, q, k, None, False, details, db_paths)


def _ranked(db, q, k, prefilter, latent_only, details, paths=None):
    if len(db) == 0:
        raise InputError(empty_database(db, paths))
    if latent_only:
        q.place = None
    t = time.perf_counter()
    matches = db.search(q, k=k) if prefilter is None else db.search(q, k=k, prefilter=prefilter)
    res = SearchResult(matches, db, q, time.perf_counter() - t)
    return res if details else matches


def empty_database(db, paths=None) -> str:
    """Why a database holds nothing to search, in one line."""
    why = f" ({len(db.skipped)} frames without a usable descriptor)" if db.skipped else ""
    if db.errors and not db.skipped:
        why = f" ({db.errors[0][0]}: {db.errors[0][1]})"
    where = f" ({', '.join(map(str, paths))})" if paths else ""
    return f"the database{where} holds no searchable scans{why}"

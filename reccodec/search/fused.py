"""Place codes in a search: the fused place + latent scoring that a :class:`~reccodec.search.database.LatentDB`
mixes in (:class:`PlaceIndex`), and the place-only :class:`PlaceDB` of frames without a usable latent.

The fused score and its calibration are those of :mod:`.place`: ĉ = σ(a·(s_place + w·cos H) + b),
or ĉ = σ(a₀·s_place + b₀) from the place code alone; the yaw is the place code's best sector shift.
"""

from __future__ import annotations

import numpy as np

from ..errors import RecError
from .entries import expand_paths, frame_entry
from .place import (PLACE_CANDIDATES, STEP, fused_score, place_int8, place_score, place_similarity, ring_nearest,
                    ring_sums)
from .scancontext import RINGS, SECTORS, shift_to_yaw
from .types import Match, Query, candidate_positions, pose_distance

__all__ = ["PlaceIndex", "PlaceDB", "place_query", "place_rank"]


class PlaceIndex:
    """The place codes of a :class:`~reccodec.search.database.LatentDB` (mixed in): N×R×S int8
    with their ring keys, and the fused scoring of candidates."""

    def _finalize_places(self) -> None:
        """Place codes as N×R×S int8 with their ring sums, kept only while every entry has one.
        Runs before the new latents join ``_lat``."""
        if not self._pparts:
            return
        old_ok = self._lat is None or self._pl is not None
        if old_ok and all(p is not None for p in self._pparts):
            new = np.stack(self._pparts)
            self._pl = new if self._pl is None else np.concatenate([self._pl, new])
            self._rk = ring_sums(new) if self._rk is None else np.concatenate([self._rk, ring_sums(new)])
        else:
            self._pl = self._rk = None
        self._pparts = []

    @property
    def has_places(self) -> bool:
        """Whether every entry has a place code (the search then fuses it with the latent)."""
        self._finalize()
        return self._pl is not None and len(self._pl) == len(self)

    def _place_rows(self, idx: np.ndarray) -> np.ndarray:
        """int8 place codes of entries ``idx``."""
        return self._pl[idx]

    def _ring_keys(self) -> np.ndarray:
        """N×R int16 ring sums (:func:`ring_sums`)."""
        return self._rk

    def place_of(self, i: int) -> np.ndarray:
        """Place-code heights (m) of entry ``i``."""
        return self._place_rows(np.array([int(i)]))[0].astype(np.float32) * np.float32(STEP)

    def _ring_top(self, query, cand: np.ndarray) -> np.ndarray:
        """The ``place_candidates`` entries of ``cand`` nearest the query by place-code ring key."""
        k = int(self.place_candidates)
        if len(cand) <= k:
            return cand
        return cand[ring_nearest(self._ring_keys()[cand], query.place, k)]

    def place_parts(self, query, idx) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(place similarity, best sector shift, latent descriptor cosine) of entries ``idx``."""
        idx = np.asarray(idx, dtype=np.int64)
        cos = self.base_exact_prefilter(query, idx)[0]  # the base formula, as the learned tail's ĉ
        sim, shift = place_similarity(query.place, self._place_rows(idx).astype(np.float32) * np.float32(STEP))
        return sim, shift, cos

    def place_scores(self, query, idx) -> tuple[np.ndarray, np.ndarray]:
        """(ĉ, yaw_deg) of entries ``idx`` by the fused score of place codes and latent descriptors
        (:func:`reccodec.search.place.fused_score`); the yaw is the place code's best sector shift."""
        sim, shift, cos = self.place_parts(query, idx)
        return fused_score(sim, cos), shift_to_yaw(shift)


def place_rank(ring_keys: np.ndarray, rows, place: np.ndarray, k: int, candidates=None,
               place_candidates: int = PLACE_CANDIDATES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``k`` best entries by place code alone, as :meth:`PlaceDB.search` ranks them: the
    ``place_candidates`` nearest ring keys (N×R int16, :func:`ring_sums`) among ``candidates``
    (a boolean mask or positions; default all), scored by ĉ = σ(a₀·s + b₀) of the Scan Context
    similarity. ``rows(idx)``: the int8 place codes of entries ``idx``. Returns (positions,
    ĉ, yaw in degrees), best first."""
    cand = candidate_positions(candidates, len(ring_keys))
    kk = int(place_candidates)
    if len(cand) > kk:
        cand = np.sort(cand[ring_nearest(ring_keys[cand], place, kk)])
    if len(cand) == 0 or k <= 0:
        return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    sim, shift = place_similarity(place, rows(cand).astype(np.float32) * np.float32(STEP))
    score, yaw = place_score(sim), shift_to_yaw(shift)
    order = np.argsort(-score, kind="stable")[: int(k)]
    return cand[order], score[order], yaw[order]


def place_query(place: np.ndarray, **info):
    """A :class:`~reccodec.search.types.Query` with a place code and no latent (for :class:`PlaceDB`)."""
    return Query(np.zeros((0, 0, 0), np.float32), np.zeros(0, np.int64), 0, 1, place=place, **info)


class PlaceDB:
    """Frames with a place code and no usable latent (sensors without a RecNet model): searched
    by the place code alone. The candidates are the ``place_candidates`` nearest ring keys,
    scored by 1 − the Scan Context distance; ĉ = σ(a₀·s + b₀), the yaw from the best sector shift."""

    model = None

    def __init__(self):
        self.entries: list = []
        self.skipped: list[tuple[str, str]] = []
        self.errors: list[tuple[str, str]] = []
        self._codes: list[np.ndarray] = []
        self._pl: np.ndarray | None = None
        self._rk: np.ndarray | None = None
        self.place_candidates = PLACE_CANDIDATES

    @classmethod
    def from_paths(cls, paths, exclude: set | None = None) -> "PlaceDB":
        """Every frame of ``paths`` with a place code (unreadable files to ``errors``, frames without one to ``skipped``)."""
        from ..container import RecFile

        db, exclude = cls(), exclude or set()
        for p in expand_paths(paths):
            try:
                with RecFile.open(p) as rf:
                    for i in range(len(rf)):
                        e = frame_entry(rf, i)
                        if (e.path, e.frame) in exclude:
                            continue
                        if e.place is None:
                            db.skipped.append((e.label, "no place code (written with --no-latent or an older writer)"))
                        else:
                            db.add(e)
            except (RecError, OSError) as exc:
                db.errors.append((p, str(exc).splitlines()[0] if str(exc) else type(exc).__name__))
        return db

    def add(self, entry) -> int:
        self._codes.append(place_int8(entry.place))
        self.entries.append(entry.without_place())
        self._pl = None
        return len(self.entries) - 1

    def __len__(self) -> int:
        return len(self.entries)

    def _finalize(self) -> None:
        if self._pl is None or len(self._pl) != len(self.entries):
            self._pl = np.stack(self._codes) if self._codes else np.zeros((0, RINGS, SECTORS), np.int8)
            self._rk = ring_sums(self._pl)

    def search(self, query, k: int = 5, **_) -> list:
        """The ``k`` best matches of a query with a place code (``query.place``, heights in m)."""
        self._finalize()
        if query.place is None:
            raise RecError("the query has no place code")
        n, kk = len(self), int(self.place_candidates)
        cand = np.sort(ring_nearest(self._rk, query.place, kk)) if n > kk else np.arange(n)
        sim, shift = place_similarity(query.place, self._pl[cand].astype(np.float32) * np.float32(STEP))
        score, yaw = place_score(sim), shift_to_yaw(shift)
        order = np.argsort(-score, kind="stable")[: max(0, int(k))]
        out = []
        for o in order:
            e = self.entries[int(cand[o])]
            out.append(Match(int(cand[o]), float(score[o]), float(yaw[o]), e, distance_m=pose_distance(e, query.pose)))
        return out

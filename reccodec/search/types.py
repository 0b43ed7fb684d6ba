"""The records of a search: where a database latent came from (:class:`Entry`), a query's
latents at its yaw rolls (:class:`Query`), the per-entry results of one query (:class:`Scores`)
and a ranked :class:`Match`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .align import cum_energy

__all__ = ["Entry", "Match", "Query", "Scores", "pose_distance", "candidate_positions"]


@dataclass(slots=True)
class Entry:
    """Where a database latent came from."""

    path: str
    frame: int = 0
    pose: np.ndarray | None = None  # 4×4 T_world_sensor
    timestamp: float | None = None
    codec: str = ""
    archive: bool = False
    place: np.ndarray | None = field(default=None, repr=False, compare=False)  # R×S heights (m)

    @property
    def label(self) -> str:
        return f"{self.path}#{self.frame}" if self.archive else self.path

    def without_place(self) -> "Entry":
        """This entry without its float place heights (a database keeps its own int8 copy)."""
        return self if self.place is None else replace(self, place=None)


@dataclass
class Match:
    index: int
    score: float
    yaw_deg: float
    entry: Entry
    prefilter: float = float("nan")
    roll_px: int = 0
    shift_cols: int = 0
    distance_m: float | None = None

    def to_dict(self) -> dict:
        e = self.entry
        return {
            "path": e.path, "frame": e.frame, "score": round(float(self.score), 6),
            "yaw_deg": round(float(self.yaw_deg), 2), "prefilter": None if math.isnan(self.prefilter) else round(float(self.prefilter), 6),
            "distance_m": None if self.distance_m is None else round(float(self.distance_m), 3),
            "timestamp": e.timestamp, "codec": e.codec,
        }


def pose_distance(entry: Entry, query_pose: np.ndarray | None) -> float | None:
    """Metres between an entry's and a query's positions, when both poses are known."""
    if query_pose is None or entry.pose is None:
        return None
    return float(np.linalg.norm(entry.pose[:3, 3] - query_pose[:3, 3]))


@dataclass
class Query:
    """A query's latents at ``rolls_px`` yaw rolls of its range image (R×C×W float32)."""

    latents: np.ndarray
    rolls_px: np.ndarray
    width: int
    col_px: int
    pose: np.ndarray | None = None
    timestamp: float | None = None
    label: str = ""
    path: str | None = None
    frame: int = 0
    place: np.ndarray | None = None  # R×S place code heights (:mod:`.place`), when the query has one
    _feat: tuple | None = field(default=None, repr=False, compare=False)
    _desc: tuple | None = field(default=None, repr=False, compare=False)

    def descriptors(self, db: "LatentDB") -> np.ndarray:  # noqa: F821 (any database class)
        """R×D prefilter descriptors of the rolls for ``db`` (:meth:`LatentDB.describe`), computed once."""
        key = db.descriptor_key
        if self._desc is None or self._desc[0] != key:
            self._desc = (key, db.describe(self.latents))
        return self._desc[1]

    def features(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-roll alignment features, computed once: the centred latents transposed to
        R×W×C (contiguous, for the cross-correlation matmul) and their cumulative column
        energies R×(W+1)."""
        if self._feat is None:
            q = np.asarray(self.latents, dtype=np.float32)
            qc = q - q.mean(axis=2, keepdims=True)
            self._feat = (np.ascontiguousarray(qc.transpose(0, 2, 1)), cum_energy(qc))
        return self._feat


@dataclass
class Scores:
    """Per-entry results of one query (length N of the database).

    ``score`` is the tail's ĉ where the entry was reranked and NaN elsewhere; ``rank_key``
    orders every entry (reranked ones first, by ĉ, then the rest by prefilter similarity).
    """

    score: np.ndarray
    prefilter: np.ndarray
    yaw_deg: np.ndarray
    roll_px: np.ndarray
    shift_cols: np.ndarray

    @property
    def rank_key(self) -> np.ndarray:
        k = np.where(np.isnan(self.score), self.prefilter - 4.0, self.score)
        return np.where(np.isnan(self.prefilter) & np.isnan(self.score), -np.inf, k)


def candidate_positions(candidates, n: int) -> np.ndarray:
    """Database positions from ``candidates``: None (all ``n``), a boolean mask, or positions
    (sorted, duplicates dropped)."""
    if candidates is None:
        return np.arange(n)
    c = np.asarray(candidates)
    return np.flatnonzero(c) if c.dtype == bool else np.unique(c.astype(np.int64))

"""The latent database, ĉ = T(β_query, β_map), the tail of Sec. III-D of the paper.

A :class:`LatentDB` holds the latents of `.rec` files, directories and archives, read from the frame headers
(``range`` frames carry a descriptor there) or from ``recnet`` payloads (the payload *is* the latent);
geometry is never decoded. A query is scored against the whole database by a cheap prefilter and a batched
tail call on the best candidates. When every entry and the query have a place code (:mod:`.place`), its
nearest ring keys join the candidates and ĉ is the fused score of place code and latent descriptor.

Prefilter. The standardised pooled descriptors are held as int8 rows (one scale per row) and dotted with the
query in exact integer sums; the entries that the int8 values, within their error bound, cannot place on
either side of the cut are rescored from the float32 descriptors, so the reranked set and its prefilter values
are those of the float32 formulation.

Descriptor tails. When the model's tail is a learned :class:`~reccodec.learn.model.DescriptorTail` (a shipped
``tail-*.npz`` of kind ``descriptor``), its unit descriptors H(β) replace the pooled ones (compared as they
are, without the database standardisation), ĉ of the reranked entries is its calibrated exact cosine, and the
coarse pass is skipped (H already has C values).

Coarse pass. On a large map (more than ``coarse_keep`` candidates, 1024 by default) a cheaper, yaw-invariant
pass runs first: the per-channel means of the latent (C values, float16; the pooled descriptor at one block),
standardised and compared by cosine like the prefilter. Only its best ``coarse_keep`` candidates go on to the
prefilter, so a query's cost stops growing with the map beyond C values per entry. A map no larger than
``coarse_keep`` is unaffected.

Query encoding and the yaw search: :mod:`.encode`; the column alignment: :mod:`.align`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, RecError
from ..threads import search_threads
from .align import best_shift_from_features, tail_nhwc, wrap_deg
from .descriptors import (CoarseIndex, PackedRows, dot_int8, guard_sd, learned_descriptor, normalize_rows,
                          pooled_descriptor, quantize_rows)
from .entries import expand_paths
from .fused import PlaceIndex
from .place import PLACE_CANDIDATES, place_int8
from .reader import read_rec_latents
from .types import Entry, Match, Query, Scores, pose_distance

__all__ = ["LatentDB", "DEFAULT_PREFILTER", "COARSE_KEEP"]

DEFAULT_PREFILTER = 32  # candidates reranked by the tail (bench_query.py: recall against latency)
COARSE_KEEP = 1024  # candidates the coarse pass hands to the prefilter on larger maps
_CHUNK = 512


@dataclass
class LatentDB(PlaceIndex):
    """Latents (float16, N×C×W) of one RecNet model, with their entries and prefilter descriptors."""

    model: object
    entries: list[Entry] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (label, reason)
    errors: list[tuple[str, str]] = field(default_factory=list)  # unreadable files
    _parts: list[np.ndarray] = field(default_factory=list, repr=False)
    _lat: np.ndarray | None = field(default=None, repr=False)
    _desc: np.ndarray | None = field(default=None, repr=False)
    _packed: PackedRows | None = field(default=None, repr=False)
    _mu: np.ndarray | None = field(default=None, repr=False)
    _sd: np.ndarray | None = field(default=None, repr=False)
    _dscale: np.ndarray | None = field(default=None, repr=False)
    _raw: np.ndarray | None = field(default=None, repr=False)
    _coarse: CoarseIndex | None = field(default=None, repr=False)
    _pparts: list = field(default_factory=list, repr=False)  # per-entry int8 place codes (None: none)
    _pl: np.ndarray | None = field(default=None, repr=False)  # N×R×S int8, when every entry has one
    _rk: np.ndarray | None = field(default=None, repr=False)  # N×R ring keys of _pl
    coarse_keep: int = COARSE_KEEP
    place_candidates: int = PLACE_CANDIDATES

    # ---- building
    @classmethod
    def from_paths(cls, paths, model=None, exclude: set[tuple[str, int]] | None = None) -> "LatentDB":
        """Database of every frame of ``paths`` (`.rec` files, archives, directories searched
        recursively for ``*.rec``). Unreadable files go to ``errors``; frames without a latent,
        or made by another model than ``model`` (default: the first frame's), to ``skipped``."""
        db = cls(model)
        exclude = exclude or set()
        files = expand_paths(paths)
        for p in files:
            try:
                entries, lats, models, skipped = read_rec_latents(p)
            except (RecError, OSError) as exc:
                db.errors.append((p, str(exc).splitlines()[0] if str(exc) else type(exc).__name__))
                continue
            db.skipped.extend(skipped)
            for e, z, m in zip(entries, lats, models):
                if (e.path, e.frame) in exclude:
                    continue
                if db.model is None:
                    db.model = m
                if m.sha256 != db.model.sha256:
                    why = f"made with model {m.id} {m.sha256[:12]}, not {db.model.id} {db.model.sha256[:12]}"
                    db.skipped.append((e.label, why))
                    continue
                db.add(z, e)
        return db

    @classmethod
    def from_latents(cls, model, latents: np.ndarray, entries: list[Entry] | None = None,
                     places: np.ndarray | None = None) -> "LatentDB":
        """Database of N×C×W latents (and optionally N×R×S place-code heights)."""
        db = cls(model)
        z = np.asarray(latents)
        db._parts.append(z.astype(np.float16))
        db.entries = list(entries) if entries is not None else [Entry(f"#{i}", i) for i in range(len(z))]
        if len(db.entries) != len(z):
            raise InputError("entries and latents differ in length")
        src = places if places is not None else [e.place for e in db.entries]
        if len(src) != len(z):
            raise InputError("places and latents differ in length")
        db._pparts.extend(None if p is None else place_int8(p) for p in src)
        db.entries = [e.without_place() for e in db.entries]
        return db

    def add(self, latent: np.ndarray, entry: Entry | None = None) -> int:
        z = np.asarray(latent, dtype=np.float32)
        self._parts.append(z[None].astype(np.float16))
        entry = entry or Entry(f"#{len(self.entries)}", len(self.entries))
        self._pparts.append(None if entry.place is None else place_int8(entry.place))
        self.entries.append(entry.without_place())
        return len(self.entries) - 1

    def __len__(self) -> int:
        return len(self.entries)

    def _finalize(self) -> None:
        if not self._parts:
            return
        self._finalize_places()
        parts = ([self._lat] if self._lat is not None else []) + self._parts
        self._lat = np.concatenate(parts, axis=0) if len(parts) > 1 else parts[0]
        self._parts = []
        d = np.concatenate([self.describe(self._lat[i : i + 2048]) for i in range(0, len(self._lat), 2048)])
        if self.learned:
            self._mu, self._sd = self._unit_stats(d.shape[1])
        else:
            if self._coarse is None:
                self._coarse = CoarseIndex(self._lat.shape[1])
            for i in range(len(self._coarse), len(self._lat), 2048):
                self._coarse.add(self._lat[i : i + 2048])
            self._mu = d.mean(axis=0)
            self._sd = guard_sd(d.std(axis=0))
        q8, sc = zip(*(quantize_rows(self._standardize(d[i : i + 2048])) for i in range(0, len(d), 2048)))
        self._desc, self._dscale = np.concatenate(q8), np.concatenate(sc)
        self._packed = PackedRows(self._desc)
        self._raw = d  # float32 prefilter descriptors: exact rescoring of the prefilter's cut

    @property
    def learned(self) -> bool:
        """Whether the model's tail is a learned descriptor tail (:class:`~reccodec.learn.model.DescriptorTail`):
        the prefilter then compares H(β) by cosine, and ĉ is its calibrated value."""
        return self.model is not None and hasattr(self.model.net.tail, "embed")

    @staticmethod
    def _unit_stats(dim: int) -> tuple[np.ndarray, np.ndarray]:
        """(μ, σ) that leave learned unit descriptors as they are: no database standardisation."""
        return np.zeros(dim, np.float32), np.ones(dim, np.float32)

    @property
    def descriptor_key(self):
        return id(self.model.net.tail) if self.learned else "pooled"

    def describe(self, latents: np.ndarray) -> np.ndarray:
        """Prefilter descriptors (float32 holding float16 values) of n×C×W latents: the learned
        H(β) of a descriptor tail, else the pooled latent (:func:`pooled_descriptor`)."""
        if self.learned:
            return learned_descriptor(self.model.net.tail, latents)
        return pooled_descriptor(latents)

    def _standardize(self, d: np.ndarray) -> np.ndarray:
        return normalize_rows((d - self._mu) / self._sd).astype(np.float32)

    @property
    def latents(self) -> np.ndarray:
        """N×C×W float16."""
        self._finalize()
        if self._lat is None:
            c, _, w = self.model.net.latent_shape
            return np.zeros((0, c, w), np.float16)
        return self._lat

    def poses(self) -> np.ndarray:
        """N×3 positions (NaN where unknown)."""
        rows = [e.pose[:3, 3] if e.pose is not None else [np.nan] * 3 for e in self.entries]
        return np.array(rows, float).reshape(-1, 3)

    # ---- scoring
    def prefilter(self, query: Query, candidates=None) -> tuple[np.ndarray, np.ndarray]:
        """Cosine of pooled descriptors, max over the query's rolls: (similarity N, per-roll N×R).

        The database side is held as int8 rows with a float32 scale each (:func:`quantize_rows`),
        the dot products are exact integer sums (:func:`dot_int8`)."""
        self._finalize()
        n = len(self)
        qd = self._standardize(query.descriptors(self))
        with search_threads():
            # the prepacked whole database beats multiplying a gathered subset, where the int8 kernel serves
            if candidates is None or len(candidates) > n // 4 or self._packed.fast:
                per = dot_int8(self._packed, self._dscale, qd)
                if candidates is not None:
                    keep = np.zeros(n, bool)
                    keep[candidates] = True
                    per[~keep] = np.nan
            else:
                per = np.full((n, len(qd)), np.nan, np.float32)
                per[candidates] = dot_int8(self._desc[candidates], self._dscale[candidates], qd)
        with np.errstate(invalid="ignore"):
            best = np.max(per, axis=1) if len(qd) > 1 else per[:, 0]
        return best, per

    def score(self, query: Query, candidates=None, prefilter: int | None = DEFAULT_PREFILTER,
              rolls_per_candidate: int = 1, max_shift: int | None = None) -> Scores:
        """Score one query against the database (or ``candidates``: a bool mask or indices).

        With ``prefilter`` = N > 0 only the N best entries by pooled-descriptor cosine are scored
        by the tail; ``None`` or 0 scores every candidate (one tail call per entry).
        """
        if self.model is None or len(self) == 0:
            raise InputError("the database is empty")
        with search_threads():
            return self._score(query, candidates, prefilter, rolls_per_candidate, max_shift)

    def _score(self, query, candidates, prefilter, rolls_per_candidate, max_shift) -> Scores:
        n = len(self)
        cand = np.arange(n) if candidates is None else np.asarray(candidates)
        if cand.dtype == bool:
            cand = np.flatnonzero(cand)
        keep = max(int(self.coarse_keep), 8 * int(prefilter or 0))
        if prefilter and len(cand) > keep and not self.learned:  # a learned descriptor is compact already
            cand, candidates = self.coarse_top(query, cand, keep), True
        pf, per = self.prefilter(query, cand if candidates is not None else None)
        out = Scores(np.full(n, np.nan, np.float32), pf.astype(np.float32), np.full(n, np.nan),
                     np.zeros(n, np.int64), np.zeros(n, np.int64))
        if len(cand) == 0:
            return out
        if prefilter and int(prefilter) < len(cand):
            sel = self._refine(query, cand, int(prefilter), pf, per)
            out.prefilter[sel] = pf[sel]
        else:
            sel = cand
            if len(query.latents) > 1:  # the rolls are ranked by the float32 values
                pf[sel], per[sel] = self.exact_prefilter(query, sel)
                out.prefilter[sel] = pf[sel]
        if fuse := self.learned and query.place is not None and self.has_places:  # + nearest ring keys
            sel = np.union1d(sel, self._ring_top(query, cand))
            out.prefilter[sel] = pf[sel]
        if fuse:  # the yaw comes from the place code: no latent alignment
            out.score[sel], out.yaw_deg[sel] = self.place_scores(query, sel)
            return out
        sc, yaw, rp, sh = self.tail_scores(query, sel, per[sel], rolls_per_candidate, max_shift)
        out.score[sel], out.yaw_deg[sel], out.roll_px[sel], out.shift_cols[sel] = sc, yaw, rp, sh
        return out

    def coarse_top(self, query: Query, cand: np.ndarray, keep: int) -> np.ndarray:
        """The coarse pass: the ``keep`` candidates nearest the query by channel means."""
        self._finalize()
        with search_threads():
            return self._coarse.top(query.latents, np.asarray(cand, dtype=np.int64), keep)

    def prefilter_error(self, query: Query) -> np.ndarray:
        """Per-entry bound (8 σ) of |int8 prefilter − float32 prefilter|: a unit row rounded to
        a step Δ errs by Δ/√12 per value against the unit query (whose split keeps ~20 bits)."""
        self._finalize()
        return 8.0 * (self._dscale.astype(np.float64) / math.sqrt(12.0) + 1e-5)

    def raw_descriptors(self, idx) -> np.ndarray:
        """float32 prefilter descriptors (:meth:`describe`) of entries ``idx``."""
        self._finalize()
        return self._raw[np.asarray(idx, dtype=np.int64)]

    def exact_prefilter(self, query: Query, idx) -> tuple[np.ndarray, np.ndarray]:
        """The float32 prefilter of entries ``idx`` (len(idx), len(idx)×R)."""
        self._finalize()
        qd = self._standardize(query.descriptors(self))
        idx = np.asarray(idx, dtype=np.int64)
        per = np.empty((len(idx), len(qd)), np.float32)
        for s in range(0, len(idx), 1024):
            per[s : s + 1024] = self._standardize(self.raw_descriptors(idx[s : s + 1024])) @ qd.T
        return (per.max(axis=1) if len(idx) else np.zeros(0, np.float32)), per

    # the in-memory formula whatever a subclass does with exact_prefilter: the descriptor cosine
    # that every database class's learned and fused ĉ is computed from
    base_exact_prefilter = exact_prefilter

    def _refine(self, query: Query, cand: np.ndarray, k: int, pf: np.ndarray, per: np.ndarray) -> np.ndarray:
        """The ``k`` best of ``cand`` by the float32 prefilter: the int8 top 2k are rescored
        exactly, which bounds the k-th best value from below; every other entry whose int8
        value (+ its error bound) reaches that bound is rescored too. ``pf``/``per`` are updated."""
        err = self.prefilter_error(query)
        first = cand[np.argpartition(-pf[cand], 2 * k - 1)[: 2 * k]] if 2 * k < len(cand) else cand
        best, exact = self.exact_prefilter(query, first)
        floor = float(np.partition(best, len(best) - k)[len(best) - k])  # k exact values reach it
        done = np.zeros(len(pf), bool)
        done[first] = True
        pf[first], per[first] = best, exact
        more = cand[~done[cand] & (pf[cand] + err[cand] >= floor)]
        if len(more):
            best, exact = self.exact_prefilter(query, more)
            pf[more], per[more] = best, exact
        near = np.concatenate([first, more])
        return near[np.argpartition(-pf[near], k - 1)[:k]] if k < len(near) else near

    def tail_scores(self, query: Query, idx, per: np.ndarray | None = None, rolls_per_candidate: int = 1,
                    max_shift: int | None = None):
        """(ĉ, yaw_deg, roll_px, shift_cols) of entries ``idx``: each is aligned to its best
        query rolls (by prefilter similarity ``per``, len(idx)×R) and scored by the tail."""
        idx = np.asarray(idx, dtype=np.int64)
        R = len(query.latents)
        if per is None:
            per = self.prefilter(query)[1][idx]
        m = max(1, min(int(rolls_per_candidate), R))
        if max_shift is None:
            step = query.width / (R * query.col_px)  # latent columns between rolls
            max_shift = int(math.ceil(step / 2)) + 1 if R > 1 else 12
        n = len(idx)
        if self.learned:
            return self._learned_scores(query, idx, max_shift)
        score, yaw = np.full(n, -np.inf), np.full(n, np.nan)
        roll, shift = np.zeros(n, np.int64), np.zeros(n, np.int64)
        for s in range(0, n, _CHUNK):
            sl = slice(s, s + _CHUNK)
            rolls = np.argsort(-per[sl], axis=1, kind="stable")[:, :m]  # best rolls per entry
            for j in range(m):
                sc, y, rp, sh = self._align_and_tail(query, idx[sl], rolls[:, j], max_shift)
                upd = sc > score[sl]
                for arr, v in ((score, sc), (yaw, y), (roll, rp), (shift, sh)):
                    arr[sl][upd] = v[upd]
        return score, yaw, roll, shift

    def _learned_scores(self, query: Query, idx: np.ndarray, T: int):
        """ĉ = σ(a·cos + b) of the exact descriptor cosine (max over rolls); the yaw from the best
        roll and its residual column shift, as for the paper's tail."""
        import torch

        # the base formula over the stored float16 descriptors, so every database class gives the same ĉ
        pf, per = LatentDB.exact_prefilter(self, query, idx)
        roll = np.argmax(per, axis=1) if len(idx) else np.zeros(0, np.int64)
        t = np.zeros(len(idx), np.int64)
        for s in range(0, len(idx), _CHUNK):
            t[s : s + _CHUNK] = self._column_shift(query, idx[s : s + _CHUNK], roll[s : s + _CHUNK], T)[1]
        with torch.inference_mode():
            sc = self.model.net.tail.score(torch.from_numpy(pf.astype(np.float32))).numpy()
        rp = query.rolls_px[roll]
        yaw = wrap_deg((query.col_px * t - rp) * 360.0 / query.width)
        return sc.astype(np.float64), yaw, rp, t

    def _column_shift(self, query: Query, idx: np.ndarray, roll: np.ndarray, T: int):
        """(database latents n×C×W float32, residual column shift of each against its query roll)."""
        import torch

        d = torch.from_numpy(np.ascontiguousarray(self.latents[idx])).float().numpy()  # n×C×W
        qT, nq = query.features()
        return d, best_shift_from_features(qT, nq, roll, d, T)

    def _align_and_tail(self, query: Query, idx: np.ndarray, roll: np.ndarray, T: int):
        import torch

        d, t = self._column_shift(query, idx, roll, T)
        W = d.shape[2]
        q = np.asarray(query.latents, np.float32)
        a = d.copy()  # uncovered columns: zero delta
        for s in np.unique(t):  # aligned[:, i] = q[:, i + t] where 0 <= i + t < W
            g = np.flatnonzero(t == s)
            a[g, :, max(0, -s) : min(W, W - s)] = q[roll[g], :, max(0, s) : min(W, W + s)]
        with search_threads(), torch.inference_mode():
            sc = tail_nhwc(self.model.net.tail)(torch.from_numpy(a)[:, :, None, :],
                                                 torch.from_numpy(d)[:, :, None, :]).numpy()
        rp = query.rolls_px[roll]
        yaw = wrap_deg((query.col_px * t - rp) * 360.0 / query.width)
        return sc.astype(np.float64), yaw, rp, t

    def search(self, query: Query, k: int = 5, **kw) -> list[Match]:
        """The ``k`` best matches by tail score (see :meth:`score`)."""
        if kw.get("prefilter", DEFAULT_PREFILTER):
            kw["prefilter"] = max(int(kw.get("prefilter", DEFAULT_PREFILTER)), int(k))  # rerank at least k
        s = self.score(query, **kw)
        key = s.rank_key
        valid = np.flatnonzero(~np.isnan(s.score))
        order = valid[np.argsort(-key[valid], kind="stable")][: max(0, int(k))]
        res = []
        for i in order:
            e = self.entries[i]
            res.append(Match(int(i), float(s.score[i]), float(s.yaw_deg[i]), e, float(s.prefilter[i]),
                             int(s.roll_px[i]), int(s.shift_cols[i]), pose_distance(e, query.pose)))
        return res

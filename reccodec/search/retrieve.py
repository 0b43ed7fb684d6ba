"""Place recognition on RecNet latents: ĉ = T(β_query, β_map), the tail of Sec. III-D of the paper.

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

Yaw. The encoder's convolutions are not circular: its width stride is 8, so rolling the range image by 8
columns shifts the 64 latent columns *linearly* by one (exactly, away from the ends), and a latent column
summarises a ~158° window of the front ~200° of the scan. A circular shift of the latent therefore does not
model a large yaw change (a 180° revisit shares only a few columns). The query is instead encoded at ``rolls``
evenly spaced yaw rolls of its range image (8 by default: 45° apart), and each candidate is aligned to the
best roll by a residual linear column shift found by normalised cross-correlation.

Yaw convention. ``yaw_deg`` is the heading of the query sensor relative to the matched scan, counter-clockwise
about z, in (−180, 180]: a query taken by the same sensor turned left by ψ reports +ψ; rotating the query's
points by +α about z reports −α. One latent column is 8 image columns (3.2° at 900 columns).
"""

from __future__ import annotations

import math
import os
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from ..errors import CodecError, InputError, RecError
from .entries import Entry, Match, expand_paths, frame_entry, pose_distance
from .place import PLACE_CANDIDATES, PlaceIndex, place_heights, place_int8
from .descriptors import (CoarseIndex, PackedRows, _guard_sd, _normalize_rows, dot_int8, learned_descriptor,
                          pooled_descriptor, quantize_rows)

__all__ = [
    "Entry", "Match", "Query", "Scores", "LatentDB", "col_px", "encode_query", "query_from_latent",
    "query_from_points", "query_from_rec", "read_rec_latents", "pooled_descriptor", "DEFAULT_ROLLS",
    "DEFAULT_PREFILTER", "best_shift", "dot_int8", "quantize_rows", "search_threads",
]

DEFAULT_ROLLS = 8
DEFAULT_PREFILTER = 32  # candidates reranked by the tail (bench_query.py: recall against latency)
COARSE_KEEP = 1024  # candidates the coarse pass hands to the prefilter on larger maps
_CHUNK = 512


def col_px(net) -> int:
    """Image columns per latent column: the product of the encoder's width strides (8)."""
    from ..learn.model import VARIANTS

    return int(np.prod([s[1] for s, _, _ in VARIANTS[net.variant]["layers"]]))


def _wrap_deg(a):
    a = np.mod(np.asarray(a, dtype=np.float64) + 180.0, 360.0) - 180.0
    return np.where(a == -180.0, 180.0, a)


# --------------------------------------------------------------------------- records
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

    def descriptors(self, db: "LatentDB") -> np.ndarray:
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
            self._feat = (np.ascontiguousarray(qc.transpose(0, 2, 1)), _cum_energy(qc))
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


# --------------------------------------------------------------------------- queries
def encode_query(model, image: np.ndarray, rolls: int = DEFAULT_ROLLS, latent: np.ndarray | None = None,
                 **info) -> Query:
    """Encode a range image at ``rolls`` yaw rolls in one batch (roll 0 may be given as ``latent``)."""
    import torch

    from ..codecs.recnet.engine import _one_thread
    from ..learn.model import normalize_range

    img = np.asarray(image, dtype=np.float32)
    h, w = model.net.input_hw
    if img.shape != (h, w):
        raise InputError(f"range image is {img.shape[0]}x{img.shape[1]}, the model needs {h}x{w}")
    rolls = max(1, int(rolls))
    offs = np.array([int(round(i * w / rolls)) for i in range(rolls)], dtype=np.int64)
    stack = np.stack([np.roll(img, int(o), axis=1) for o in offs])[:, None]
    with _one_thread(), torch.inference_mode():
        z = model.net.encode(normalize_range(torch.from_numpy(stack)))[:, :, 0, :].numpy().copy()
    if latent is not None:
        z[0] = np.asarray(latent, dtype=np.float32)
    return Query(z, offs, w, col_px(model.net), **info)


def query_from_latent(model, latent: np.ndarray, **info) -> Query:
    """A single-roll query (no yaw search beyond the residual column shift)."""
    z = np.asarray(latent, dtype=np.float32)[None]
    return Query(z, np.zeros(1, np.int64), model.net.input_hw[1], col_px(model.net), **info)


def query_from_points(model, xyz: np.ndarray, rolls: int = DEFAULT_ROLLS, **info) -> Query:
    from ..projection import project

    pts = np.asarray(xyz)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError(f"points must be an N×3 array, got shape {pts.shape}")
    pts = pts[np.isfinite(pts[:, :3]).all(axis=1), :3]
    if not len(pts):
        raise InputError("the query has no finite points")
    if "place" not in info:
        info["place"] = place_heights(pts)
    return encode_query(model, project(pts, model.sensor).range, rolls, **info)


def query_from_rec(path, frame: int = 0, model=None, rolls: int = DEFAULT_ROLLS,
                   decode: bool = True) -> tuple[Query, object]:
    """Query from frame ``frame`` of a `.rec` file: its stored latent is roll 0; with ``decode``
    the frame's range image (the recnet decoder's output for recnet frames) gives the other rolls.
    Returns (query, model)."""
    from ..container import RecFile

    with RecFile.open(path) as rf:
        if not 0 <= frame < len(rf):
            raise InputError(f"{path}: no frame {frame} (the file has {len(rf)})")
        entries, lats, models, skipped = [], [], [], []
        _read_frames(rf, [frame], entries, lats, models, skipped)
        if skipped:
            raise InputError(f"{path}: {skipped[0][1]}")
        m = models[0]
        if model is not None and model.sha256 != m.sha256:
            raise CodecError(f"{path}: made with model {m.id} {m.sha256[:12]}, not {model.id} {model.sha256[:12]}")
        e = entries[0]
        info = dict(pose=e.pose, timestamp=e.timestamp, label=e.label, path=os.path.abspath(path), frame=frame,
                    place=e.place)
        if not decode or rolls <= 1:
            return query_from_latent(m, lats[0], **info), m
        img = _decode_range(rf.read_frame(frame), m)
    return encode_query(m, img, rolls, latent=lats[0], **info), m


def _decode_range(frame, model) -> np.ndarray:
    """The frame's range image in the model's geometry (decodes the payload)."""
    from ..codecs import codec_class
    from ..codecs.base import ImageCodec
    from ..projection import project
    from ..sensor import Sensor

    h = frame.header
    sens = Sensor.from_dict(h["sensor"])
    if not model.matches(sens):
        raise CodecError("the frame's sensor does not match the RecNet model")
    dec = codec_class(h["codec"]).for_header(h)
    params = h.get("codec_params", {})
    if isinstance(dec, ImageCodec):
        return np.asarray(dec.decode_image(params, frame.payload, sens), dtype=np.float32)
    return project(dec.decode(params, frame.payload, sens).xyz, sens).range


# --------------------------------------------------------------------------- reading latents
def _read_frames(rf, frames, entries, lats, models, skipped) -> None:
    """Latents of ``frames`` of an open RecFile: headers only, except recnet payloads (the latent)."""
    from ..codecs.recnet.engine import load_model
    from ..codecs.recnet.pack import unpack_latent

    memo: dict = {}
    for i in frames:
        info = rf.frames[i]
        h = info.header
        label = f"{rf.path}#{i}" if rf.archive else rf.path
        lat = h.get("latent")
        mod = h.get("model")
        if not isinstance(lat, dict):
            skipped.append((label, "no latent descriptor (written with --no-latent or without a RecNet model)"))
            continue
        if not isinstance(mod, dict) or not isinstance(mod.get("id"), str) or not isinstance(mod.get("sha256"), str):
            skipped.append((label, "latent without a model id"))
            continue
        try:
            key = (mod["id"], mod["sha256"])
            m = memo.get(key)
            if m is None:
                m = memo[key] = load_model(*key)  # lists the weights directory: once per file
            if lat.get("in_payload") is True:
                fr = rf.read_frame(i)  # the payload is the packed latent
                z = unpack_latent(h.get("codec_params", {}), fr.payload)
            else:
                z = unpack_latent(lat, lat.get("data", b""))
        except RecError as exc:
            skipped.append((label, str(exc).splitlines()[0] if str(exc) else type(exc).__name__))
            continue
        if z.shape != (m.net.latent_shape[0], m.net.latent_shape[2]):
            skipped.append((label, "latent shape does not match its model"))
            continue
        entries.append(frame_entry(rf, i))
        lats.append(z)
        models.append(m)


def read_rec_latents(path) -> tuple[list[Entry], list[np.ndarray], list, list[tuple[str, str]]]:
    """(entries, latents, models, skipped) of every frame of one `.rec` file or archive."""
    from ..container import RecFile

    entries, lats, models, skipped = [], [], [], []
    with RecFile.open(path) as rf:
        _read_frames(rf, range(len(rf)), entries, lats, models, skipped)
    return entries, lats, models, skipped


# --------------------------------------------------------------------------- database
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
            self._sd = _guard_sd(d.std(axis=0))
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
        return _normalize_rows((d - self._mu) / self._sd).astype(np.float32)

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
        yaw = _wrap_deg((query.col_px * t - rp) * 360.0 / query.width)
        return sc.astype(np.float64), yaw, rp, t

    def _column_shift(self, query: Query, idx: np.ndarray, roll: np.ndarray, T: int):
        """(database latents n×C×W float32, residual column shift of each against its query roll)."""
        import torch

        d = torch.from_numpy(np.ascontiguousarray(self.latents[idx])).float().numpy()  # n×C×W
        qT, nq = query.features()
        return d, _best_shift(qT, nq, roll, d, T)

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
            sc = _tail_nhwc(self.model.net.tail)(torch.from_numpy(a)[:, :, None, :],
                                                 torch.from_numpy(d)[:, :, None, :]).numpy()
        rp = query.rolls_px[roll]
        yaw = _wrap_deg((query.col_px * t - rp) * 360.0 / query.width)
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


_TAILS: dict = {}


def _tail_nhwc(tail):
    """An inference copy of ``tail`` with channels-last weights (its convolutions run ~25 %
    faster on the CPU); rebuilt when the tail's parameters change."""
    import copy

    import torch

    if tail.training:
        return tail
    key = (id(tail), tuple(p._version for p in tail.parameters()))
    hit = _TAILS.get(id(tail))
    if hit is None or hit[0] != key or hit[1] is not tail:
        fast = copy.deepcopy(tail).eval().to(memory_format=torch.channels_last)
        fast.requires_grad_(False)
        _TAILS.clear()  # one tail in use at a time
        _TAILS[id(tail)] = hit = (key, tail, fast)
    return hit[2]


def _cum_energy(xc: np.ndarray) -> np.ndarray:
    """n×(W+1) cumulative per-column energies of centred n×C×W latents (float64)."""
    e = np.einsum("ncw,ncw->nw", xc, xc)
    return np.concatenate([np.zeros((len(xc), 1)), np.cumsum(e, axis=1, dtype=np.float64)], axis=1)


_SHIFT_TABLES: dict = {}


def _shift_table(W: int, T: int):
    """Shifts in tie-break order (smaller |t| first, then the negative one) with, per shift,
    the flat indices j·W + (j − t) of the overlap's diagonal of a W×W Gram matrix."""
    key = (W, T)
    if key not in _SHIFT_TABLES:
        ts = np.array(sorted(range(-T, T + 1), key=lambda v: (abs(v), v)), np.int64)
        flat = np.zeros((len(ts), W), np.int64)
        mask = np.zeros((len(ts), W), np.float32)
        for k, t in enumerate(ts):
            j = np.arange(max(0, t), min(W, W + t))
            flat[k, : len(j)] = j * W + j - t
            mask[k, : len(j)] = 1.0
        lo, hi = np.maximum(0, ts), np.minimum(W, W + ts)
        _SHIFT_TABLES[key] = (ts, flat, mask, lo, hi)
    return _SHIFT_TABLES[key]


def _best_shift(qT: np.ndarray, nq: np.ndarray, roll: np.ndarray, d: np.ndarray, T: int) -> np.ndarray:
    """:func:`best_shift` of d against query rolls ``roll``, from the query's precomputed
    features (R×W×C centred, transposed; R×(W+1) cumulative energies)."""
    n, _, W = d.shape
    dc = d - d.mean(axis=2, keepdims=True)
    G = np.empty((n, W, W), np.float32)  # G[j, i] = q_j · d_i
    for r in np.unique(roll):
        sel = np.flatnonzero(roll == r)
        G[sel] = np.matmul(qT[r], dc[sel])
    nd = _cum_energy(dc)
    ts, flat, mask, lo, hi = _shift_table(W, int(min(T, W - 8)))
    num = np.einsum("nkw,kw->nk", G.reshape(n, -1)[:, flat], mask)
    nqr = nq[roll]
    den = np.sqrt((nqr[:, hi] - nqr[:, lo]) * (nd[:, hi - ts] - nd[:, lo - ts]))
    c = num / np.maximum(den, 1e-12)
    return ts[np.argmax(c, axis=1)]  # first maximum: ties keep the smaller shift


def best_shift(q: np.ndarray, d: np.ndarray, T: int) -> np.ndarray:
    """Linear column shift t ∈ [−T, T] maximising the normalised cross-correlation of
    q[:, j] and d[:, j − t] over their overlap (per-channel centred), for n×C×W batches."""
    q = np.asarray(q, np.float32)
    qc = q - q.mean(axis=2, keepdims=True)
    qT = np.ascontiguousarray(qc.transpose(0, 2, 1))
    return _best_shift(qT, _cum_energy(qc), np.arange(len(q)), np.asarray(d, np.float32), T)


_POOLS = threading.local()


TORCH_SEARCH_THREADS = 2  # torch's share of a search: the tail's batched convolutions gain from a second thread


@contextmanager
def search_threads(n: int = 1):
    """BLAS limited to ``n`` threads around a search, torch to at most TORCH_SEARCH_THREADS
    (never raised, so a process that runs searches back to back never resizes its pool): the
    batches are small, and oversubscribed pools cost far more than they give. The tail's
    scores do not depend on torch's thread count. Re-entrant; the BLAS libraries are looked
    up once per process."""
    global _CONTROLLER
    if getattr(_POOLS, "depth", 0):
        _POOLS.depth += 1
        try:
            yield
        finally:
            _POOLS.depth -= 1
        return
    import torch

    if _CONTROLLER is None:
        from threadpoolctl import ThreadpoolController

        _CONTROLLER = ThreadpoolController()
    prev = torch.get_num_threads()
    want = min(prev, max(int(n), TORCH_SEARCH_THREADS))
    _POOLS.depth = 1
    try:
        if prev != want:
            torch.set_num_threads(want)
        with _CONTROLLER.limit(limits=n, user_api="blas"):
            yield
    finally:
        _POOLS.depth = 0
        if prev != want:
            torch.set_num_threads(prev)


_CONTROLLER = None

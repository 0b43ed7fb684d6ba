"""Queries: a scan's RecNet latents at evenly spaced yaw rolls of its range image, from points,
a latent or a `.rec` frame.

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

import os

import numpy as np

from ..errors import CodecError, InputError
from ..threads import torch_threads
from .place import place_heights
from .reader import decode_range, read_frames
from .types import Query

__all__ = ["DEFAULT_ROLLS", "col_px", "encode_query", "query_from_latent", "query_from_points", "query_from_rec"]

DEFAULT_ROLLS = 8


def col_px(net) -> int:
    """Image columns per latent column: the product of the encoder's width strides (8)."""
    from ..learn.model import VARIANTS

    return int(np.prod([s[1] for s, _, _ in VARIANTS[net.variant]["layers"]]))


def encode_query(model, image: np.ndarray, rolls: int = DEFAULT_ROLLS, latent: np.ndarray | None = None,
                 **info) -> Query:
    """Encode a range image at ``rolls`` yaw rolls in one batch (roll 0 may be given as ``latent``)."""
    import torch

    from ..learn.model import normalize_range

    img = np.asarray(image, dtype=np.float32)
    h, w = model.net.input_hw
    if img.shape != (h, w):
        raise InputError(f"range image is {img.shape[0]}x{img.shape[1]}, the model needs {h}x{w}")
    rolls = max(1, int(rolls))
    offs = np.array([int(round(i * w / rolls)) for i in range(rolls)], dtype=np.int64)
    stack = np.stack([np.roll(img, int(o), axis=1) for o in offs])[:, None]
    with torch_threads(1), torch.inference_mode():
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
        read_frames(rf, [frame], entries, lats, models, skipped)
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
        img = decode_range(rf.read_frame(frame), m)
    return encode_query(m, img, rolls, latent=lats[0], **info), m

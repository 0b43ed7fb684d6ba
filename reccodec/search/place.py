"""The place code: a quantized Scan Context stored in every frame's header beside the RecNet latent.

The latent alone does not tell places apart as well as the layout of far structure does (the
model card measures it), so each frame also carries the polar max-height grid of
:mod:`.scancontext` (20 rings × 60 sectors over 80 m, heights + 2 m) as int8 steps of 0.1 m,
zstd-coded: ~0.5 kB. It is computed from the cloud itself, so it exists for every sensor, with
or without a RecNet model.

Search fuses the two (:func:`fused_score`): f = s_place + w·cos(H), s_place = 1 − the Scan
Context distance (min over sector shifts), cos(H) the learned descriptor cosine of the latents;
ĉ = σ(a·f + b) is calibrated like the descriptor tail (ĉ ≈ exp(−d / 10 m)). Where only place
codes exist, ĉ = σ(a₀·s_place + b₀). ``python -m reccodec.learn.place_fit`` fitted w, (a, b)
and (a₀, b₀) on a validation drive (docs/MODEL_CARD.md). docs/FORMAT.md specifies the header map.
"""

from __future__ import annotations

import numpy as np

from ..errors import CodecError, RecError
from .scancontext import LIDAR_HEIGHT, MAX_RADIUS, RINGS, SECTORS, scan_context, sc_distance_matrix

__all__ = ["KIND", "STEP", "LATENT_WEIGHT", "PLACE_CANDIDATES", "place_code", "place_heights", "pack_place",
           "place_header", "unpack_place", "place_similarity", "fused_value", "fused_score", "place_score",
           "header_place", "place_int8", "ring_sums", "ring_nearest"]

KIND = "scancontext"
STEP = 0.1  # metres per int8 step of the stored heights
LATENT_WEIGHT = 0.1  # w: weight of the latent descriptor cosine in the fused score
FUSED_AB = (22.1041, -13.6592)  # (a, b) of ĉ = σ(a·f + b) for the fused score
PLACE_AB = (23.9898, -13.5890)  # (a₀, b₀) for place codes alone
PLACE_CANDIDATES = 100  # nearest ring keys a search reranks beside the latent prefilter's candidates
_LEVEL = 19


def place_code(xyz: np.ndarray, azimuth: np.ndarray | None = None) -> np.ndarray:
    """RINGS×SECTORS int8 place code of an N×3 cloud (sensor frame): round(height / STEP), clipped
    to ±127. ``azimuth``: atan2(y, x) of every point when the caller has it."""
    d = scan_context(xyz, RINGS, SECTORS, MAX_RADIUS, LIDAR_HEIGHT, azimuth)
    return np.clip(np.rint(d / STEP), -127, 127).astype(np.int8)


def place_heights(xyz: np.ndarray) -> np.ndarray:
    """The place code of a cloud as the heights (m) a reader gets back: float32 RINGS×SECTORS."""
    return place_code(xyz).astype(np.float32) * np.float32(STEP)


def pack_place(code: np.ndarray) -> dict:
    """The header's ``place`` map of an int8 place code."""
    import zstandard

    code = np.ascontiguousarray(code, dtype=np.int8)
    return {"kind": KIND, "shape": [int(code.shape[0]), int(code.shape[1])], "max_radius": MAX_RADIUS,
            "height_offset": LIDAR_HEIGHT, "step": STEP, "encoding": "zstd",
            "data": zstandard.ZstdCompressor(level=_LEVEL).compress(code.tobytes())}


def place_header(xyz: np.ndarray, azimuth: np.ndarray | None = None) -> dict:
    """Header key ``place`` for a cloud (``azimuth`` as :func:`place_code`)."""
    return {"place": pack_place(place_code(xyz, azimuth))}


def unpack_place(m) -> np.ndarray:
    """RINGS×SECTORS float32 heights (m) of a header ``place`` map; :class:`CodecError` if malformed
    or of a kind or grid this reader does not compare."""
    import zstandard

    if not isinstance(m, dict):
        raise CodecError("place code: not a map")
    if m.get("kind") != KIND or m.get("encoding") != "zstd":
        raise CodecError(f"place code: unknown kind {m.get('kind')!r} / encoding {m.get('encoding')!r}")
    shape = m.get("shape")
    if shape != [RINGS, SECTORS] or m.get("max_radius") != MAX_RADIUS or m.get("height_offset") != LIDAR_HEIGHT:
        raise CodecError("place code: a grid other than 20 rings x 60 sectors over 80 m")
    step = m.get("step")
    if not isinstance(step, (int, float)) or not 0 < float(step) < 1e3:
        raise CodecError("place code: bad step")
    data = m.get("data")
    if not isinstance(data, bytes):
        raise CodecError("place code: no data")
    try:
        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=RINGS * SECTORS)
    except zstandard.ZstdError as exc:
        raise CodecError(f"place code: {exc}") from None
    if len(raw) != RINGS * SECTORS:
        raise CodecError("place code: wrong length")
    return (np.frombuffer(raw, np.int8).reshape(RINGS, SECTORS) * np.float32(step)).astype(np.float32)


def place_similarity(query: np.ndarray, places: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(1 − Scan Context distance, best sector shift) of one R×S query against n×R×S places."""
    if not len(places):
        return np.zeros(0, np.float64), np.zeros(0, np.int64)
    d, s = sc_distance_matrix(query, places)
    return 1.0 - d[0].astype(np.float64), s[0]


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.asarray(x, dtype=np.float64)))


def fused_value(sim: np.ndarray, cos: np.ndarray, weight: float = LATENT_WEIGHT) -> np.ndarray:
    """f = sim + w·cos: place similarity plus the weighted latent descriptor cosine."""
    return np.asarray(sim, np.float64) + weight * np.asarray(cos, np.float64)


def fused_score(sim: np.ndarray, cos: np.ndarray) -> np.ndarray:
    """ĉ = σ(a·f + b) of the fused score f (:func:`fused_value`)."""
    a, b = FUSED_AB
    return _sigmoid(a * fused_value(sim, cos) + b)


def place_score(sim: np.ndarray) -> np.ndarray:
    """ĉ of a place similarity alone."""
    a, b = PLACE_AB
    return _sigmoid(a * np.asarray(sim, np.float64) + b)


def header_place(h: dict) -> np.ndarray | None:
    """The place code of a frame header (float32 heights), or None (absent, or a kind this reader does not compare)."""
    if "place" not in h:
        return None
    try:
        return unpack_place(h["place"])
    except RecError:
        return None


def place_int8(h: np.ndarray) -> np.ndarray:
    """Place-code heights (m) as the int8 steps a frame stores."""
    return np.clip(np.rint(np.asarray(h, np.float32) / np.float32(STEP)), -127, 127).astype(np.int8)


def ring_sums(codes: np.ndarray) -> np.ndarray:
    """(…, R) int16 sums over the sectors of int8 place codes: the ring keys (Scan Context's
    rotation-invariant prefilter) times S/STEP, held exactly in 2 bytes a ring."""
    return np.asarray(codes, np.int8).sum(axis=-1, dtype=np.int16)


def ring_nearest(sums: np.ndarray, place: np.ndarray, k: int) -> np.ndarray:
    """Positions of the ``k`` rows of ``sums`` whose ring keys point nearest those of ``place``
    (heights): by the cosine of the ring keys, so a sensor that sees less or lower structure
    (another field of view or density) still finds its places."""
    from .scancontext import ring_key

    rk = sums.astype(np.float32)
    rk /= np.maximum(np.linalg.norm(rk, axis=1, keepdims=True), np.float32(1e-6))
    q = ring_key(place)
    q = q / max(float(np.linalg.norm(q)), 1e-6)
    d = -(rk @ q.astype(np.float32))
    return np.argpartition(d, k - 1)[:k] if k < len(d) else np.arange(len(d))

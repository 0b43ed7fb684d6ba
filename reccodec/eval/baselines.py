"""Codecs compared by the benchmark, behind one interface (CompressAI-style registry).

Every :class:`BenchCodec` takes an N×3 cloud to bytes and back. Families:

* ``recnet``   — the learned codec (latent float16 / 8-bit), when registered and importable;
* ``range``    — the error-bounded range codec through :mod:`reccodec.api` (max error e);
* ``points``   — every point within e (Euclidean), geometry only;
* ``voxel``    — open3d voxel-grid downsampling (centroids), float32 + zstd-19; 0.75 m is the
  paper's Table II "Downsampled" setting;
* ``png16``, ``jpegxl``, ``zstd19``, ``coldelta-zstd`` — lossless coders of the *same*
  64×900 range image quantized at a 1 cm step (q = round(r/0.01)+1 as uint16, 0 = empty);
  decoding dequantizes and unprojects at pixel centres, so all four decode to identical points;
* ``draco``    — Google Draco point-cloud coding (DracoPy), quantization bits 8/11/14, level 7;
* ``raw-zstd`` — the input xyz as float32 + zstd-19 (lossless).

Baselines whose optional library (open3d, imagecodecs, DracoPy) is missing are skipped with a
note, never a crash. Image-codec payloads carry no header (shape and step are fixed by the
bench); ``range``/``recnet`` bytes are whole `.rec` frames.
"""

from __future__ import annotations

import fnmatch
import importlib
import sys
from typing import Callable

import numpy as np

from ..projection import project, unproject
from ..codecs.range.quantize import dequantize_range, quantize_range
from ..sensor import Sensor, get_sensor

__all__ = [
    "BenchCodec",
    "bench_codecs",
    "bench_names",
    "register_family",
    "IMAGE_STEP",
    "RANGE_MAX_ERRORS",
    "VOXEL_SIZES",
    "DRACO_BITS",
]

IMAGE_STEP = 0.01  # 1 cm quantization step of the lossless range-image baselines
RANGE_MAX_ERRORS = (0.005, 0.01, 0.05, 0.2)
VOXEL_SIZES = (0.1, 0.3, 0.75, 1.5)
DRACO_BITS = (8, 11, 14)
DRACO_LEVEL = 7
ZSTD_LEVEL = 19
RECNET_BITS = {16: "recnet-f16", 8: "recnet-int8", 4: "recnet-int4"}
RECNET_RATES = (1, 2, 3, 4, 5)  # latent-prior rates (recnet-r<rate>)


class BenchCodec:
    """One codec at one setting: ``encode(points N×3) -> bytes``, ``decode(bytes) -> N×3``."""

    family: str = ""
    name: str = ""
    params: dict = {}

    def encode(self, points: np.ndarray) -> bytes:
        raise NotImplementedError

    def decode(self, data: bytes) -> np.ndarray:
        raise NotImplementedError

    @property
    def setting(self) -> str:
        """Short human-readable form of ``params``."""
        return ", ".join(f"{k}={v}" for k, v in self.params.items()) or "-"

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name} {self.params}>"


# ----------------------------------------------------------------------------- registry
# family -> (static codec names, builder(sensor, names wanted) -> codecs)
_FAMILIES: dict[str, tuple[tuple[str, ...], Callable]] = {}


def register_family(family: str, names: tuple[str, ...]):
    """Register a builder ``fn(sensor, wanted_names, note) -> list[BenchCodec]`` for ``family``."""

    def deco(fn):
        _FAMILIES[family] = (tuple(names), fn)
        return fn

    return deco


def bench_names() -> dict[str, tuple[str, ...]]:
    """Every family and its codec names, whether or not its library is installed."""
    return {f: names for f, (names, _) in _FAMILIES.items()}


def _note_default(msg: str) -> None:
    print(f"reccodec bench: note: {msg}", file=sys.stderr)


def _optional(module: str, family: str, note: Callable[[str], None]):
    """Import an optional library, or report that ``family`` is skipped."""
    try:
        return importlib.import_module(module)
    except Exception as exc:  # ImportError, or a broken install
        note(f"{family}: skipped ({module} not available: {type(exc).__name__})")
        return None


def bench_codecs(
    names=None,
    *,
    sensor: "str | Sensor" = "kitti-hdl64",
    note: Callable[[str], None] | None = None,
) -> list[BenchCodec]:
    """Instantiate the benchmark codecs, in registry order.

    ``names`` is None (everything available) or an iterable of family names, codec names or
    shell patterns (``voxel``, ``range-e0.01``, ``draco-*``). Unknown names raise ValueError.
    Unavailable families are skipped with a note (printed to stderr unless ``note`` is given).
    """
    note = note or _note_default
    sens = get_sensor(sensor)
    wanted_by_family: dict[str, set[str]] = {}
    if names is None:
        wanted_by_family = {f: set(ns) for f, ns in bench_names().items()}
    else:
        pats = [str(n).strip() for n in names if str(n).strip()]
        for pat in pats:
            hit = False
            for fam, ns in bench_names().items():
                if fnmatch.fnmatchcase(fam, pat):
                    wanted_by_family.setdefault(fam, set()).update(ns)
                    hit = True
                sel = {n for n in ns if fnmatch.fnmatchcase(n, pat)}
                if sel:
                    wanted_by_family.setdefault(fam, set()).update(sel)
                    hit = True
            if not hit:
                known = ", ".join(f for f in bench_names())
                raise ValueError(f"unknown bench codec {pat!r} (families: {known}; or a codec name such as voxel-0.75)")
    out: list[BenchCodec] = []
    for fam, (ns, build) in _FAMILIES.items():
        want = wanted_by_family.get(fam)
        if not want:
            continue
        codecs = build(sens, want, note)
        out.extend(c for c in codecs if c.name in want)
    return out


# ----------------------------------------------------------------------------- reccodec codecs
class ApiCodec(BenchCodec):
    """A reccodec codec through :func:`reccodec.api.compress` / :func:`decompress`."""

    def __init__(self, family: str, name: str, codec: str, sensor: Sensor, **options):
        self.family, self.name, self.codec = family, name, codec
        self.sensor = sensor
        self.options = dict(options)
        self.params = dict(options)

    def encode(self, points: np.ndarray) -> bytes:
        from .. import api

        return api.compress(points, codec=self.codec, sensor=self.sensor, **self.options)

    def decode(self, data: bytes) -> np.ndarray:
        from .. import api

        return api.decompress(data).xyz


def _reccodec_available(codec_id: str, family: str, note, **probe) -> bool:
    from ..codecs import codec_ids, get_codec

    if codec_id not in codec_ids():
        note(f"{family}: skipped (codec {codec_id!r} is not registered)")
        return False
    try:
        get_codec(codec_id, **probe)
    except Exception as exc:
        note(f"{family}: skipped (codec {codec_id!r} not usable: {type(exc).__name__}: {exc})")
        return False
    return True


@register_family("recnet", tuple(RECNET_BITS.values()))
def _recnet(sensor, want, note):
    if not _reccodec_available("recnet", "recnet", note, latent_bits=16):
        return []
    return [ApiCodec("recnet", n, "recnet", sensor, latent_bits=b) for b, n in RECNET_BITS.items() if n in want]


@register_family("recnet-prior", tuple(f"recnet-r{r}" for r in RECNET_RATES))
def _recnet_prior(sensor, want, note):
    """The default recnet file: the latent coded with the model's prior at each rate."""
    from ..codecs import codec_class, codec_ids

    if "recnet" not in codec_ids() or "rate" not in codec_class("recnet").options:
        note("recnet-prior: skipped (the recnet codec takes no --rate)")
        return []
    if not _reccodec_available("recnet", "recnet-prior", note, rate=RECNET_RATES[0]):
        return []
    return [ApiCodec("recnet-prior", f"recnet-r{r}", "recnet", sensor, rate=r) for r in RECNET_RATES
            if f"recnet-r{r}" in want]


def recnet_loss_variants() -> dict | None:
    """Optional hook for the paper's Table II: RecNet trained with L_MSE and with L_MSE + L_∂.

    The module defining the registered ``recnet`` codec may expose ``loss_variants()``
    returning ``{"mse": {...codec options...}, "mse_grad": {...}}`` (options passed to
    ``api.compress``). Returns None when the codec or the hook or either variant is missing.
    """
    try:
        from ..codecs import codec_class, codec_ids

        if "recnet" not in codec_ids():
            return None
        mod = sys.modules.get(codec_class("recnet").__module__)
        hook = getattr(mod, "loss_variants", None)
        variants = hook() if callable(hook) else None
    except Exception:
        return None
    if not isinstance(variants, dict) or not {"mse", "mse_grad"} <= set(variants):
        return None
    return {k: dict(variants[k]) for k in ("mse", "mse_grad")}


@register_family("recnet-loss", ("recnet-mse", "recnet-mse-grad"))
def _recnet_loss(sensor, want, note):
    from ..codecs import codec_ids

    if "recnet" not in codec_ids():
        return []  # the recnet family already says why
    v = recnet_loss_variants()
    if v is None:
        return []  # reported in the Table II section
    return [
        ApiCodec("recnet-loss", "recnet-mse", "recnet", sensor, **v["mse"]),
        ApiCodec("recnet-loss", "recnet-mse-grad", "recnet", sensor, **v["mse_grad"]),
    ]


@register_family("range", tuple(f"range-e{e:g}" for e in RANGE_MAX_ERRORS) + ("range-e0.01+latent",))
def _range(sensor, want, note):
    """Geometry only (``latent=False``) to compare like with like; ``+latent`` is the default
    file, which also carries the 6-bit place-recognition descriptor."""
    if not _reccodec_available("range", "range", note):
        return []
    out = [ApiCodec("range", f"range-e{e:g}", "range", sensor, max_error=e, latent=False) for e in RANGE_MAX_ERRORS]
    return out + [ApiCodec("range", "range-e0.01+latent", "range", sensor, max_error=0.01)]


POINTS_MAX_ERRORS = (0.002, 0.005, 0.01, 0.02)


@register_family("points", tuple(f"points-e{e:g}" for e in POINTS_MAX_ERRORS))
def _points(sensor, want, note):
    """Every point within e, geometry only (the bench clouds carry no intensity)."""
    if not _reccodec_available("points", "points", note):
        return []
    return [ApiCodec("points", f"points-e{e:g}", "points", sensor, max_error=e, latent=False) for e in POINTS_MAX_ERRORS]


# ----------------------------------------------------------------------------- voxel grid
class VoxelCodec(BenchCodec):
    """open3d ``voxel_down_sample`` (one centroid per occupied voxel), float32 + zstd.

    Centroids are sorted lexicographically so the bytes do not depend on hash order.
    """

    family = "voxel"

    def __init__(self, voxel: float, o3d, level: int = ZSTD_LEVEL):
        self.voxel, self.o3d, self.level = float(voxel), o3d, int(level)
        self.name = f"voxel-{voxel:g}"
        self.params = {"voxel_m": float(voxel), "zstd_level": self.level}

    def encode(self, points: np.ndarray) -> bytes:
        import zstandard

        o3d = self.o3d
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)[:, :3]))
        c = np.asarray(pc.voxel_down_sample(self.voxel).points, dtype=np.float32)
        c = c[np.lexsort((c[:, 2], c[:, 1], c[:, 0]))]
        return zstandard.ZstdCompressor(level=self.level).compress(np.ascontiguousarray(c).tobytes())

    def decode(self, data: bytes) -> np.ndarray:
        return _float32_xyz(data)


def _float32_xyz(data: bytes) -> np.ndarray:
    import zstandard

    raw = zstandard.ZstdDecompressor().decompress(data)
    return np.frombuffer(raw, dtype=np.float32).reshape(-1, 3).copy()


@register_family("voxel", tuple(f"voxel-{v:g}" for v in VOXEL_SIZES))
def _voxel(sensor, want, note):
    o3d = _optional("open3d", "voxel", note)
    if o3d is None:
        return []
    return [VoxelCodec(v, o3d) for v in VOXEL_SIZES]


# ----------------------------------------------------------------------------- lossless range images
class RangeImageCodec(BenchCodec):
    """Lossless coding of the projected range image quantized at ``IMAGE_STEP`` (uint16 q).

    Quantization is the range codec's (q = round(r/step) + 1, 0 = no return), so every
    decoded range is within step/2 = 5 mm of the projected range.
    """

    def __init__(self, sensor: Sensor):
        self.sensor = sensor
        self.step = IMAGE_STEP
        self.params = {"step_m": self.step, **self.extra_params()}

    def extra_params(self) -> dict:
        return {}

    def quantized(self, points: np.ndarray) -> np.ndarray:
        q = quantize_range(project(points, self.sensor).range, self.step)
        if q.size and q.max() > 0xFFFF:
            raise ValueError(f"a range exceeds {0xFFFE * self.step:g} m, too far for uint16 q at this step")
        return q.astype(np.uint16)

    def encode(self, points: np.ndarray) -> bytes:
        return self.encode_q(self.quantized(points))

    def decode(self, data: bytes) -> np.ndarray:
        q = self.decode_q(data).reshape(self.sensor.shape)
        return unproject(dequantize_range(q, self.step), self.sensor)

    def encode_q(self, q: np.ndarray) -> bytes:
        raise NotImplementedError

    def decode_q(self, data: bytes) -> np.ndarray:
        raise NotImplementedError


class Png16Codec(RangeImageCodec):
    family = name = "png16"

    def __init__(self, sensor, ic):
        self.ic = ic
        super().__init__(sensor)

    def extra_params(self):
        return {"level": 9}

    def encode_q(self, q):
        return bytes(self.ic.png_encode(q, level=9))

    def decode_q(self, data):
        return self.ic.png_decode(data)


class JpegXlCodec(RangeImageCodec):
    family = name = "jpegxl"

    def __init__(self, sensor, ic):
        self.ic = ic
        super().__init__(sensor)

    def extra_params(self):
        return {"lossless": True, "effort": 7}

    def encode_q(self, q):
        return bytes(self.ic.jpegxl_encode(q, lossless=True, effort=7, numthreads=1))

    def decode_q(self, data):
        return self.ic.jpegxl_decode(data, numthreads=1)


class ZstdImageCodec(RangeImageCodec):
    """uint16 q (little-endian, row-major) + zstd; ``delta`` codes q[v,u] − q[v,u−1] (mod 2^16)."""

    def __init__(self, sensor, delta: bool, level: int = ZSTD_LEVEL):
        self.delta, self.level = bool(delta), int(level)
        self.family = self.name = "coldelta-zstd" if delta else "zstd19"
        super().__init__(sensor)

    def extra_params(self):
        return {"zstd_level": self.level, "column_delta": self.delta}

    def encode_q(self, q):
        import zstandard

        a = q.astype("<u2")
        if self.delta:
            a = np.diff(a, axis=1, prepend=np.zeros((a.shape[0], 1), dtype="<u2"))  # wraps mod 2^16
        return zstandard.ZstdCompressor(level=self.level).compress(np.ascontiguousarray(a).tobytes())

    def decode_q(self, data):
        import zstandard

        a = np.frombuffer(zstandard.ZstdDecompressor().decompress(data), dtype="<u2").reshape(self.sensor.shape)
        if self.delta:
            a = np.cumsum(a, axis=1, dtype=np.uint16)
        return a.astype(np.uint16)


@register_family("png16", ("png16",))
def _png(sensor, want, note):
    ic = _optional("imagecodecs", "png16", note)
    if ic is None or not _codec_flag(ic, "PNG", "png16", note):
        return []
    return [Png16Codec(sensor, ic)]


@register_family("jpegxl", ("jpegxl",))
def _jxl(sensor, want, note):
    ic = _optional("imagecodecs", "jpegxl", note)
    if ic is None or not _codec_flag(ic, "JPEGXL", "jpegxl", note):
        return []
    return [JpegXlCodec(sensor, ic)]


def _codec_flag(ic, attr: str, family: str, note) -> bool:
    ok = bool(getattr(getattr(ic, attr, None), "available", False))
    if not ok:
        note(f"{family}: skipped (imagecodecs built without {attr})")
    return ok


@register_family("zstd19", ("zstd19",))
def _zstd_img(sensor, want, note):
    return [ZstdImageCodec(sensor, delta=False)]


@register_family("coldelta-zstd", ("coldelta-zstd",))
def _coldelta(sensor, want, note):
    return [ZstdImageCodec(sensor, delta=True)]


# ----------------------------------------------------------------------------- Draco
class DracoCodec(BenchCodec):
    """Draco point-cloud coding: uniform quantization to ``bits`` over the bounding cube."""

    family = "draco"

    def __init__(self, bits: int, draco, level: int = DRACO_LEVEL):
        self.bits, self.level, self.draco = int(bits), int(level), draco
        self.name = f"draco-q{bits}"
        self.params = {"quantization_bits": self.bits, "compression_level": self.level}

    def encode(self, points):
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32)[:, :3])
        return bytes(self.draco.encode(pts, quantization_bits=self.bits, compression_level=self.level))

    def decode(self, data):
        return np.asarray(self.draco.decode(data).points, dtype=np.float32).reshape(-1, 3)


@register_family("draco", tuple(f"draco-q{b}" for b in DRACO_BITS))
def _draco(sensor, want, note):
    draco = _optional("DracoPy", "draco", note)
    if draco is None:
        return []
    return [DracoCodec(b, draco) for b in DRACO_BITS]


# ----------------------------------------------------------------------------- raw
class RawZstdCodec(BenchCodec):
    """The input xyz as float32 + zstd (lossless up to float32)."""

    family = name = "raw-zstd"

    def __init__(self, level: int = ZSTD_LEVEL):
        self.level = int(level)
        self.params = {"zstd_level": self.level}

    def encode(self, points):
        import zstandard

        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32)[:, :3])
        return zstandard.ZstdCompressor(level=self.level).compress(pts.tobytes())

    def decode(self, data):
        return _float32_xyz(data)


@register_family("raw-zstd", ("raw-zstd",))
def _raw(sensor, want, note):
    return [RawZstdCodec()]

"""Encode stage: the shipped RecNet weights, range image → latent β, and latent → range image.

Weights ship inside the package (``reccodec/weights/``) as float16 arrays in an ``.npz`` named
``<model id>-<sha256 prefix>.npz``; the prefix is checked on load. Compression and
decompression run the encoder and decoder in plain numpy (:class:`NumpyRecNet`: im2col
matmuls, BatchNorm folded into the convolutions), so they need no torch import and give the
same bits on every run. The torch model (:attr:`ShippedModel.net`) is built only for the
similarity tail and for training.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import CodecError
from ...sensor import Sensor
from ...threads import blas_one_thread, torch_threads

__all__ = ["ShippedModel", "WEIGHTS_DIR", "MODEL_PATH_ENV", "available_models", "load_model", "model_for_sensor", "save_weights"]

WEIGHTS_DIR = Path(__file__).resolve().parents[2] / "weights"
_NAME = re.compile(r"^(?P<id>recnet-[a-z0-9-]+?)-(?P<sha>[0-9a-f]{12})\.npz$")
_CACHE: dict[str, "ShippedModel"] = {}
_BY_ID: dict[tuple, "ShippedModel"] = {}  # (model folders, id, sha256) found before


_LOG_RMAX = float(np.log1p(120.0))  # reccodec.learn.model.R_MAX


def _conv(x: np.ndarray, w: np.ndarray, b: np.ndarray, stride) -> np.ndarray:
    """Conv2d without padding, C×H×W → Cout×Ho×Wo, as one im2col matmul.

    The im2col matrix is gathered from the stride phases x[:, a::sh, c::sw] (each copied once,
    contiguous), so every kernel tap copies contiguous rows; the matrix and the matmul are the
    same as a direct strided gather, bit for bit.
    """
    cout, cin, kh, kw = w.shape
    sh, sw = stride
    _, H, W = x.shape
    ho, wo = (H - kh) // sh + 1, (W - kw) // sw + 1
    cols = np.empty((cin, kh, kw, ho, wo), dtype=np.float32)
    phases: dict = {}
    for i in range(kh):
        for j in range(kw):
            key = (i % sh, j % sw)
            p = phases.get(key)
            if p is None:
                p = phases[key] = np.ascontiguousarray(x[:, key[0] :: sh, key[1] :: sw])
            cols[:, i, j] = p[:, i // sh : i // sh + ho, j // sw : j // sw + wo]
    return (w.reshape(cout, -1) @ cols.reshape(cin * kh * kw, ho * wo) + b[:, None]).reshape(cout, ho, wo)


def _conv_t(x: np.ndarray, w: np.ndarray, b: np.ndarray, stride, out_pad) -> np.ndarray:
    """ConvTranspose2d: one matmul, then an overlap-add per kernel tap.

    Taps are summed per output stride phase into a contiguous buffer (in the same tap order
    as a direct strided overlap-add, so the sums are bit-identical), then interleaved.
    """
    cin, cout, kh, kw = w.shape
    _, h, wd = x.shape
    sh, sw = stride
    ho, wo = (h - 1) * sh + kh + out_pad[0], (wd - 1) * sw + kw + out_pad[1]
    cols = (w.reshape(cin, -1).T @ x.reshape(cin, -1)).reshape(cout, kh, kw, h, wd)
    y = np.zeros((cout, ho, wo), dtype=np.float32)
    for a in range(sh):
        for c in range(sw):
            acc = np.zeros((cout, len(range(a, ho, sh)), len(range(c, wo, sw))), dtype=np.float32)
            for i in range(a, kh, sh):
                for j in range(c, kw, sw):
                    acc[:, i // sh : i // sh + h, j // sw : j // sw + wd] += cols[:, i, j]
            y[:, a::sh, c::sw] = acc
    return y + b[:, None, None]


def _prelu(x: np.ndarray, slope: np.ndarray) -> np.ndarray:
    """PReLU in place: x·a where x < 0, x·1 elsewhere (the same bits as np.where(x >= 0, x, x·a))."""
    return np.multiply(x, np.where(x < 0, slope, np.float32(1)), out=x)


class NumpyRecNet:
    """Inference-only RecNet encoder and decoder in float32 numpy.

    Built from the shipped arrays and the layer list recorded at export (kind, stride,
    output padding); BatchNorm is folded into the preceding convolution.
    """

    def __init__(self, arrays: dict, layers: dict):
        self.legs = {leg: self._fold(arrays, leg, layers[leg]) for leg in ("encoder", "decoder")}

    @staticmethod
    def _fold(arrays, leg, specs):
        ops = []
        for spec in specs:
            p = f"{leg}.net.{spec['index']}."
            kind = spec["kind"]
            if kind in ("conv", "conv_t"):
                ops.append([kind, arrays[p + "weight"].astype(np.float32), arrays[p + "bias"].astype(np.float32),
                            tuple(spec["stride"]), tuple(spec.get("output_padding", (0, 0)))])
            elif kind == "bn":
                g = arrays[p + "weight"].astype(np.float64) / np.sqrt(arrays[p + "running_var"].astype(np.float64) + spec["eps"])
                shift = arrays[p + "bias"].astype(np.float64) - arrays[p + "running_mean"].astype(np.float64) * g
                op = ops[-1]
                axis_shape = (-1, 1, 1, 1) if op[0] == "conv" else (1, -1, 1, 1)
                op[1] = (op[1] * g.reshape(axis_shape)).astype(np.float32)
                op[2] = (op[2] * g + shift).astype(np.float32)
            elif kind == "prelu":
                ops.append(["prelu", arrays[p + "weight"].astype(np.float32)[:, None, None]])
        return ops

    def _run(self, leg: str, x: np.ndarray) -> np.ndarray:
        for op in self.legs[leg]:
            if op[0] == "conv":
                x = _conv(x, op[1], op[2], op[3])
            elif op[0] == "conv_t":
                x = _conv_t(x, op[1], op[2], op[3], op[4])
            else:
                x = _prelu(x, op[1])
        return x

    def encode(self, image: np.ndarray) -> np.ndarray:
        r = np.clip(np.asarray(image, dtype=np.float32), 0.0, 120.0)
        x = (np.log1p(r) / np.float32(_LOG_RMAX)).astype(np.float32)[None]
        return self._run("encoder", x)[:, 0, :]

    def decode(self, latent: np.ndarray, valid_logit=None) -> np.ndarray:
        """``valid_logit``: validity threshold, scalar or one per row (default 0)."""
        y = self._run("decoder", np.asarray(latent, dtype=np.float32)[:, None, :])
        r = np.expm1(np.clip(y[0], 0.0, 1.0) * np.float32(_LOG_RMAX))
        t = np.float32(0) if valid_logit is None else np.asarray(valid_logit, np.float32).reshape(-1, 1)
        return np.where(y[1] > t, r, 0.0).astype(np.float32)


def layer_specs(net) -> dict:
    """The layer list :class:`NumpyRecNet` needs, read off a torch RecNet."""
    from torch import nn

    out = {}
    for leg in ("encoder", "decoder"):
        specs = []
        for i, m in enumerate(getattr(net, leg).net):
            if isinstance(m, nn.ConvTranspose2d):
                specs.append({"index": i, "kind": "conv_t", "stride": list(m.stride), "output_padding": list(m.output_padding)})
            elif isinstance(m, nn.Conv2d):
                specs.append({"index": i, "kind": "conv", "stride": list(m.stride)})
            elif isinstance(m, nn.BatchNorm2d):
                specs.append({"index": i, "kind": "bn", "eps": float(m.eps)})
            elif isinstance(m, nn.PReLU):
                specs.append({"index": i, "kind": "prelu"})
            else:
                raise ValueError(f"cannot export layer {type(m).__name__}")
        out[leg] = specs
    return out


@dataclass
class ShippedModel:
    id: str
    sha256: str
    path: Path
    sensor: Sensor
    variant: str
    arrays: dict
    meta: dict
    engine: NumpyRecNet
    _net: object = None
    tail: str | None = "latest"  # similarity tail: the newest shipped tail file for this model, or None (its own)
    _tail_id: str | None = None

    @property
    def latent_shape(self) -> tuple[int, int]:
        """(channels, columns) of this model's latent β."""
        c, w = self.meta["latent_shape"]
        return int(c), int(w)

    @property
    def net(self):
        """The torch RecNet (eval mode), built on first use."""
        if self._net is None:
            import torch

            from ...learn.model import build_model

            net = build_model(self.variant)
            net.load_state_dict({k: torch.from_numpy(v.astype(np.float32) if v.dtype.kind == "f" else v)
                                 for k, v in self.arrays.items()})
            if self.tail is not None:
                found = shipped_tail(self)
                if found is not None:
                    self._tail_id, arrays, meta = found
                    if meta.get("kind") == "descriptor":
                        from ...learn.model import DescriptorHead, DescriptorTail

                        net.tail = DescriptorTail(DescriptorHead(net.latent_shape[0], **meta["head"]))
                    net.tail.load_state_dict({k: torch.from_numpy(v.astype(np.float32) if v.dtype.kind == "f" else v)
                                              for k, v in arrays.items()})
            self._net = net.eval()
        return self._net

    def use_tail(self, tail: str | None) -> None:
        """Pick the similarity tail ("latest" shipped for this model, or None: the model's own)."""
        if tail != self.tail:
            self.tail, self._net, self._tail_id = tail, None, None

    @property
    def tail_id(self) -> str:
        """Id of the similarity tail in use (the model id when it is the model's own)."""
        _ = self.net
        return self._tail_id or self.id

    def matches(self, sensor: Sensor) -> bool:
        s = self.sensor
        return (not sensor.laser_rows and
                (s.fov_up, s.fov_down, s.height, s.width) == (sensor.fov_up, sensor.fov_down, sensor.height, sensor.width))

    def encode(self, image: np.ndarray) -> np.ndarray:
        """H×W range image (metres, 0 = none) → latent C×W' float32 (numpy engine)."""
        with blas_one_thread():
            return self.engine.encode(image)

    def decode(self, latent: np.ndarray, valid_logit=None) -> np.ndarray:
        """Latent C×W' → H×W range image in metres (0 where the validity logit is at most
        ``valid_logit``: 0, or calibrated per-row thresholds)."""
        with blas_one_thread():
            return self.engine.decode(latent, valid_logit)

    def similarity(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Tail score ĉ ∈ [0, 1] for latents a (N×C×W or C×W) against b (broadcast)."""
        import torch

        with torch_threads(1), torch.inference_mode():
            net = self.net
            ta = torch.from_numpy(np.asarray(a, np.float32)).reshape(-1, *net.latent_shape)
            tb = torch.from_numpy(np.asarray(b, np.float32)).reshape(-1, *net.latent_shape)
            if len(ta) != len(tb):
                ta, tb = torch.broadcast_tensors(ta, tb)
            return net.similarity(ta, tb).numpy()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def shipped_files(pattern: re.Pattern, directory: Path | None = None) -> list[tuple[str, str, Path]]:
    """(id, sha256 prefix, path) of every file in ``directory`` (the weights folder) whose name
    matches ``pattern`` (named groups ``id`` and ``sha``), in name order."""
    d = WEIGHTS_DIR if directory is None else Path(directory)
    out = []
    if d.is_dir():
        for p in sorted(d.iterdir()):
            m = pattern.match(p.name)
            if m:
                out.append((m.group("id"), m.group("sha"), p))
    return out


MODEL_PATH_ENV = "RECCODEC_MODEL_PATH"


def model_dirs() -> list[Path]:
    """The weights folder, then the folders in ``$RECCODEC_MODEL_PATH`` (``os.pathsep``-separated):
    models trained elsewhere, found by id like the shipped ones (which come first)."""
    import os

    extra = [Path(d) for d in os.environ.get(MODEL_PATH_ENV, "").split(os.pathsep) if d]
    return [WEIGHTS_DIR] + [d for d in extra if d.resolve() != WEIGHTS_DIR.resolve()]


def available_models() -> list[tuple[str, str, Path]]:
    """(model id, sha256 prefix, path) of every weights file shipped or on the model path."""
    return [m for d in model_dirs() for m in shipped_files(_NAME, d)]


def load_model(model_id: str | None = None, sha256: str | None = None) -> ShippedModel:
    """Load a shipped model by id (and optionally check its full sha256)."""
    dirs = tuple(map(str, model_dirs()))
    if model_id is not None and sha256 is not None:  # a frame's model: no folder listing per frame
        sm = _BY_ID.get((dirs, model_id, sha256))
        if sm is not None and sm.path.is_file():
            return sm
    cands = [c for c in available_models() if model_id is None or c[0] == model_id]
    if not cands:
        have = ", ".join(c[0] for c in available_models()) or "none"
        raise CodecError(f"RecNet model {model_id!r} is not installed (installed: {have})")
    mid, prefix, path = cands[0]
    key = str(path)
    if key in _CACHE:
        sm = _CACHE[key]
    else:
        digest = _sha256(path)
        if not digest.startswith(prefix):
            raise CodecError(f"{path.name}: weights file is corrupt (sha256 {digest[:12]} != {prefix})")
        import json

        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "__meta__"}
            meta = json.loads(str(z["__meta__"]))
        sm = ShippedModel(mid, digest, path, Sensor.from_dict(meta["sensor"]), meta["variant"], arrays, meta,
                          NumpyRecNet(arrays, meta["layers"]))
        _CACHE[key] = sm
    if sha256 is not None and sm.sha256 != sha256:
        raise CodecError(
            f"this file was made with RecNet model {mid} sha256 {sha256[:12]}…, but the installed one is "
            f"{sm.sha256[:12]}…; decode it with the reccodec release that made it"
        )
    if model_id is not None and sha256 is not None:
        _BY_ID[(dirs, model_id, sha256)] = sm
    return sm


_TAIL = re.compile(r"^(?P<id>tail-[a-z0-9-]+?)-(?P<sha>[0-9a-f]{12})\.npz$")


def shipped_tail(model: ShippedModel):
    """(tail id, tail arrays, meta) of the newest retrained similarity tail shipped for ``model``, or None.

    A tail file (``tail-<name>-<sha256 prefix>.npz``, float16) holds only ``tail.*`` weights and
    the model it was trained on (by sha256); the encoder, the latents and every file stay the same.
    Its meta ``kind`` is absent for the paper's tail (:class:`~reccodec.learn.model.Tail`) and
    ``"descriptor"`` for a :class:`~reccodec.learn.model.DescriptorTail` built from meta ``head``.
    """
    import json

    found = None
    for tail_id, sha, p in shipped_files(_TAIL):
        digest = _sha256(p)
        if not digest.startswith(sha):
            raise CodecError(f"{p.name}: tail weights file is corrupt (sha256 {digest[:12]} != {sha})")
        with np.load(p, allow_pickle=False) as z:
            meta = json.loads(str(z["__meta__"]))
            if meta.get("model", {}).get("sha256") == model.sha256:
                found = (tail_id, {k[len("tail."):]: z[k] for k in z.files if k.startswith("tail.")}, meta)
    return found


def save_tail(tail, model: ShippedModel, tail_id: str, meta: dict, out_dir: Path = WEIGHTS_DIR) -> Path:
    """Write a retrained tail as ``<tail id>-<sha256[:12]>.npz`` (float16)."""
    import io
    import json

    if not _TAIL.match(f"{tail_id}-{'0' * 12}.npz"):
        raise ValueError(f"tail id must look like tail-<name>, got {tail_id!r}")
    arrays = {f"tail.{k}": (v.detach().cpu().numpy().astype(np.float16) if v.is_floating_point() else v.cpu().numpy())
              for k, v in tail.state_dict().items()}
    arrays["__meta__"] = np.array(json.dumps(dict(meta, id=tail_id, model={"id": model.id, "sha256": model.sha256}),
                                             sort_keys=True))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    path = Path(out_dir) / f"{tail_id}-{hashlib.sha256(data).hexdigest()[:12]}.npz"
    path.write_bytes(data)
    return path


def model_for_sensor(sensor: Sensor) -> ShippedModel:
    """The shipped model trained for this sensor geometry, or a clear error."""
    for mid, _, _ in available_models():
        sm = load_model(mid)
        if sm.matches(sensor):
            return sm
    raise CodecError(
        f"no trained RecNet model for sensor {sensor.name} ({sensor.height}x{sensor.width}, "
        f"{sensor.fov_up:+g}/{sensor.fov_down:+g} deg); use --codec auto (the default) or --codec range"
    )


def reprojection_model(sensor: Sensor, min_rows: int) -> ShippedModel | None:
    """For a sensor without its own model and with at least ``min_rows`` rows: the shipped model
    with the most rows up to the sensor's (its scans are re-projected into that grid), or None."""
    if sensor.height < min_rows:
        return None
    best = None
    for mid, _, _ in available_models():
        sm = load_model(mid)
        h = sm.sensor.height
        if h <= sensor.height and (best is None or h > best.sensor.height):
            best = sm
    return best


def save_weights(net, model_id: str, sensor: Sensor, meta: dict, out_dir: Path = WEIGHTS_DIR) -> Path:
    """Write float16 weights as ``<id>-<sha256[:12]>.npz`` with the layer list for numpy inference."""
    import io
    import json

    arrays = {k: (v.detach().cpu().numpy().astype(np.float16) if v.is_floating_point() else v.cpu().numpy())
              for k, v in net.state_dict().items()}
    full = dict(meta, variant=net.variant, sensor=sensor.to_dict(), id=model_id, layers=layer_specs(net),
                latent_shape=[int(net.latent_shape[0]), int(net.latent_shape[2])])
    arrays["__meta__"] = np.array(json.dumps(full, sort_keys=True))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{model_id}-{digest[:12]}.npz"
    path.write_bytes(data)
    return path

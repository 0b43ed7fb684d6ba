"""Encode stage: the shipped RecNet weights, range image → latent β, and latent → range image.

Weights ship inside the package (``reccodec/weights/``) as float16 state dicts named
``<model id>-<sha256 prefix>.pt``; the prefix is checked on load. Inference runs in float32
on the CPU with one torch thread, so the same input gives the same latent bits on every run.
"""

from __future__ import annotations

import hashlib
import re
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import CodecError
from .sensor import Sensor

__all__ = ["ShippedModel", "WEIGHTS_DIR", "available_models", "load_model", "model_for_sensor", "save_weights"]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
_NAME = re.compile(r"^(?P<id>recnet-[a-z0-9-]+?)-(?P<sha>[0-9a-f]{12})\.pt$")
_CACHE: dict[str, "ShippedModel"] = {}


@dataclass
class ShippedModel:
    id: str
    sha256: str
    path: Path
    sensor: Sensor
    variant: str
    net: object  # reccodec.model.RecNet in eval mode
    meta: dict

    def matches(self, sensor: Sensor) -> bool:
        s = self.sensor
        return (s.fov_up, s.fov_down, s.height, s.width) == (sensor.fov_up, sensor.fov_down, sensor.height, sensor.width)

    def encode(self, image: np.ndarray) -> np.ndarray:
        """H×W range image (metres, 0 = none) → latent C×W' float32."""
        import torch

        from .model import normalize_range

        with _one_thread(), torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))[None, None]
            z = self.net.encode(normalize_range(x))
        return z[0, :, 0, :].numpy().copy()

    def decode(self, latent: np.ndarray) -> np.ndarray:
        """Latent C×W' → H×W range image in metres (0 where the validity logit is negative)."""
        import torch

        from .model import denormalize_range

        with _one_thread(), torch.inference_mode():
            z = torch.from_numpy(np.ascontiguousarray(latent, dtype=np.float32))[None, :, None, :]
            pred, logit = self.net.decode(z)
            r = torch.where(logit > 0, denormalize_range(pred), torch.zeros_like(pred))
        return r[0].numpy().astype(np.float32)

    def similarity(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Tail score ĉ ∈ [0, 1] for latents a (N×C×W or C×W) against b (broadcast)."""
        import torch

        with _one_thread(), torch.inference_mode():
            ta = torch.from_numpy(np.asarray(a, np.float32)).reshape(-1, *self.net.latent_shape)
            tb = torch.from_numpy(np.asarray(b, np.float32)).reshape(-1, *self.net.latent_shape)
            if len(ta) != len(tb):
                ta, tb = torch.broadcast_tensors(ta, tb)
            return self.net.similarity(ta, tb).numpy()


@contextmanager
def _one_thread():
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def available_models() -> list[tuple[str, str, Path]]:
    """(model id, sha256 prefix, path) of every weights file shipped."""
    out = []
    if WEIGHTS_DIR.is_dir():
        for p in sorted(WEIGHTS_DIR.iterdir()):
            m = _NAME.match(p.name)
            if m:
                out.append((m.group("id"), m.group("sha"), p))
    return out


def load_model(model_id: str | None = None, sha256: str | None = None) -> ShippedModel:
    """Load a shipped model by id (and optionally check its full sha256)."""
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
        import torch

        from .model import build_model

        blob = torch.load(path, map_location="cpu", weights_only=True)
        meta = blob["meta"]
        net = build_model(meta["variant"])
        net.load_state_dict({k: v.float() for k, v in blob["state_dict"].items()})
        net.eval()
        sm = ShippedModel(mid, digest, path, Sensor.from_dict(meta["sensor"]), meta["variant"], net, meta)
        _CACHE[key] = sm
    if sha256 is not None and sm.sha256 != sha256:
        raise CodecError(
            f"this file was made with RecNet model {mid} sha256 {sha256[:12]}…, but the installed one is "
            f"{sm.sha256[:12]}…; decode it with the reccodec release that made it"
        )
    return sm


def model_for_sensor(sensor: Sensor) -> ShippedModel:
    """The shipped model trained for this sensor geometry, or a clear error."""
    for mid, _, _ in available_models():
        sm = load_model(mid)
        if sm.matches(sensor):
            return sm
    raise CodecError(
        f"no trained RecNet model for sensor {sensor.name} ({sensor.height}x{sensor.width}, "
        f"{sensor.fov_up:+g}/{sensor.fov_down:+g} deg); use --codec range"
    )


def save_weights(net, model_id: str, sensor: Sensor, meta: dict, out_dir: Path = WEIGHTS_DIR) -> Path:
    """Write float16 weights as ``<id>-<sha256[:12]>.pt`` (deterministic bytes)."""
    import io

    import torch

    sd = {k: (v.half() if v.is_floating_point() else v) for k, v in net.state_dict().items()}
    blob = {"meta": dict(meta, variant=net.variant, sensor=sensor.to_dict(), id=model_id), "state_dict": sd}
    buf = io.BytesIO()
    torch.save(blob, buf)
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{model_id}-{digest[:12]}.pt"
    path.write_bytes(data)
    return path

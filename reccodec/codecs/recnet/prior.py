"""Factorized entropy model ("prior") for RecNet latents, coded with constriction's ANS.

In the spirit of CompressAI's factorized prior (Ballé et al. 2018): every latent channel c has
its own discrete distribution, fitted on training latents. The latent β (C×W) is quantized
with a per-channel step Δ_c = σ_c · 2^(2 − rate), σ_c the channel's training standard
deviation, q = round(β/Δ); decoding gives β̂ = q·Δ. Because β is smooth across columns,
column 0 is coded with the channel's pmf of q and every later column with the channel's pmf
of the column difference q[:, w] − q[:, w − 1]. Values outside a table's alphabet are coded
as an escape symbol followed by the value under a uniform model.

A prior ships in ``reccodec/weights/`` as ``<prior id>-<sha256 prefix>.npz`` next to the
RecNet model it belongs to: per rate the integer pmf tables (smoothed counts), the steps, and
the calibrated validity threshold of the decoder (``valid_logit``). Frames record the prior's
id and full sha256, the rate and the threshold; tables are integers, so the probabilities
and the coded bits are the same on every machine.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import CodecError

__all__ = ["LatentPrior", "RATES", "available_priors", "load_prior", "prior_for_model", "fit_prior", "save_prior"]

RATES = (1, 2, 3, 4, 5)  # step = σ·2^(2 − rate): 2σ, σ, σ/2, σ/4, σ/8
QMAX = 1 << 14  # |q| is clipped here (a latent never comes near it: |β| < 10σ)
_NAME = re.compile(r"^(?P<id>prior-[a-z0-9-]+?)-(?P<sha>[0-9a-f]{12})\.npz$")
_CACHE: dict[str, "LatentPrior"] = {}


def rate_step(sigma: np.ndarray, rate: int) -> np.ndarray:
    """Per-channel quantization step Δ_c = σ_c · 2^(2 − rate), float32."""
    if int(rate) not in RATES:
        raise CodecError(f"--rate must be one of {', '.join(map(str, RATES))}, got {rate}")
    return (np.asarray(sigma, np.float32) * np.float32(2.0 ** (2 - int(rate)))).astype(np.float32)


@dataclass
class _Tables:
    step: np.ndarray  # C float32
    col0: np.ndarray  # C×(2·A0 + 2) counts; last bin = escape
    delta: np.ndarray  # C×(2·Ad + 2)
    _models: list | None = field(default=None, repr=False)

    def models(self):
        """Per-channel constriction Categorical models (col0, delta), built once."""
        if self._models is None:
            import constriction

            cat = constriction.stream.model.Categorical
            p0 = self.col0.astype(np.float64)
            pd = self.delta.astype(np.float64)
            self._models = [(cat(p0[c] / p0[c].sum(), perfect=False), cat(pd[c] / pd[c].sum(), perfect=False))
                            for c in range(len(self.step))]
        return self._models


def _to_symbols(v: np.ndarray, a: int) -> tuple[np.ndarray, np.ndarray]:
    """Values → table indices (escape = 2a + 1) and the escaped values."""
    esc = np.abs(v) > a
    sym = np.where(esc, 2 * a + 1, v + a).astype(np.int32)
    return sym, v[esc]


@dataclass
class LatentPrior:
    id: str
    sha256: str
    path: Path | None
    meta: dict
    tables: dict[int, _Tables]

    @property
    def model_id(self) -> str:
        return self.meta["model"]["id"]

    @property
    def model_sha256(self) -> str:
        return self.meta["model"]["sha256"]

    @property
    def valid_logit(self) -> np.ndarray:
        """Calibrated validity thresholds, one per image row (H float32; 0 = uncalibrated):
        pixel (v, u) is a return where the decoder's validity logit exceeds t_v."""
        return np.asarray(self.meta.get("valid_logit", 0.0), np.float32)

    def _t(self, rate: int) -> _Tables:
        try:
            return self.tables[int(rate)]
        except (KeyError, TypeError, ValueError):
            raise CodecError(f"prior {self.id} has no tables for rate {rate!r}") from None

    def quantize(self, latent: np.ndarray, rate: int) -> np.ndarray:
        """β → integer q = round(β/Δ), C×W int32 (clipped to ±QMAX)."""
        t = self._t(rate)
        z = np.asarray(latent, np.float32)
        return np.clip(np.rint(z / t.step[:, None]), -QMAX, QMAX).astype(np.int32)

    def dequantize(self, q: np.ndarray, rate: int) -> np.ndarray:
        return (np.asarray(q, np.float32) * self._t(rate).step[:, None]).astype(np.float32)

    def encode(self, latent: np.ndarray, rate: int) -> bytes:
        """Quantize and entropy-code a C×W latent; the payload is the ANS words (little-endian u32)."""
        import constriction

        t = self._t(rate)
        q = self.quantize(latent, rate)
        if q.shape[0] != len(t.step) or q.shape[1] < 1:
            raise CodecError("latent shape does not match the prior")
        a0, ad = (t.col0.shape[1] - 2) // 2, (t.delta.shape[1] - 2) // 2
        s0, e0 = _to_symbols(q[:, 0], a0)
        d = np.diff(q, axis=1)
        sd, ed = _to_symbols(d, ad)
        escapes = np.concatenate([e0, ed.ravel()]).astype(np.int64)  # decode order: col0 then deltas row-major
        enc = constriction.stream.stack.AnsCoder()
        if len(escapes):
            n = np.full(len(escapes), 4 * QMAX + 1, np.int32)
            enc.encode_reverse((escapes + 2 * QMAX).astype(np.int32), constriction.stream.model.Uniform(), n)
        models = t.models()
        for c in range(len(t.step) - 1, -1, -1):  # a stack: push in reverse decode order
            if sd.shape[1]:
                enc.encode_reverse(sd[c], models[c][1])
            enc.encode_reverse(s0[c : c + 1], models[c][0])
        return enc.get_compressed().astype("<u4").tobytes()

    def decode(self, data: bytes, rate: int, shape) -> np.ndarray:
        """Inverse of :meth:`encode`: C×W float32 β̂."""
        try:
            return self._decode(data, rate, shape)
        except CodecError:
            raise
        except Exception as exc:  # constriction or numpy choking on garbage
            raise CodecError(f"corrupt latent payload ({type(exc).__name__})") from None

    def _decode(self, data, rate, shape) -> np.ndarray:
        import constriction

        t = self._t(rate)
        C, W = (int(v) for v in shape)
        if C != len(t.step) or not 0 < W <= 4096:
            raise CodecError("corrupt latent parameters (shape does not match the prior)")
        if len(data) % 4 or not data:
            raise CodecError("corrupt latent payload (length)")
        dec = constriction.stream.stack.AnsCoder(np.frombuffer(data, dtype="<u4").astype(np.uint32))
        a0, ad = (t.col0.shape[1] - 2) // 2, (t.delta.shape[1] - 2) // 2
        s0 = np.zeros(C, np.int64)
        sd = np.zeros((C, W - 1), np.int64)
        models = t.models()
        for c in range(C):
            s0[c] = dec.decode(models[c][0], 1)[0]
            if W > 1:
                sd[c] = dec.decode(models[c][1], W - 1)
        esc0, escd = s0 == 2 * a0 + 1, sd == 2 * ad + 1
        n = int(esc0.sum() + escd.sum())
        raw = dec.decode(constriction.stream.model.Uniform(), np.full(n, 4 * QMAX + 1, np.int32)).astype(np.int64) \
            if n else np.zeros(0, np.int64)
        if not dec.is_empty():
            raise CodecError("corrupt latent payload (trailing data)")
        v0 = s0 - a0
        v0[esc0] = raw[: int(esc0.sum())] - 2 * QMAX
        vd = sd - ad
        vd[escd] = raw[int(esc0.sum()) :] - 2 * QMAX
        q = np.concatenate([v0[:, None], vd], axis=1).cumsum(axis=1)
        if np.abs(q).max(initial=0) > QMAX:
            raise CodecError("corrupt latent payload (value out of range)")
        return self.dequantize(q, rate)

    def bits(self, latent: np.ndarray, rate: int) -> float:
        """Ideal code length in bits (the entropy-model estimate, no coder overhead)."""
        t = self._t(rate)
        q = self.quantize(latent, rate)
        a0, ad = (t.col0.shape[1] - 2) // 2, (t.delta.shape[1] - 2) // 2
        s0, e0 = _to_symbols(q[:, 0], a0)
        sd, ed = _to_symbols(np.diff(q, axis=1), ad)
        p0 = t.col0 / t.col0.sum(axis=1, keepdims=True)
        pd = t.delta / t.delta.sum(axis=1, keepdims=True)
        c = np.arange(len(t.step))
        b = -np.log2(p0[c, s0]).sum() - np.log2(pd[c[:, None], sd]).sum()
        return float(b + (len(e0) + ed.size) * np.log2(4 * QMAX + 1))


# --------------------------------------------------------------------------- shipping
def _weights_dir() -> Path:
    from .engine import WEIGHTS_DIR

    return WEIGHTS_DIR


def available_priors(directory: Path | None = None) -> list[tuple[str, str, Path]]:
    """(prior id, sha256 prefix, path) of every prior shipped."""
    from .engine import shipped_files

    return shipped_files(_NAME, directory if directory is not None else _weights_dir())


def _from_bytes(data: bytes, pid: str, digest: str, path: Path | None) -> LatentPrior:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        meta = json.loads(str(z["__meta__"]))
        sigma = z["sigma"].astype(np.float32)
        tables = {}
        for r in meta["rates"]:
            tables[int(r)] = _Tables(rate_step(sigma, int(r)), z[f"col0_r{r}"].astype(np.int64),
                                     z[f"delta_r{r}"].astype(np.int64))
    return LatentPrior(pid, digest, path, meta, tables)


def load_prior(prior_id: str, sha256: str | None = None) -> LatentPrior:
    """Load a shipped prior by id (and check its full sha256 when given)."""
    cands = [c for c in available_priors() if c[0] == prior_id]
    if not cands:
        raise CodecError(f"latent prior {prior_id!r} is not installed; decode this file with the reccodec release that made it")
    pid, prefix, path = cands[0]
    key = str(path)
    if key not in _CACHE:
        data = path.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        if not digest.startswith(prefix):
            raise CodecError(f"{path.name}: prior file is corrupt (sha256 {digest[:12]} != {prefix})")
        _CACHE[key] = _from_bytes(data, pid, digest, path)
    pr = _CACHE[key]
    if sha256 is not None and pr.sha256 != sha256:
        raise CodecError(f"this file was made with latent prior {pid} sha256 {sha256[:12]}…, but the installed one is "
                         f"{pr.sha256[:12]}…; decode it with the reccodec release that made it")
    return pr


def prior_for_model(model) -> LatentPrior | None:
    """The newest shipped prior fitted for this RecNet model (by sha256), or None."""
    found = None
    for pid, _, _ in available_priors():
        pr = load_prior(pid)
        if pr.model_sha256 == model.sha256:
            found = pr
    return found


def _smoothed_counts(values: np.ndarray, a: int) -> np.ndarray:
    """C×(2a + 2) integer table from C×N training values: 64·count + 1 (escape gets the tail mass)."""
    C = values.shape[0]
    out = np.zeros((C, 2 * a + 2), np.int64)
    for c in range(C):
        sym, _ = _to_symbols(values[c], a)
        out[c] = np.bincount(sym, minlength=2 * a + 2)
    return 64 * out + 1


def fit_prior(latents: np.ndarray, model, rates=RATES, coverage: float = 0.9999, max_alphabet: int = 127,
              meta: dict | None = None) -> dict:
    """Fit σ and the per-rate tables on N×C×W training latents; returns the arrays to save.

    Each table's alphabet covers ``coverage`` of the training values (at most ±max_alphabet);
    the rest are escapes.
    """
    z = np.asarray(latents, np.float32)
    sigma = z.std(axis=(0, 2)).astype(np.float32)
    sigma = np.where(sigma > 1e-6, sigma, np.float32(1.0)).astype(np.float32)
    arrays = {"sigma": sigma}
    for r in rates:
        step = rate_step(sigma, r)
        q = np.clip(np.rint(z / step[None, :, None]), -QMAX, QMAX).astype(np.int64)
        v0 = q[:, :, 0].T  # C×N
        vd = np.diff(q, axis=2).transpose(1, 0, 2).reshape(z.shape[1], -1)
        a0 = int(min(max_alphabet, max(1, np.quantile(np.abs(v0), coverage))))
        ad = int(min(max_alphabet, max(1, np.quantile(np.abs(vd), coverage))))
        arrays[f"col0_r{r}"] = _smoothed_counts(v0, a0).astype(np.uint32)
        arrays[f"delta_r{r}"] = _smoothed_counts(vd, ad).astype(np.uint32)
    arrays["__meta__"] = dict(meta or {}, rates=[int(r) for r in rates], model={"id": model.id, "sha256": model.sha256},
                              latent_shape=list(z.shape[1:]), n_train=int(len(z)))
    return arrays


def save_prior(arrays: dict, prior_id: str, out_dir: Path | None = None) -> Path:
    """Write ``<prior id>-<sha256[:12]>.npz`` (compressed, deterministic bytes)."""
    if not _NAME.match(f"{prior_id}-{'0' * 12}.npz"):
        raise ValueError(f"prior id must look like prior-<name>, got {prior_id!r}")
    arr = dict(arrays)
    arr["__meta__"] = np.array(json.dumps(arr["__meta__"], sort_keys=True))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arr)
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()
    d = Path(out_dir) if out_dir is not None else _weights_dir()
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{prior_id}-{digest[:12]}.npz"
    path.write_bytes(data)
    return path


# --------------------------------------------------------------------------- frame parameters
def pack_prior_latent(latent: np.ndarray, prior: LatentPrior, rate: int) -> tuple[dict, bytes]:
    """(codec_params, payload) of a latent coded with ``prior`` at ``rate``."""
    z = np.asarray(latent, np.float32)
    params = {"coding": "prior", "prior": {"id": prior.id, "sha256": prior.sha256}, "rate": int(rate),
              "shape": [int(v) for v in z.shape]}
    return params, prior.encode(z, rate)


def params_prior(params: dict) -> LatentPrior:
    """The installed prior a frame's ``codec_params`` name, or a clear error."""
    p = params.get("prior")
    if not isinstance(p, dict) or not isinstance(p.get("id"), str) or not isinstance(p.get("sha256"), str):
        raise CodecError("corrupt latent parameters (prior without an id and sha256)")
    return load_prior(p["id"], p["sha256"])


def unpack_prior_latent(params: dict, data: bytes) -> np.ndarray:
    """Inverse of :func:`pack_prior_latent`: C×W float32."""
    pr = params_prior(params)
    rate, shape = params.get("rate"), params.get("shape")
    if not isinstance(rate, int) or isinstance(rate, bool) or rate not in pr.tables:
        raise CodecError("corrupt latent parameters (rate)")
    if not isinstance(shape, list) or len(shape) != 2 or not all(isinstance(v, int) for v in shape):
        raise CodecError("corrupt latent parameters (shape)")
    z = pr.decode(bytes(data), rate, shape)
    if not np.isfinite(z).all():
        raise CodecError("corrupt latent (non-finite values)")
    return z

"""RecNet losses (eqs. 2–5 of the paper).

    L_rec = MSE(I, Î) + mean|∂u I − ∂u Î| + mean|∂v I − ∂v Î|
    L_pr  = (C − ĉ)²,  C = exp(−d(p1, p2)/m)
    L     = L_rec + α·L_pr

The paper prints exp(−d/m)^−1; exp(−d/m) is the reading that lies in [0, 1] like ĉ.
``masked_reconstruction_loss`` is the variant used for training: no-return pixels are
excluded from the range terms (a validity channel learns them with BCE), so the gradient
term is not dominated by the jumps to empty pixels at object edges.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .model import denormalize_range

__all__ = ["reconstruction_loss", "masked_reconstruction_loss", "similarity_target", "place_loss", "total_loss"]


METRIC_CLIP = 2.0  # metres


def _metres(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """|range(pred) − range(target)| in metres, for log ranges normalised as in the model."""
    return (denormalize_range(pred) - denormalize_range(target)).abs()


def _du(x: torch.Tensor) -> torch.Tensor:
    return x[..., :, 1:] - x[..., :, :-1]


def _dv(x: torch.Tensor) -> torch.Tensor:
    return x[..., 1:, :] - x[..., :-1, :]


def reconstruction_loss(target: torch.Tensor, pred: torch.Tensor, grad_weight: float = 1.0) -> torch.Tensor:
    """The paper's L_rec on images (any leading dims): MSE plus u and v gradient L1 terms."""
    mse = F.mse_loss(pred, target)
    if grad_weight == 0:
        return mse
    gu = (_du(target) - _du(pred)).abs().mean()
    gv = (_dv(target) - _dv(pred)).abs().mean()
    return mse + grad_weight * (gu + gv)


def masked_reconstruction_loss(
    target: torch.Tensor,
    mask: torch.Tensor,
    pred: torch.Tensor,
    logit: torch.Tensor,
    mse_weight: float = 10.0,
    grad_weight: float = 1.0,
    valid_weight: float = 0.1,
    range_loss: str = "mse",
) -> torch.Tensor:
    """L_rec restricted to valid pixels, plus BCE on the validity logit.

    ``mask`` is 1 where the target has a return. Gradient terms use neighbour pairs that are
    both valid. ``range_loss`` "l1" replaces the squared range error by ``mse_weight``/10 times
    the absolute one: a median rather than a mean where a pixel is ambiguous (object edges), so
    the decoder picks one of the surfaces instead of a range between them. "metric" adds to the
    squared (log-range) error ``mse_weight``/1000 times the error in metres, clipped at
    ``METRIC_CLIP``: the log scale tolerates far errors that a fixed-distance measure such as
    Corr@0.5 m counts, and the clip leaves hopeless pixels (edges) to the other terms.
    """
    m = mask.to(pred.dtype)
    n = m.sum().clamp_min(1.0)
    if range_loss == "l1":
        loss = 0.1 * mse_weight * ((pred - target).abs() * m).sum() / n
    elif range_loss in ("mse", "metric"):
        loss = mse_weight * ((pred - target) ** 2 * m).sum() / n
        if range_loss == "metric":
            loss = loss + 1e-3 * mse_weight * (_metres(pred, target).clamp_max(METRIC_CLIP) * m).sum() / n
    else:
        raise ValueError(f"unknown range loss {range_loss!r}")
    if grad_weight:
        mu = _du(m).eq(0) & m[..., :, 1:].bool()
        mv = _dv(m).eq(0) & m[..., 1:, :].bool()
        gu = ((_du(target) - _du(pred)).abs() * mu).sum() / mu.sum().clamp_min(1)
        gv = ((_dv(target) - _dv(pred)).abs() * mv).sum() / mv.sum().clamp_min(1)
        loss = loss + grad_weight * (gu + gv)
    if valid_weight:
        loss = loss + valid_weight * F.binary_cross_entropy_with_logits(logit, m)
    return loss


def similarity_target(distance: torch.Tensor, m: float = 10.0) -> torch.Tensor:
    """C = exp(−d/m): 1 at the same place, e^−1 ≈ 0.37 at d = m."""
    return torch.exp(-distance / m)


def place_loss(c_hat: torch.Tensor, distance: torch.Tensor, m: float = 10.0) -> torch.Tensor:
    """L_pr = mean (C − ĉ)²."""
    return ((similarity_target(distance, m) - c_hat) ** 2).mean()


def total_loss(l_rec: torch.Tensor, l_pr: torch.Tensor, alpha: float) -> torch.Tensor:
    return l_rec + alpha * l_pr

import math

import torch

from reccodec.learn.losses import masked_reconstruction_loss, place_loss, reconstruction_loss, similarity_target


def test_rec_loss_zero_on_identity():
    x = torch.rand(2, 4, 5)
    assert reconstruction_loss(x, x).item() == 0.0


def test_rec_loss_hand_made():
    t = torch.zeros(1, 2, 3)
    p = torch.zeros(1, 2, 3)
    p[0, 0, 0] = 1.0
    # MSE = 1/6; du: |0 - (p01-p00)| = 1 on 1 of 4 pairs; dv: 1 of 3 pairs
    expect = 1 / 6 + 1 / 4 + 1 / 3
    assert math.isclose(reconstruction_loss(t, p).item(), expect, rel_tol=1e-6)
    assert math.isclose(reconstruction_loss(t, p, grad_weight=0).item(), 1 / 6, rel_tol=1e-6)


def test_constant_offset_has_no_gradient_term():
    t = torch.rand(1, 4, 4)
    loss = reconstruction_loss(t, t + 0.5)
    assert math.isclose(loss.item(), 0.25, rel_tol=1e-5)


def test_masked_loss_ignores_empty_pixels():
    t = torch.tensor([[[0.5, 0.0, 0.5]]])
    m = (t > 0).float()
    logit = torch.tensor([[[20.0, -20.0, 20.0]]])
    p_good = torch.tensor([[[0.5, 0.9, 0.5]]])  # garbage only where there is no return
    assert masked_reconstruction_loss(t, m, p_good, logit).item() < 1e-6
    p_bad = torch.tensor([[[0.6, 0.0, 0.5]]])
    assert masked_reconstruction_loss(t, m, p_bad, logit).item() > 0.01
    wrong_logit = -logit
    assert masked_reconstruction_loss(t, m, p_good, wrong_logit).item() > 1.0


def test_similarity_target_scale():
    d = torch.tensor([0.0, 10.0, 3.0])
    c = similarity_target(d, m=10.0)
    assert torch.allclose(c, torch.tensor([1.0, math.exp(-1), math.exp(-0.3)]))


def test_place_loss_hand_made():
    d = torch.tensor([0.0, 10.0])
    c_hat = torch.tensor([1.0, 0.0])
    expect = (0 + math.exp(-1) ** 2) / 2
    assert math.isclose(place_loss(c_hat, d, m=10.0).item(), expect, rel_tol=1e-6)
    assert place_loss(similarity_target(d, 5.0), d, m=5.0).item() == 0.0


def test_masked_l1_range_term_hand_made():
    t = torch.tensor([[[0.5, 0.0, 0.5, 0.2]]])
    m = t > 0
    p = torch.tensor([[[0.7, 0.9, 0.1, 0.2]]])  # errors 0.2, (empty), 0.4, 0 on the valid pixels
    logit = torch.zeros_like(t)
    l1 = masked_reconstruction_loss(t, m, p, logit, grad_weight=0, valid_weight=0, range_loss="l1")
    assert math.isclose(l1.item(), 0.1 * 10.0 * (0.2 + 0.4 + 0.0) / 3, rel_tol=1e-5)
    mse = masked_reconstruction_loss(t, m, p, logit, grad_weight=0, valid_weight=0)
    assert math.isclose(mse.item(), 10.0 * (0.04 + 0.16) / 3, rel_tol=1e-5)
    try:
        masked_reconstruction_loss(t, m, p, logit, range_loss="huber")
    except ValueError as exc:
        assert "huber" in str(exc)
    else:
        raise AssertionError("an unknown range loss was accepted")


def test_masked_metric_range_term_adds_clipped_metres():
    from reccodec.learn.model import normalize_range

    r_t = torch.tensor([[[10.0, 0.0, 30.0, 5.0]]])
    r_p = torch.tensor([[[10.4, 7.0, 40.0, 5.0]]])  # 0.4 m, (empty), 10 m (clipped to 2), 0 m
    t, p = normalize_range(r_t), normalize_range(r_p)
    m, logit = r_t > 0, torch.zeros_like(r_t)
    base = masked_reconstruction_loss(t, m, p, logit, grad_weight=0, valid_weight=0)
    metric = masked_reconstruction_loss(t, m, p, logit, grad_weight=0, valid_weight=0, range_loss="metric")
    assert math.isclose((metric - base).item(), 1e-3 * 10.0 * (0.4 + 2.0 + 0.0) / 3, rel_tol=1e-3)

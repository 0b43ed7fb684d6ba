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

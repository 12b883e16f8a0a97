"""MEATP: shapes, masks, output ranges, attention and NLL against textbook formulas, decoding consistency."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.export import random_inputs
from models.meatp import (
    MEATP,
    MEATPConfig,
    MultiHeadAttention,
    bivariate_nll,
    cv_step_m,
    reference_attention,
    trajectory_loss,
)


def inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(a) for a in random_inputs(batch, seed=seed))


def with_random_head(model: MEATP) -> MEATP:
    """The head starts at zero (constant velocity); give it weights so every input shows."""
    torch.nn.init.normal_(model.head.weight, std=0.5)
    torch.nn.init.normal_(model.head.bias, std=0.5)
    return model


@pytest.fixture(params=[True, False], ids=["shared-nbr-encoders", "separate-nbr-encoders"])
def model(request) -> MEATP:
    torch.manual_seed(0)
    return with_random_head(MEATP(MEATPConfig(share_nbr_encoders=request.param))).eval()


def test_shapes_and_output_ranges(model: MEATP) -> None:
    t, n, m = inputs(5)
    fut = torch.randn(5, 25, 2) * 10
    with torch.no_grad():
        assert model(t, n, m, fut).shape == (5, 25, 5)
        for h in (1, 7, 25):
            assert model.decode(t, n, m, h).shape == (5, h, 5)
        # extreme inputs still give sigma > 0 and |rho| < 1
        pred = model.decode(t * 1000, n * 1000, m)
    assert torch.isfinite(pred).all()
    assert (pred[..., 2:4] > 0).all()
    assert (pred[..., 4].abs() < 1).all()
    with pytest.raises(ValueError, match="horizon_points"):
        model.decode(t, n, m, 26)


def test_separate_encoders_have_more_weights() -> None:
    shared = sum(p.numel() for p in MEATP(MEATPConfig()).parameters())
    separate = sum(p.numel() for p in MEATP(MEATPConfig(share_nbr_encoders=False)).parameters())
    assert separate > shared


def test_masked_neighbours_do_not_change_the_output(model: MEATP) -> None:
    t, n, m = inputs(6, seed=3)
    m = m.clone()
    m[:, 1] = 0.0
    m[0] = 0.0  # one target with no neighbour at all
    other = n.clone()
    other[:, 1] = torch.randn_like(other[:, 1]) * 50
    other[0] = float("nan")  # even NaN in empty slots must not leak
    fut = torch.randn(6, 25, 2)
    with torch.no_grad():
        assert torch.equal(model.decode(t, n, m), model.decode(t, other, m))
        assert torch.equal(model(t, n, m, fut), model(t, other, m, fut))
        # a present neighbour does matter
        m2 = m.clone()
        m2[1:, 1] = 1.0
        assert not torch.allclose(model.decode(t, n, m2), model.decode(t, other, m2))


def test_attention_equals_the_textbook_per_head_form() -> None:
    torch.manual_seed(1)
    mha = MultiHeadAttention(16, 8)
    x, mem = torch.randn(3, 5, 16), torch.randn(3, 16, 16)
    assert torch.allclose(mha(x, mem), reference_attention(mha, x, mem), atol=1e-5)
    # one query (the decoding steps take the other layout of the heads)
    assert torch.allclose(mha(x[:, :1], mem), reference_attention(mha, x[:, :1], mem), atol=1e-5)
    # one key (a first decoding step's self-attention skips its softmax, exactly 1), one or many queries
    for n_queries in (1, 5):
        q = x[:, :n_queries]
        assert torch.allclose(mha(q, mem[:, :1]), reference_attention(mha, q, mem[:, :1]), atol=1e-6)
    causal = torch.full((5, 5), float("-inf")).triu(1)
    assert torch.allclose(mha(x, x, causal), reference_attention(mha, x, x, causal), atol=1e-5)
    # broadcasting over neighbour slots: queries [B, 1, Lq, D] against memories [B, N, Lk, D]
    mems = torch.randn(3, 4, 16, 16)
    got = mha(x.unsqueeze(1), mems)
    got_one = mha(x[:, None, :1], mems)
    for i in range(4):
        assert torch.allclose(got[:, i], reference_attention(mha, x, mems[:, i]), atol=1e-5)
        assert torch.allclose(got_one[:, i], reference_attention(mha, x[:, :1], mems[:, i]), atol=1e-5)


def brute_force_nll(pred: np.ndarray, z: np.ndarray) -> float:
    """-log N(z; mu, Sigma) with the 2x2 covariance built, inverted and its determinant taken."""
    mux, muy, sx, sy, rho = pred.astype(np.float64)
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    d = z.astype(np.float64) - np.array([mux, muy])
    return float(0.5 * d @ np.linalg.inv(cov) @ d + 0.5 * math.log(np.linalg.det(2 * math.pi * cov)))


def test_nll_matches_the_density_formula() -> None:
    rng = np.random.default_rng(0)
    pred = np.stack([rng.normal(0, 3, 50), rng.normal(0, 3, 50), rng.uniform(0.05, 4, 50),
                     rng.uniform(0.05, 4, 50), rng.uniform(-0.95, 0.95, 50)], -1).astype(np.float32)
    z = rng.normal(0, 3, (50, 2)).astype(np.float32)
    got = bivariate_nll(torch.from_numpy(pred), torch.from_numpy(z)).numpy()
    want = np.array([brute_force_nll(p, zz) for p, zz in zip(pred, z, strict=True)])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    # and the density integrates to ~1 on a grid (the log(2 pi) term is there)
    g = np.linspace(-6, 6, 301, dtype=np.float32)
    xx, yy = np.meshgrid(g, g)
    pts = torch.from_numpy(np.stack([xx.ravel(), yy.ravel()], -1))
    one = torch.tensor([[0.3, -0.2, 0.8, 1.1, 0.6]]).expand(len(pts), 5)
    mass = torch.exp(-bivariate_nll(one, pts)).sum().item() * (g[1] - g[0]) ** 2
    assert abs(mass - 1.0) < 1e-3


def test_loss_weights_and_future_mask() -> None:
    pred = torch.tensor([[[1.0, 0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0, 0.0]]])
    fut = torch.tensor([[[0.0, 0.0], [3.0, 4.0]]])
    loss, parts = trajectory_loss(pred, fut, nll_weight=0.0, l2_weight=1.0)
    assert loss.item() == pytest.approx(3.0) and parts["l2_m"] == pytest.approx(3.0)
    loss, _ = trajectory_loss(pred, fut, nll_weight=0.0, l2_weight=1.0, fut_mask=torch.tensor([[1.0, 0.0]]))
    assert loss.item() == pytest.approx(1.0)


def test_teacher_forcing_equals_autoregressive_decoding_on_its_own_means(model: MEATP) -> None:
    t, n, m = inputs(4, seed=5)
    with torch.no_grad():
        decoded = model.decode(t, n, m)
        forced = model(t, n, m, decoded[..., :2])  # teacher forcing with the decoded means as truth
        assert torch.allclose(forced, decoded, atol=1e-4)
        # decoding fewer points gives the first points of the full decoding
        assert torch.allclose(model.decode(t, n, m, 3), decoded[:, :3], atol=1e-6)


def test_constant_velocity_prior_is_the_least_squares_slope() -> None:
    t_s = np.arange(16)[None, :, None] * 1.0
    hist = torch.from_numpy(np.concatenate([0.1 * t_s, -2.0 * t_s], -1)).float()
    np.testing.assert_allclose(cv_step_m(hist, 5).numpy()[0, 0], [0.1, -2.0], rtol=1e-5)


def test_cv_prior_makes_an_untrained_model_extrapolate() -> None:
    """With the prior, a network whose head outputs nothing predicts constant velocity."""
    model = MEATP(MEATPConfig()).eval()
    torch.nn.init.zeros_(model.head.weight)
    torch.nn.init.zeros_(model.head.bias)
    t, n, m = inputs(3, seed=2)
    with torch.no_grad():
        pred = model.decode(t, n, m)
        step = cv_step_m(t, 5)
    k = torch.arange(1, 26, dtype=torch.float32)[None, :, None]
    assert torch.allclose(pred[..., :2], step * k, atol=1e-4)


def test_packed_neighbours_equal_the_dense_form() -> None:
    torch.manual_seed(4)
    model = with_random_head(MEATP(MEATPConfig()))
    t, n, m = inputs(9, seed=8)
    m[0] = 0.0  # no neighbour at all
    fut = torch.randn(9, 25, 2)
    with torch.no_grad():
        dense = model.decode(t, n, m, packed=False)
        assert torch.allclose(model.decode(t, n, m, packed=True), dense, atol=1e-5)
    a, b = model(t, n, m, fut, packed=True), model(t, n, m, fut, packed=False)
    assert torch.allclose(a, b, atol=1e-5)
    # gradients agree too (the packed form trains the same network)
    ga = torch.autograd.grad(a.sum(), model.nbr_encoders[0].embed.weight)[0]
    gb = torch.autograd.grad(b.sum(), model.nbr_encoders[0].embed.weight)[0]
    assert torch.allclose(ga, gb, atol=1e-4)

"""CS-LSTM: shapes, output ranges, the social grid, masks, decoding prefixes."""

from __future__ import annotations

import pytest
import torch

from models.cslstm import CSLSTM, CSLSTMConfig, social_grid_onehot
from models.export import random_inputs


def inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(a) for a in random_inputs(batch, seed=seed))


@pytest.fixture()
def model() -> CSLSTM:
    torch.manual_seed(0)
    model = CSLSTM(CSLSTMConfig(lane_width_m=3.5)).eval()
    # the output layer starts at zero (constant velocity); give it weights so every input shows
    torch.nn.init.normal_(model.op.weight, std=0.3)
    return model


def test_shapes_and_output_ranges(model: CSLSTM) -> None:
    t, n, m = inputs(4)
    with torch.no_grad():
        pred = model.decode(t, n, m)
        assert pred.shape == (4, 25, 5)
        assert model(t, n, m).shape == (4, 25, 5)
        assert model.decode(t, n, m, 1).shape == (4, 1, 5)
        extreme = model.decode(t * 1e3, n * 1e3, m)
    assert torch.isfinite(extreme).all()
    assert (extreme[..., 2:4] > 0).all() and (extreme[..., 4].abs() < 1).all()
    assert model.cfg.social_features == 80  # 16 channels x 5 cells, as in Deo & Trivedi


def test_grid_cells_from_metres() -> None:
    cfg = CSLSTMConfig(lane_width_m=3.2)
    nbr = torch.zeros(1, 4, 16, 2)
    # (x lateral, y longitudinal) at t0: own lane 10 m ahead; left-adjacent lane 29 m behind;
    # two lanes over (outside the 3 lanes); 31 m ahead (outside the 60 m grid)
    nbr[0, :, -1] = torch.tensor([[0.4, 10.0], [-3.0, -29.0], [6.5, 0.0], [0.0, 31.0]])
    onehot = social_grid_onehot(nbr, torch.ones(1, 4), cfg)
    cell_m = 60.0 / 13
    assert onehot.shape == (1, 4, 39)
    assert onehot[0, 0].argmax().item() == int((10 + 30) // cell_m) * 3 + 1
    assert onehot[0, 1].argmax().item() == int((-29 + 30) // cell_m) * 3 + 0
    assert onehot[0, 2].sum() == 0 and onehot[0, 3].sum() == 0
    assert social_grid_onehot(nbr, torch.zeros(1, 4), cfg).sum() == 0  # absent slots stay out


def test_masked_and_out_of_grid_neighbours_do_not_change_the_output(model: CSLSTM) -> None:
    t, n, m = inputs(5, seed=4)
    m = m.clone()
    m[:, 2] = 0
    other = n.clone()
    other[:, 2] = float("nan")
    with torch.no_grad():
        assert torch.equal(model.decode(t, n, m), model.decode(t, other, m))
        # a neighbour far outside the grid is not in the social tensor
        far = n.clone()
        far[:, 3, :, 1] += 500.0
        far2 = far.clone()
        far2[:, 3, :, 0] += 1.0
        m_far = m.clone()
        m_far[:, 3] = 1
        assert torch.allclose(model.decode(t, far, m_far), model.decode(t, far2, m_far))
        # one inside does matter
        m_in = m.clone()
        m_in[:, 0] = 1
        moved = n.clone()
        moved[:, 0, :, 0] += 0.5
        assert not torch.allclose(model.decode(t, n, m_in), model.decode(t, moved, m_in))


def test_fewer_points_are_the_first_points(model: CSLSTM) -> None:
    t, n, m = inputs(3, seed=6)
    with torch.no_grad():
        assert torch.allclose(model.decode(t, n, m, 4), model.decode(t, n, m)[:, :4], atol=1e-6)


def test_packed_neighbours_equal_the_dense_form(model: CSLSTM) -> None:
    t, n, m = inputs(6, seed=9)
    m[1] = 0.0
    with torch.no_grad():
        dense = model.decode(t, n, m, packed=False)
        assert torch.allclose(model.decode(t, n, m, packed=True), dense, atol=1e-5)


def test_lane_width_has_no_default() -> None:
    # a guessed width (SUMO's 3.2 m on our 3.5 m roads) would put neighbours in the wrong grid lanes
    from models.train import build_model

    with pytest.raises(TypeError):
        CSLSTMConfig()  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="lane width"):
        build_model("cslstm")
    assert build_model("cslstm", lane_width_m=3.0).cfg.lane_width_m == 3.0

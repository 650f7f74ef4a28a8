import math

import torch

from server.training.loss import PoseLoss


def test_loss_matches_the_formula_with_initial_weights():
    loss = PoseLoss(s_t=0.5, s_r=-2.0)
    t, t_true = torch.tensor([[1.0, 2.0, 2.0]]), torch.zeros(1, 3)
    q, q_true = torch.tensor([[1.0, 0.0, 0.0, 0.0]]), torch.tensor([[0.0, 0.0, 0.0, 2.0]])
    value, _ = loss(t, q, t_true, q_true)
    expected = 3.0 * math.exp(-0.5) + 0.5 + math.sqrt(2.0) * math.exp(2.0) - 2.0  # q* normalised to (0,0,0,1)
    assert math.isclose(value.item(), expected, rel_tol=1e-6)


def test_position_error_is_measured_in_the_heads_normalised_units():
    loss = PoseLoss(s_t=0.0, s_r=0.0)
    t, t_true = torch.tensor([[10.0, 0.0, 0.0]]), torch.zeros(1, 3)
    q = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    value, _ = loss(t, q, t_true, q, position_scale=torch.tensor([[10.0]]))
    assert math.isclose(value.item(), 1.0, rel_tol=1e-6)


def test_loss_weights_are_learnable():
    loss = PoseLoss()
    t = torch.zeros(4, 3, requires_grad=True)
    value, _ = loss(t, torch.ones(4, 4), torch.ones(4, 3), torch.ones(4, 4))
    value.backward()
    assert loss.s_t.grad is not None and loss.s_r.grad is not None

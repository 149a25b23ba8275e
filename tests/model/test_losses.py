"""Planning loss with winner-take-all mode assignment, world and reconstruction losses."""

from __future__ import annotations

import pytest
import torch

from dawn_model.config import LossConfig
from dawn_model.losses import assign_modes, planning_loss, world_loss

GT = torch.tensor([[[2.0, 0.0, 0.0], [4.0, 0.5, 0.1], [6.0, 1.5, 0.3], [8.0, 3.0, 0.5]]])  # (1, 4, 3)


def _modes(offsets: list[float]) -> torch.Tensor:
    """One mode per lateral offset of the ground truth: (1, M, 4, 3)."""
    return torch.stack([GT[0] + torch.tensor([0.0, o, 0.0]) for o in offsets]).unsqueeze(0)


def test_winner_is_the_nearest_mode() -> None:
    pred = _modes([3.0, -0.2, 1.0])
    valid = torch.ones(1, 4, dtype=torch.bool)
    assert assign_modes(pred, GT, valid).tolist() == [1]
    # with only the last pose valid, distance is judged there alone
    pred[0, 2, -1, 1] = GT[0, -1, 1]
    assert assign_modes(pred, GT, torch.tensor([[False, False, False, True]])).tolist() == [2]


def test_perfect_winner_has_zero_regression_and_kinematic_terms() -> None:
    pred = _modes([2.0, 0.0, -2.0]).requires_grad_(True)
    logits = torch.tensor([[-20.0, 20.0, -20.0]])
    out = planning_loss(pred, logits, GT, LossConfig(), dt=0.5)
    assert out["winner"].tolist() == [1]
    for key in ("regression", "velocity", "yaw", "l2"):
        assert float(out[key].detach()) == 0.0, key
    assert float(out["classification"].detach()) < 1e-6
    # only the winner is regressed: the other modes get no gradient from the trajectory terms
    out["total"].backward()
    assert pred.grad[0, 0].abs().sum() == 0 and pred.grad[0, 2].abs().sum() == 0


def test_terms_have_their_units_and_weights() -> None:
    pred = GT.unsqueeze(1).clone()
    pred[0, 0, :, 1] += 0.4  # 0.4 m lateral everywhere: velocity differs only at the first step
    pred[0, 0, :, 2] += 0.2  # 0.2 rad heading
    cfg = LossConfig()
    out = planning_loss(pred, torch.zeros(1, 1), GT, cfg, dt=0.5)
    torch.testing.assert_close(out["regression"], torch.tensor(0.4))
    torch.testing.assert_close(out["velocity"], torch.tensor(0.8 / 4))  # 0.4 m / 0.5 s on 1 of 4 steps
    torch.testing.assert_close(out["yaw"], torch.tensor(0.2))
    expect = cfg.regression * 0.4 + 0.5 * 0.2 + 0.5 * 0.2  # classification of a single mode is 0
    torch.testing.assert_close(out["total"], torch.tensor(expect))


def test_regression_in_normaliser_units_weighs_each_pose_by_its_spread() -> None:
    pred = GT.unsqueeze(1).clone()
    pred[0, 0, :, 0] += torch.tensor([0.1, 0.2, 0.4, 0.8])  # longitudinal error growing with the horizon
    std = torch.tensor([[1.0, 0.5, 0.1], [2.0, 1.0, 0.1], [4.0, 2.0, 0.1], [8.0, 4.0, 0.1]])
    metres = planning_loss(pred, torch.zeros(1, 1), GT, LossConfig(), dt=0.5, pose_std=std)
    torch.testing.assert_close(metres["regression"], torch.tensor(1.5 / 4))  # the std is not used
    cfg = LossConfig(regression_units="normaliser")
    scaled = planning_loss(pred, torch.zeros(1, 1), GT, cfg, dt=0.5, pose_std=std)
    torch.testing.assert_close(scaled["regression"], torch.tensor(0.1))  # 0.1 std at every pose
    # the other terms and the winner's L2 stay in metres
    for key in ("velocity", "yaw", "l2"):
        torch.testing.assert_close(scaled[key], metres[key])
    with pytest.raises(ValueError, match="per-pose std"):
        planning_loss(pred, torch.zeros(1, 1), GT, cfg, dt=0.5)


def test_yaw_error_wraps_around() -> None:
    gt = GT.clone()
    gt[0, :, 2] = 3.1
    pred = gt.unsqueeze(1).clone()
    pred[0, 0, :, 2] = -3.1
    out = planning_loss(pred, torch.zeros(1, 1), gt, LossConfig(), dt=0.5)
    torch.testing.assert_close(out["yaw"], torch.tensor(2 * torch.pi - 6.2), atol=1e-5, rtol=0)


def test_missing_poses_are_ignored() -> None:
    gt = GT.clone()
    gt[0, 3] = float("nan")
    pred = GT.unsqueeze(1).clone()
    pred[0, 0, 3] += 100.0  # wrong only where the ground truth is missing
    out = planning_loss(pred, torch.zeros(1, 1), gt, LossConfig(), dt=0.5)
    assert torch.isfinite(out["total"]) and float(out["regression"]) == 0.0 and float(out["velocity"]) == 0.0


def test_world_loss_distances() -> None:
    a, b = torch.zeros(2, 3, 4, 5), torch.full((2, 3, 4, 5), 2.0)
    assert float(world_loss(a, b, "l1")) == 2.0
    assert float(world_loss(a, b, "mse")) == 4.0
    assert float(world_loss(a, b, "smooth_l1")) == 1.5

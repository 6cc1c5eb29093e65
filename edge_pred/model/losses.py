"""Training losses: label-smoothed lane cross-entropy, bivariate Gaussian NLL, winner-takes-all over speeds."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from edge_pred.model.lane_attention import TrainOutput

LANE_SMOOTHING = 0.8  # p_s of the paper: probability mass kept on the ground-truth lane


@dataclass
class LossParts:
    """The scalar losses of one batch; total = lane + position + speed (speed is 0 when S = 1)."""

    total: Tensor
    lane: Tensor
    position: Tensor
    speed: Tensor


def smoothed_lane_targets(target_lane: Tensor, lane_mask: Tensor, p_s: float = LANE_SMOOTHING) -> Tensor:
    """target_lane (N,) >= 0, lane_mask (N, L) -> (N, L): p_s on the ground truth, 1 - p_s shared by the other
    valid lanes; all the mass on the ground truth when it is the only valid lane."""
    valid = lane_mask.to(torch.float32)
    others = (valid.sum(-1, keepdim=True) - 1.0).clamp(min=0.0)
    gt = torch.nn.functional.one_hot(target_lane, lane_mask.shape[1]).to(torch.float32)
    keep = torch.where(others > 0, torch.full_like(others, p_s), torch.ones_like(others))
    spread = (1.0 - keep) / others.clamp(min=1.0)
    return gt * keep + (valid - gt) * spread


def gaussian_nll(mu: Tensor, sigma: Tensor, target: Tensor) -> Tensor:
    """Negative log-likelihood of target (..., 2) under bivariate Gaussians mu (..., 2), sigma (..., 3) =
    (sigma_x, sigma_y, rho); returns (...)."""
    sx, sy, rho = sigma[..., 0], sigma[..., 1], sigma[..., 2]
    dx = (target[..., 0] - mu[..., 0]) / sx
    dy = (target[..., 1] - mu[..., 1]) / sy
    one_minus = 1.0 - rho**2
    quad = (dx**2 + dy**2 - 2.0 * rho * dx * dy) / (2.0 * one_minus)
    return math.log(2.0 * math.pi) + torch.log(sx) + torch.log(sy) + 0.5 * torch.log(one_minus) + quad


def lane_attention_loss(
    output: TrainOutput, lane_mask: Tensor, target_lane: Tensor, future: Tensor, displacement_weight: float = 0.0
) -> LossParts:
    """Losses of N targets: lane_mask (N, L), target_lane (N,) (-1: no lane, no lane loss), future (N, T, 2).

    Among the S hypotheses of the fed lane the one closest to the future (mean displacement) takes the NLL
    and is the speed classifier's label (winner takes all; with S = 1 that is plain NLL). `displacement_weight`
    x its mean displacement (m) is added to the NLL: the NLL alone lets a wide sigma excuse a biased mean, and
    on NGSIM val that made the one-mode FDE worse than constant velocity (docs/RESULTS.md, "Training loss").
    """
    mu, sigma = output.decoded.mu, output.decoded.sigma
    displacement = torch.linalg.norm(mu - future.unsqueeze(1), dim=-1).mean(-1)
    winner = displacement.detach().argmin(dim=1)
    rows = torch.arange(len(winner))
    position = gaussian_nll(mu[rows, winner], sigma[rows, winner], future).mean()
    position = position + displacement_weight * displacement[rows, winner].mean()
    speed = torch.nn.functional.cross_entropy(output.decoded.speed_logits, winner)
    has_lane = target_lane >= 0
    lane = mu.new_zeros(())
    if output.lane_logits.shape[1] and bool(has_lane.any()):
        targets = smoothed_lane_targets(target_lane[has_lane], lane_mask[has_lane])
        log_prob = torch.log_softmax(output.lane_logits[has_lane], dim=-1)
        lane = -(targets * log_prob).sum(-1).mean()
    return LossParts(total=lane + position + speed, lane=lane, position=position, speed=speed)

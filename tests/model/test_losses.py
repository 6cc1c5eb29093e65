"""Lane label smoothing and the bivariate Gaussian NLL against hand-computed values."""

from __future__ import annotations

import math

import torch

from edge_pred.model.losses import gaussian_nll, smoothed_lane_targets


def test_label_smoothing_keeps_p_s_on_the_true_lane_and_shares_the_rest_over_valid_lanes():
    mask = torch.tensor([[True, True, True, False], [True, False, False, False], [True, True, False, False]])
    targets = smoothed_lane_targets(torch.tensor([1, 0, 0]), mask, p_s=0.8)
    expected = torch.tensor([[0.1, 0.8, 0.1, 0.0], [1.0, 0.0, 0.0, 0.0], [0.8, 0.2, 0.0, 0.0]])
    torch.testing.assert_close(targets, expected)


def test_gaussian_nll_matches_the_hand_computed_density():
    # mu = 0, sigma_x = 1, sigma_y = 2, rho = 0.5, point (1, 1):
    # quadratic form = (1 + 1/4 - 2 * 0.5 * 1 * 1/2) / (2 * (1 - 0.25)) = 0.5
    nll = gaussian_nll(torch.zeros(2), torch.tensor([1.0, 2.0, 0.5]), torch.tensor([1.0, 1.0]))
    expected = math.log(2 * math.pi) + math.log(1.0) + math.log(2.0) + 0.5 * math.log(0.75) + 0.5
    assert abs(float(nll) - expected) < 1e-6


def test_gaussian_nll_equals_torchs_multivariate_normal():
    torch.manual_seed(0)
    mu, target = torch.randn(50, 2), torch.randn(50, 2)
    sx, sy, rho = torch.rand(50) + 0.1, torch.rand(50) + 0.1, torch.rand(50) * 1.8 - 0.9
    cov = torch.stack([torch.stack([sx**2, rho * sx * sy], -1), torch.stack([rho * sx * sy, sy**2], -1)], -2)
    reference = -torch.distributions.MultivariateNormal(mu, covariance_matrix=cov).log_prob(target)
    torch.testing.assert_close(gaussian_nll(mu, torch.stack([sx, sy, rho], -1), target), reference, rtol=1e-4, atol=1e-4)

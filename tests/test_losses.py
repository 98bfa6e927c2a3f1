"""The training losses of a Gaussian head (`microdepth.train.gaussian_loss`), against
their gradients by hand, and on a small regression where the plain NLL stalls."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from microdepth._errors import ConfigError
from microdepth.train import GAUSSIAN_LOSSES, TrainConfig, gaussian_loss, gaussian_nll

MU = [0.5, -1.0, 2.0, 0.0]
LOG_VAR = [0.3, -0.7, 1.2, 0.0]
Y = [1.0, 0.5, -1.0, 0.25]


def _grads(kind: str, **kw: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    mu = torch.tensor(MU, dtype=torch.float64, requires_grad=True)
    s = torch.tensor(LOG_VAR, dtype=torch.float64, requires_grad=True)
    loss = gaussian_loss(mu, s, torch.tensor(Y, dtype=torch.float64), kind, **kw)
    loss.backward()
    assert mu.grad is not None and s.grad is not None
    return loss.detach(), mu.grad, s.grad


def test_detached_trains_the_mean_as_the_squared_error_does() -> None:
    mu, s, y = (torch.tensor(v, dtype=torch.float64) for v in (MU, LOG_VAR, Y))
    loss, g_mu, g_s = _grads("detached")
    n = len(MU)
    torch.testing.assert_close(g_mu, 2.0 * (mu - y) / n)  # d/dmu mean((y - mu)^2)
    torch.testing.assert_close(g_s, 0.5 * (1.0 - (y - mu) ** 2 * torch.exp(-s)) / n)
    expected = torch.mean((y - mu) ** 2) + 0.5 * torch.mean(s + (y - mu) ** 2 * torch.exp(-s))
    torch.testing.assert_close(loss, expected)


def test_beta_nll_weights_each_frame_by_its_variance_to_the_beta() -> None:
    mu, s, y = (torch.tensor(v, dtype=torch.float64) for v in (MU, LOG_VAR, Y))
    n = len(MU)
    sigma = torch.exp(0.5 * s)
    loss, g_mu, _ = _grads("beta-nll")  # beta 0.5: the mean's gradient is (mu - y) / sigma
    torch.testing.assert_close(g_mu, (mu - y) / sigma / n)
    torch.testing.assert_close(loss, 0.5 * torch.mean(sigma * (s + (y - mu) ** 2 / sigma**2)))
    _, g_mu1, _ = _grads("beta-nll", beta=1.0)  # beta 1: the squared error's gradient, halved
    torch.testing.assert_close(g_mu1, (mu - y) / n)
    l0, g_mu0, g_s0 = _grads("beta-nll", beta=0.0)  # beta 0: the plain NLL
    l_nll, g_mu_nll, g_s_nll = _grads("nll")
    torch.testing.assert_close((l0, g_mu0, g_s0), (l_nll, g_mu_nll, g_s_nll))
    torch.testing.assert_close(g_mu_nll, (mu - y) * torch.exp(-s) / n)
    torch.testing.assert_close(l_nll, gaussian_nll(mu, s, y))


def test_unknown_loss_is_named() -> None:
    z = torch.zeros(2)
    with pytest.raises(ConfigError, match="gaussian loss must be one of detached"):
        gaussian_loss(z, z, z, "mse")
    with pytest.raises(ConfigError, match="gaussian_loss"):
        TrainConfig(gaussian_loss="plain").validate()


def _fit(kind: str, seed: int, steps: int = 400) -> float:
    """Mean squared error of the mean after Adam on a step plus a fast sine (256 points,
    noise 0.1): the mean and the log-variance are two small networks."""
    torch.manual_seed(seed)
    x = torch.linspace(-1.0, 1.0, 256)[:, None]
    y = torch.where(x[:, 0] > 0, 3.0 * torch.sin(12.0 * x[:, 0]), 0.0) + 0.1 * torch.randn(256)
    mean = nn.Sequential(
        nn.Linear(1, 32), nn.Tanh(), nn.Linear(32, 32), nn.Tanh(), nn.Linear(32, 1)
    )
    log_var = nn.Sequential(nn.Linear(1, 32), nn.Tanh(), nn.Linear(32, 1))
    opt = torch.optim.Adam([*mean.parameters(), *log_var.parameters()], lr=1e-2)
    for _ in range(steps):
        mu = mean(x)[:, 0]
        loss = (
            torch.mean((y - mu) ** 2)
            if kind == "point"
            else gaussian_loss(mu, log_var(x)[:, 0], y, kind)
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return float(torch.mean((mean(x)[:, 0] - y) ** 2))


@pytest.mark.parametrize(
    "seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)]
)
def test_the_mean_learns_with_the_default_loss_where_the_plain_nll_stalls(seed: int) -> None:
    """Under the plain NLL the variance grows over the sine first and the mean there learns
    1 / sigma^2 slower: it stays near zero. The default loss learns the mean as a point
    head does, step for step."""
    detached = _fit(GAUSSIAN_LOSSES[0], seed)
    assert detached == _fit("point", seed)
    assert detached < 0.05  # noise variance 0.01
    assert _fit("nll", seed) > 20 * detached

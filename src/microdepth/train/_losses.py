"""The training losses of a Gaussian head: mean ``mu`` and log-variance ``s = log sigma^2``.

The plain Gaussian negative log-likelihood, ``0.5 (s + (y - mu)^2 / e^s)``,
trains the mean with the gradient ``(mu - y) / sigma^2``: wherever the
variance is large, the mean learns slowly, and a variance that grows early
(it starts at the depths' variance) can stall the mean for good (Seitzer et
al., "On the pitfalls of heteroscedastic uncertainty estimation with
probabilistic neural networks", ICLR 2022). `GAUSSIAN_LOSSES` lists the
forms `gaussian_loss` offers against that:

``detached`` (the default)
    The mean is trained by the squared error, as a point head's is, and the
    variance by the NLL of the residual with the mean held fixed:
    ``(y - mu)^2 + 0.5 (s + (y - sg(mu))^2 / e^s)``, ``sg`` the stop-gradient.
    No gradient of the variance term reaches the mean.
``beta-nll``
    The per-frame NLL weighted by ``sg(sigma^(2 beta))``, beta 0.5 (Seitzer
    et al.): the mean's gradient becomes ``(mu - y) / sigma``.
``nll``
    The plain NLL.

All are means over the batch and leave out the constant ``0.5 log(2 pi)``.
What each gave is measured by ``benchmarks/bench_gaussian_head.py``.
"""

from __future__ import annotations

import torch

from microdepth._errors import ConfigError

#: Training losses of a Gaussian head (`gaussian_loss`); the first is the default.
GAUSSIAN_LOSSES = ("detached", "beta-nll", "nll")

#: The beta of the ``beta-nll`` loss.
BETA = 0.5


def gaussian_nll(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean Gaussian negative log-likelihood, ``0.5 (log_var + (y - mu)^2 / exp(log_var))``.

    ``mean``, ``log_var`` and ``target`` are ``(B,)``, um and log um^2. The
    constant ``0.5 log(2 pi)`` is left out (it moves no gradient).
    """
    return 0.5 * torch.mean(log_var + (target - mean) ** 2 * torch.exp(-log_var))


def gaussian_loss(
    mean: torch.Tensor,
    log_var: torch.Tensor,
    target: torch.Tensor,
    kind: str = GAUSSIAN_LOSSES[0],
    *,
    beta: float = BETA,
) -> torch.Tensor:
    """The training loss of a Gaussian head, one of `GAUSSIAN_LOSSES` (module docstring).

    Parameters
    ----------
    mean, log_var, target : (B,) tensors
        Predicted mean (um), log-variance (log um^2) and true depth (um).
    kind : str
        ``"detached"``, ``"beta-nll"`` or ``"nll"``.
    beta : float
        Exponent of the ``beta-nll`` weight ``sg(sigma^(2 beta))`` (0: the
        plain NLL; 1: the mean trained as by the squared error).

    Returns
    -------
    () tensor
        The batch mean.
    """
    if kind == "nll":
        return gaussian_nll(mean, log_var, target)
    if kind == "beta-nll":
        per_frame = log_var + (target - mean) ** 2 * torch.exp(-log_var)
        weight = torch.exp(beta * log_var.detach())
        return 0.5 * torch.mean(weight * per_frame)
    if kind == "detached":
        return torch.mean((target - mean) ** 2) + gaussian_nll(mean.detach(), log_var, target)
    raise ConfigError(f"gaussian loss must be one of {', '.join(GAUSSIAN_LOSSES)}, got {kind!r}")

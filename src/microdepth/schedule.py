"""Learning-rate schedules fitted to a training budget, and an average of the weights.

`warmup_cosine` is the learning-rate factor as a function of training
progress ``p`` in [0, 1]: a linear warm-up from ``start`` to 1 over the
first ``warmup`` of the budget, then half a cosine from 1 down to ``final``.
Progress is counted either in optimizer steps (`StepBudget`, a budget in
epochs) or in seconds of wall-clock time (`TimeBudget`, a budget such as
"15 minutes on this machine", where the number of steps is not known in
advance); `LRSchedule` sets an optimizer's learning rates from either.

`ModelEMA` keeps an exponential moving average of a model's weights, the
copy to evaluate and save at the end of a run (Polyak averaging).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from typing import Protocol

import torch
from torch import nn

from microdepth._errors import ConfigError

__all__ = [
    "LRSchedule",
    "ModelEMA",
    "StepBudget",
    "TimeBudget",
    "warmup_cosine",
]


def warmup_cosine(
    progress: float, *, warmup: float = 0.05, start: float = 0.01, final: float = 0.0
) -> float:
    """Learning-rate factor at ``progress`` in [0, 1] (clipped outside).

    ``start + (1 - start) p / warmup`` for ``p < warmup``, then
    ``final + (1 - final) (1 + cos(pi q)) / 2`` with ``q = (p - warmup) /
    (1 - warmup)``.

    Examples
    --------
    >>> warmup_cosine(0.0), warmup_cosine(0.05), round(warmup_cosine(0.525), 6), warmup_cosine(1.0)
    (0.01, 1.0, 0.5, 0.0)
    """
    if not 0 <= warmup < 1:
        raise ConfigError(f"warmup must be in [0, 1), got {warmup}")
    p = min(max(float(progress), 0.0), 1.0)
    if p < warmup:
        return start + (1.0 - start) * p / warmup
    q = (p - warmup) / (1.0 - warmup)
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * q))


class Budget(Protocol):
    """Where a run stands against its budget."""

    def progress(self, step: int) -> float: ...

    def done(self, step: int) -> bool: ...


class StepBudget:
    """A budget of ``total_steps`` optimizer steps (epochs x steps per epoch)."""

    def __init__(self, total_steps: int) -> None:
        if total_steps < 1:
            raise ConfigError(f"total_steps must be at least 1, got {total_steps}")
        self.total_steps = int(total_steps)

    def progress(self, step: int) -> float:
        """Fraction ``step / total_steps`` of the budget used after ``step`` steps."""
        return min(step / self.total_steps, 1.0)

    def done(self, step: int) -> bool:
        return step >= self.total_steps


class TimeBudget:
    """A budget of ``seconds`` of wall-clock time, counted from `start` (or creation).

    ``clock`` returns seconds (``time.perf_counter`` by default; a test
    passes its own).
    """

    def __init__(self, seconds: float, clock: Callable[[], float] = time.perf_counter) -> None:
        if not seconds > 0:
            raise ConfigError(f"seconds must be positive, got {seconds}")
        self.seconds = float(seconds)
        self.clock = clock
        self.t0 = clock()

    def start(self, elapsed: float = 0.0) -> None:
        """Restart the clock (after set-up work that should not count), ``elapsed`` seconds
        of the budget counted as used already (a resumed run)."""
        self.t0 = self.clock() - float(elapsed)

    def elapsed(self) -> float:
        return self.clock() - self.t0

    def progress(self, step: int) -> float:
        """Fraction of the seconds used so far (``step`` is ignored)."""
        return min(self.elapsed() / self.seconds, 1.0)

    def done(self, step: int) -> bool:
        return self.elapsed() >= self.seconds


class LRSchedule:
    """Set each parameter group's learning rate to ``base_lr * factor(progress)``.

    Each group's ``lr`` when the schedule is made is taken as its base, so
    groups with their own learning rates keep their ratios. Call `step`
    once before every optimizer step.

    Parameters
    ----------
    optimizer : torch.optim.Optimizer
    budget : StepBudget or TimeBudget
    warmup, start, final : float
        As in `warmup_cosine`.
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        budget: Budget,
        *,
        warmup: float = 0.05,
        start: float = 0.01,
        final: float = 0.0,
    ) -> None:
        warmup_cosine(0.0, warmup=warmup, start=start, final=final)  # validates
        self.optimizer = optimizer
        self.budget = budget
        self.warmup, self.start, self.final = warmup, start, final
        self.base_lrs = [float(g["lr"]) for g in optimizer.param_groups]
        self.steps = 0
        self.factor = start

    def step(self) -> float:
        """Update the learning rates for the next optimizer step; return the factor used."""
        p = self.budget.progress(self.steps)
        self.factor = warmup_cosine(p, warmup=self.warmup, start=self.start, final=self.final)
        for group, base in zip(self.optimizer.param_groups, self.base_lrs, strict=True):
            group["lr"] = base * self.factor
        self.steps += 1
        return self.factor

    def done(self) -> bool:
        """Whether the budget is spent."""
        return self.budget.done(self.steps)


class ModelEMA:
    """Exponential moving average of a model's weights.

    After each optimizer step, `update` sets ``ema = d * ema + (1 - d) *
    value`` with ``d = min(decay, (1 + n) / (10 + n))`` after ``n`` earlier
    updates, so that the first updates, when the average still remembers the
    initial weights, move it faster. Parameters and floating-point buffers
    (batch-norm running statistics) are averaged, as in timm's ``ModelEmaV2``;
    integer buffers (batch counters) are copied.

    Parameters
    ----------
    model : nn.Module
    decay : float
        In [0, 1); the half-life is ``ln 2 / -ln(decay)`` updates.
    """

    def __init__(self, model: nn.Module, decay: float = 0.998) -> None:
        if not 0 <= decay < 1:
            raise ConfigError(f"decay must be in [0, 1), got {decay}")
        self.decay = float(decay)
        self.updates = 0
        self.module = copy.deepcopy(model).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)

    def current_decay(self) -> float:
        return min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Fold the model's current weights into the average."""
        d = self.current_decay()
        for ema_p, p in zip(self.module.parameters(), model.parameters(), strict=True):
            ema_p.lerp_(p.detach(), 1.0 - d)
        for ema_b, b in zip(self.module.buffers(), model.buffers(), strict=True):
            if ema_b.is_floating_point():
                ema_b.lerp_(b.detach(), 1.0 - d)
            else:
                ema_b.copy_(b)
        self.updates += 1

"""Tests for microdepth.schedule: warm-up + cosine learning rates on budgets, and the EMA."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from torch import nn

from microdepth._errors import ConfigError
from microdepth.schedule import LRSchedule, ModelEMA, StepBudget, TimeBudget, warmup_cosine


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class TestWarmupCosine:
    def test_known_values(self) -> None:
        assert warmup_cosine(0.0, warmup=0.1, start=0.0) == 0.0
        assert math.isclose(warmup_cosine(0.05, warmup=0.1, start=0.0), 0.5)
        assert math.isclose(warmup_cosine(0.1, warmup=0.1), 1.0)
        # half-way through the cosine part: the mean of 1 and final
        assert math.isclose(warmup_cosine(0.55, warmup=0.1, final=0.2), 0.6)
        assert math.isclose(warmup_cosine(1.0, warmup=0.1, final=0.2), 0.2)
        # a quarter of the way: (1 + cos(pi / 4)) / 2
        assert math.isclose(warmup_cosine(0.25, warmup=0.0), (1 + math.sqrt(0.5)) / 2)

    def test_clipped_and_monotonic_after_warmup(self) -> None:
        assert warmup_cosine(-1.0) == warmup_cosine(0.0)
        assert warmup_cosine(3.0) == warmup_cosine(1.0)
        values = [warmup_cosine(k / 100) for k in range(5, 101)]
        assert all(a >= b for a, b in itertools.pairwise(values))

    def test_bad_warmup(self) -> None:
        with pytest.raises(ConfigError, match="warmup"):
            warmup_cosine(0.5, warmup=1.0)


class TestLRSchedule:
    def test_step_budget_sets_each_group_with_its_ratio(self) -> None:
        a, b = nn.Parameter(torch.zeros(1)), nn.Parameter(torch.zeros(1))
        opt = torch.optim.SGD([{"params": [a], "lr": 0.1}, {"params": [b], "lr": 0.01}], lr=0.1)
        sched = LRSchedule(opt, StepBudget(10), warmup=0.2, start=0.0, final=0.0)
        seen = []
        while not sched.done():
            sched.step()
            seen.append([g["lr"] for g in opt.param_groups])
        assert len(seen) == 10
        expected = [warmup_cosine(k / 10, warmup=0.2, start=0.0) for k in range(10)]
        for (lr_a, lr_b), f in zip(seen, expected, strict=True):
            assert math.isclose(lr_a, 0.1 * f, abs_tol=1e-15)
            assert math.isclose(lr_b, 0.01 * f, abs_tol=1e-15)
        assert seen[2][0] == pytest.approx(0.1)  # the peak, right after the warm-up

    def test_time_budget_follows_the_clock(self) -> None:
        clock = FakeClock()
        budget = TimeBudget(60.0, clock=clock)
        p = nn.Parameter(torch.zeros(1))
        opt = torch.optim.SGD([p], lr=1.0)
        sched = LRSchedule(opt, budget, warmup=0.0, final=0.0)
        clock.now += 30.0  # half the budget
        assert math.isclose(sched.step(), 0.5, abs_tol=1e-12)
        assert math.isclose(opt.param_groups[0]["lr"], 0.5, abs_tol=1e-12)
        assert not sched.done()
        clock.now += 30.0
        assert sched.step() == pytest.approx(0.0, abs=1e-12)
        assert sched.done()

    def test_time_budget_restart(self) -> None:
        clock = FakeClock()
        budget = TimeBudget(10.0, clock=clock)
        clock.now += 8.0
        budget.start()
        assert budget.progress(0) == 0.0
        clock.now += 2.5
        assert budget.progress(0) == pytest.approx(0.25)

    def test_budget_guards(self) -> None:
        with pytest.raises(ConfigError, match="total_steps"):
            StepBudget(0)
        with pytest.raises(ConfigError, match="seconds"):
            TimeBudget(0.0)


class TestModelEMA:
    def test_constant_target_closed_form(self) -> None:
        """With the weights held at c, ema_n = c + (v0 - c) * prod(d_k)."""
        model = nn.Linear(1, 1, bias=False)
        with torch.no_grad():
            model.weight.fill_(2.0)
        ema = ModelEMA(model, decay=0.9)
        with torch.no_grad():
            model.weight.fill_(-1.0)
        prod = 1.0
        for k in range(30):
            prod *= min(0.9, (1 + k) / (10 + k))
            ema.update(model)
        assert float(ema.module.weight) == pytest.approx(-1.0 + 3.0 * prod, rel=1e-6)

    def test_steady_lag_of_a_ramp(self) -> None:
        """An EMA of x_t = t lags by d / (1 - d) steps once the warm-up is over."""
        model = nn.Linear(1, 1, bias=False)
        ema = ModelEMA(model, decay=0.8)
        for t in range(400):
            with torch.no_grad():
                model.weight.fill_(float(t))
            ema.update(model)
        assert 399.0 - float(ema.module.weight) == pytest.approx(0.8 / 0.2, rel=1e-4)

    def test_buffers_averaged_counters_copied_and_no_grad(self) -> None:
        model = nn.BatchNorm1d(2)
        ema = ModelEMA(model, decay=0.5)
        model.running_mean.fill_(4.0)
        model.num_batches_tracked.fill_(7)
        ema.update(model)  # first decay min(0.5, 1/10) = 0.1
        assert torch.allclose(ema.module.running_mean, torch.full((2,), 3.6))
        assert int(ema.module.num_batches_tracked) == 7
        assert not any(p.requires_grad for p in ema.module.parameters())

    def test_bad_decay(self) -> None:
        with pytest.raises(ConfigError, match="decay"):
            ModelEMA(nn.Linear(1, 1), decay=1.0)

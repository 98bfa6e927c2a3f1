"""How many CPU threads torch (and the focus-measure kernel) use: `choose_threads`, `set_threads`.

torch's default takes every core for its intra-op (OpenMP) pool. On a
machine where anything else runs, one of those threads loses its core and
the others wait for it at every parallel region, so a training step of the
default CPU model went from about 0.05 s to 2.3 s beside one other process
on two cores. The default here leaves a core free: ``cores - 1`` threads
(at least 1). See docs/performance.md, "Threads under load", for the
measurements (``benchmarks/bench_threads.py``).

``OMP_WAIT_POLICY=PASSIVE`` (idle OpenMP threads sleep instead of spinning)
must be in the environment before the OpenMP runtime starts, that is before
``import torch``; `microdepth` sets it as a default (``os.environ.setdefault``)
in its package ``__init__``, which runs before any of its modules imports
torch. A value already in the environment is kept.

The compiled kernel (`microdepth.physics._kernels`) reads ``torch.get_num_threads()``
at each call, so it follows the count set here.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

import torch

from microdepth._errors import ConfigError

__all__ = ["ThreadChoice", "choose_threads", "cpu_cores", "default_threads", "set_threads"]


def cpu_cores() -> int:
    """Logical CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def default_threads(cores: int) -> int:
    """The default intra-op thread count on ``cores`` logical CPUs: ``cores - 1``, at least 1."""
    return max(1, int(cores) - 1)


@dataclass(frozen=True)
class ThreadChoice:
    """A thread count and where it came from.

    Attributes
    ----------
    threads : int
        torch intra-op threads (and the kernel's).
    cores : int
        Logical CPUs usable by this process.
    source : str
        ``"--threads"`` (asked for), ``"OMP_NUM_THREADS"`` (the environment)
        or ``"default"`` (`default_threads`).
    """

    threads: int
    cores: int
    source: str

    def describe(self) -> str:
        """One line, e.g. ``threads: 1 (default on a 2-core machine; --threads to change)``."""
        if self.source == "default":
            why = f"default on a {self.cores}-core machine"
        elif self.source == "OMP_NUM_THREADS":
            why = f"OMP_NUM_THREADS, {self.cores} cores"
        else:
            why = f"--threads, {self.cores} cores"
        return f"threads: {self.threads} ({why}; --threads to change)"

    def __str__(self) -> str:
        return self.describe()


def choose_threads(
    requested: int | None = None,
    *,
    cores: int | None = None,
    environ: Mapping[str, str] | None = None,
) -> ThreadChoice:
    """The thread count to use: ``requested``, else ``OMP_NUM_THREADS``, else the default.

    Parameters
    ----------
    requested : int or None
        An explicit count (``--threads``); must be at least 1.
    cores : int or None
        Logical CPUs (default `cpu_cores`).
    environ : mapping or None
        Where ``OMP_NUM_THREADS`` is read (default ``os.environ``); a value
        that is not a positive integer is ignored, as OpenMP ignores it.

    Raises
    ------
    ConfigError
        ``requested`` below 1.
    """
    n_cores = cpu_cores() if cores is None else max(1, int(cores))
    if requested is not None:
        if int(requested) != requested or requested < 1:
            raise ConfigError(f"threads must be an integer of at least 1, got {requested!r}")
        return ThreadChoice(int(requested), n_cores, "--threads")
    env = os.environ if environ is None else environ
    text = env.get("OMP_NUM_THREADS", "").strip()
    if text.isdigit() and int(text) >= 1:
        return ThreadChoice(int(text), n_cores, "OMP_NUM_THREADS")
    return ThreadChoice(default_threads(n_cores), n_cores, "default")


def set_threads(requested: int | None = None, *, interop: int | None = None) -> ThreadChoice:
    """Choose the thread count (`choose_threads`) and apply it to torch; the choice is returned
    (``describe()``, or ``str()``, is its one line for the start of a run).

    Sets ``torch.set_num_threads``; the inter-op pool gets ``interop``
    threads (default: the same count) if it can still be sized (only before
    its first use in the process; otherwise it is left as it is). The
    compiled kernel follows ``torch.get_num_threads()`` by itself.
    """
    choice = choose_threads(requested)
    torch.set_num_threads(choice.threads)
    want = choice.threads if interop is None else max(1, int(interop))
    if torch.get_num_interop_threads() != want:
        try:
            torch.set_num_interop_threads(want)
        except RuntimeError:  # the pool has started; torch sizes it once per process
            pass
    return choice

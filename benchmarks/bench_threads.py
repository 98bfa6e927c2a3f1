"""Training throughput of the default CPU model by thread setting, quiet and under load.

One training step is the library's own (the ``accurate`` recipe's
resnet-small at 64 px, batch 16, as ``make demo`` trains it): the recipe's
augmentation and standardised target (`microdepth.train._regime`), forward,
MSE, backward, the AdamW step with its warm-up/cosine rate and the weight
average. Every configuration runs in a fresh Python process, because
``OMP_WAIT_POLICY`` is read when the OpenMP runtime starts (on ``import
torch``) and the inter-op pool can be sized only before its first use.

Configurations: torch intra-op threads (``cores``, ``cores-1`` and ``1``; the
same number once), ``OMP_WAIT_POLICY`` unset or ``PASSIVE``, inter-op threads
torch's default or 1; each quiet and beside 1 and 2 competing processes (a
Python busy loop, or ``--competitor numpy``: single-threaded 256x256 matrix
products) at this process's priority and at nice +19. All configurations are
measured in one run, their repeats interleaved, so the ratios loaded/quiet
come from one run. Per configuration: the median over ``--repeats``
processes of steps/s, each timed over ``--seconds`` after ``--warmup`` steps.

Prints the machine and versions; writes ``benchmarks/results/threads/threads.json``
and ``threads.png`` (bars of steps/s per setting, one group per load)::

    python benchmarks/bench_threads.py                       # the full grid
    python benchmarks/bench_threads.py --repeats 1 --seconds 3 --threads 2 1 \\
        --loads quiet 1 1n19                                  # a short check
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).parent / "results" / "threads"
#: Load name -> (competing processes, their nice increment).
LOADS = {
    "quiet": (0, 0),
    "1": (1, 0),
    "1n19": (1, 19),
    "2": (2, 0),
    "2n19": (2, 19),
}

#: Variables that would set the thread count or wait policy from outside the configuration.
_THREAD_ENV = ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _competitor(kind: str) -> None:  # pragma: no cover - runs in a child process
    """Busy work until killed or orphaned: a pure Python loop, or single-threaded NumPy
    matrix products (``OMP_NUM_THREADS=1`` set by the caller)."""
    parent = os.getppid()
    if kind == "numpy":
        import numpy as np

        a = np.random.default_rng(0).standard_normal((256, 256))
        while os.getppid() == parent:
            for _ in range(50):
                a = np.tanh(a @ a.T * 1e-3)
        return
    x = 0
    while os.getppid() == parent:
        for _ in range(100_000):
            x = (x * 1_103_515_245 + 12_345) % 2_147_483_648


def _measure(seconds: float, warmup: int, batch: int, size: int) -> dict[str, Any]:
    """Time training steps in this process (torch imported here, after the environment)."""
    import torch

    from microdepth._threads import set_threads
    from microdepth.models import create_model
    from microdepth.train._recipe import RECIPES, make_optimizer
    from microdepth.train._regime import make_regime

    threads = int(os.environ["BENCH_THREADS"])
    interop = int(os.environ.get("BENCH_INTEROP", "0")) or None
    line = set_threads(threads, interop=interop).describe()
    recipe = RECIPES["accurate"]
    torch.manual_seed(0)
    model = create_model(recipe.cpu_model, image_size=size)
    opt = make_optimizer(model, recipe, lr=recipe.lr, weight_decay=recipe.weight_decay)
    depths = torch.linspace(-50.0, 50.0, 4 * batch).numpy()
    assert recipe.augment is not None
    regime = make_regime(
        recipe, model, opt, depths, epochs=100, time_limit_min=None,
        steps_per_epoch=100, augment=recipe.augment.config(0.01, 0.3),
    )  # fmt: skip
    images = torch.rand(batch, 1, size, size)
    target = regime.target(torch.as_tensor(depths[:batch], dtype=torch.float32))
    loss_fn = torch.nn.MSELoss()
    model.train()

    def step() -> None:
        x, _ = regime.batch(images, None)
        regime.before_step()
        opt.zero_grad(set_to_none=True)
        loss_fn(model(x).float(), target).backward()
        opt.step()
        regime.after_step(model)

    for _ in range(warmup):
        step()
    n, t0 = 0, time.perf_counter()
    while n < 2 or time.perf_counter() - t0 < seconds:
        step()
        n += 1
    elapsed = time.perf_counter() - t0
    return {
        "steps": n,
        "seconds": elapsed,
        "steps_per_s": n / elapsed,
        "frames_per_s": n * batch / elapsed,
        "torch_threads": torch.get_num_threads(),
        "interop_threads": torch.get_num_interop_threads(),
        "applied": line,
    }


def _one(config: dict[str, object], args: argparse.Namespace) -> dict[str, float]:
    """Measure ``config`` in a fresh process beside its competing processes."""
    n_comp, nice = LOADS[str(config["load"])]
    comp_env = os.environ | {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    comps = [
        subprocess.Popen(
            [sys.executable, __file__, "--_competitor", args.competitor],
            env=comp_env,
            preexec_fn=(lambda inc=nice: os.nice(inc)) if nice else None,
        )
        for _ in range(n_comp)
    ]
    try:
        time.sleep(0.5 if comps else 0.0)  # the competitors are running before torch starts
        # The count is set by torch.set_num_threads, as the product does; none from outside.
        env = {k: v for k, v in os.environ.items() if k not in _THREAD_ENV}
        env |= {"BENCH_THREADS": str(config["threads"]), "BENCH_INTEROP": str(config["interop"])}
        if config["policy"] == "PASSIVE":
            env["OMP_WAIT_POLICY"] = "PASSIVE"
        cmd = [sys.executable, __file__, "--_measure", str(args.seconds), str(args.warmup)]
        cmd += [str(args.batch_size), str(args.image_size)]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
        return result
    finally:
        for c in comps:
            c.kill()
            c.wait()


def configurations(args: argparse.Namespace, cores: int) -> list[dict[str, object]]:
    """Every (threads, policy, inter-op, load) of the grid, thread counts deduplicated."""
    named = {"cores": cores, "cores-1": max(1, cores - 1)}
    counts = sorted({named.get(t, 0) or int(t) for t in args.threads}, reverse=True)
    return [
        {"threads": t, "policy": p, "interop": i, "load": load}
        for t, p, i, load in itertools.product(counts, args.policies, args.interop, args.loads)
    ]


def _label(c: dict[str, object]) -> str:
    interop = "default" if c["interop"] == 0 else c["interop"]
    return f"{c['threads']} thr, wait {c['policy']}, interop {interop}"


def plot(rows: list[dict[str, object]], path: Path, title: str) -> None:
    """Grouped bars: one group per load, one bar per thread setting (median steps/s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(dict.fromkeys(_label(r) for r in rows))
    loads = list(dict.fromkeys(str(r["load"]) for r in rows))
    value = {(_label(r), r["load"]): float(r["steps_per_s"]) for r in rows}  # type: ignore[arg-type]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(loads) + 2), 4.5))
    width = 0.8 / len(labels)
    for k, label in enumerate(labels):
        xs = [i + (k - (len(labels) - 1) / 2) * width for i in range(len(loads))]
        ax.bar(xs, [value.get((label, load), 0.0) for load in loads], width, label=label)
    ax.set_xticks(range(len(loads)), [f"load {load}" for load in loads])
    ax.set_ylabel("training steps/s (median)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _summary(rows: list[dict[str, object]]) -> list[str]:
    """Per setting: each load's steps/s and its ratio to the same setting quiet."""
    lines = []
    for label in dict.fromkeys(_label(r) for r in rows):
        mine = {r["load"]: float(r["steps_per_s"]) for r in rows if _label(r) == label}  # type: ignore[arg-type]
        quiet = mine.get("quiet")
        parts = [
            f"{load} {v:.2f}/s" + (f" ({v / quiet:.2f}x)" if quiet and load != "quiet" else "")
            for load, v in mine.items()
        ]
        lines.append(f"{label:<36} " + ", ".join(parts))
    return lines


def _write(
    grid: list[dict[str, object]],
    runs: dict[int, list[dict[str, float]]],
    args: argparse.Namespace,
    header: dict[str, object],
) -> list[dict[str, object]]:
    """Medians of the repeats so far per configuration, to the JSON file and the PNG."""
    import torch

    from microdepth.cost import versions

    rows: list[dict[str, object]] = []
    for k, c in enumerate(grid):
        rates = [r["steps_per_s"] for r in runs[k]]
        fps = statistics.median(r["frames_per_s"] for r in runs[k])
        rows.append(
            {**c, "steps_per_s": statistics.median(rates), "repeats": rates, "frames_per_s": fps}
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {
        **header,
        "load_average_at_end": os.getloadavg(),
        "versions": versions(),
        "torch_parallel": torch.__config__.parallel_info(),
        "settings": {k: v for k, v in vars(args).items() if k != "out"},
        "rows": rows,
    }
    out.write_text(json.dumps(record, indent=2) + "\n")
    title = f"resnet-small 64 px, batch {args.batch_size}: {header['machine']}"
    plot(rows, out.with_suffix(".png"), title)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", nargs="+", default=["cores", "cores-1", "1"])
    p.add_argument("--policies", nargs="+", default=["default", "PASSIVE"])
    p.add_argument("--interop", nargs="+", type=int, default=[0, 1], help="0: torch's default")
    p.add_argument("--loads", nargs="+", choices=list(LOADS), default=list(LOADS))
    p.add_argument("--competitor", choices=("python", "numpy"), default="python")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seconds", type=float, default=8.0, help="timed per process")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--out", default=str(RESULTS / "threads.json"))
    args = p.parse_args(argv)
    # On SIGTERM, unwind (the competitors and the measuring process are ended in finally).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))

    from microdepth._threads import cpu_cores
    from microdepth.cost import cpu_name, versions

    cores = cpu_cores()
    machine = f"{cpu_name()}, {cores} cores usable, {platform.system()}"
    load = os.getloadavg()
    print(machine, versions(), f"load average {load}", flush=True)
    grid = configurations(args, cores)
    runs: dict[int, list[dict[str, float]]] = {k: [] for k in range(len(grid))}
    for rep in range(args.repeats):
        for k, c in enumerate(grid):
            r = _one(c, args)
            runs[k].append(r)
            print(f"[{rep + 1}/{args.repeats}] {_label(c):<36} load {c['load']:<5} "
                  f"{r['steps_per_s']:.2f} steps/s", flush=True)  # fmt: skip
        rows = _write(grid, runs, args, {"machine": machine, "load_average_at_start": load})
    print(*_summary(rows), sep="\n")
    print(f"wrote {args.out} and {Path(args.out).with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--_competitor":
        _competitor(sys.argv[2])
    elif len(sys.argv) > 1 and sys.argv[1] == "--_measure":
        s, w, b, size = sys.argv[2:6]
        print(json.dumps(_measure(float(s), int(w), int(b), int(size))))
    else:
        sys.exit(main())

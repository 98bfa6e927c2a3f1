"""``microdepth calibrate`` on one z-stack of a held-out robot: the pretrained start against none.

The stacks are rendered by `heldout_sim.py` (an independent simulator) on one
microscope: ``--stacks`` z-stacks of 41 frames (0.25 um steps over -5..5 um),
one pose each. ``calibrate`` fits each start (``pretrained``, ``none``) to the
first stack with the same budget (``--epochs``), then each model is scored
with ``microdepth evaluate --data`` on the other stacks (other poses, the same
stepped depths) and on a test set of the same microscope with other poses at
uniform depths (``held_<robot>_test`` of `bench_accuracy.dataset`). Reported
per start and seed: MSE, RMSE and R^2 on both. Writes
``<results>/calibrate.json``.

    python benchmarks/bench_calibrate.py --robot ring --seeds 0 1 2 --epochs 200
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import statistics
from pathlib import Path
from typing import Any

from bench_accuracy import _cli, dataset, portable_path
from heldout_sim import write_dataset
from microdepth.cost import cpu_name, versions

RESULTS = Path(__file__).resolve().parent / "results" / "calibrate"
STEP_UM = 0.25
FRAMES = 41


def stacks(root: Path, robot: str, n: int, microscope_seed: int) -> Path:
    """``n`` z-stacks of ``FRAMES`` frames of ``robot`` on the one microscope (made if missing)."""
    path = root / f"{robot}_zstacks"
    if not (path / "labels.txt").is_file():
        write_dataset(robot, n * FRAMES, path, seed=21, frames_per_scan=FRAMES, jpeg_quality=95,
                      microscope_seed=microscope_seed, z_step=STEP_UM)  # fmt: skip
    return path


def split_stacks(path: Path, out: Path) -> tuple[Path, Path]:
    """The first stack and the others as two CSV manifests (path, depth_um, scan)."""
    rows = [line.split() for line in (path / "labels.txt").read_text().splitlines() if line]
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, keep in (("first", lambda s: s == 0), ("others", lambda s: s != 0)):
        target = out / f"{name}.csv"
        with open(target, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["path", "depth_um", "scan"])
            w.writerows([str((path / f).resolve()), z, s] for f, s, z in rows if keep(int(s)))
        files.append(target)
    return files[0], files[1]


def one(
    a: argparse.Namespace, start: str, seed: int, first: Path, tests: dict[str, Path]
) -> dict[str, Any]:
    """Calibrate ``start`` on the first stack, then evaluate it on each test set."""
    run = a.results / "runs" / f"{a.robot}-{start}-s{seed}"
    log = a.results / "runs" / f"{run.name}.log"
    _cli("calibrate", str(first), "--start", start, "--epochs", str(a.epochs), "--seed", str(seed),
         "--no-bound", "--no-progress", "--out", str(run), threads=a.threads, log=log)  # fmt: skip
    out: dict[str, Any] = {"start": start, "seed": seed}
    for name, data in tests.items():
        cmd = ["evaluate", "--checkpoint", str(run), "--data", str(data), "--json", "--no-bound"]
        ev = json.loads(_cli(*cmd, "--out", str(run / name), threads=a.threads, log=log))
        out[name] = {"mse_um2": ev["mse"], "rmse_um": ev["rmse"], "r2": ev["r2"], "n": ev["n"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="ring")
    ap.add_argument("--stacks", type=int, default=3, help="z-stacks rendered (the first trains)")
    ap.add_argument("--microscope-seed", type=int, default=7)
    ap.add_argument("--data-root", type=Path, default=Path("data/heldout_one_microscope"))
    ap.add_argument("--starts", nargs="+", default=["pretrained", "none"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--epochs", type=int, default=200, help="epochs of calibrate (3 steps each)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--results", type=Path, default=RESULTS)
    a = ap.parse_args()
    machine = {"cpu": cpu_name(), "cores": os.cpu_count(), "platform": platform.platform()}
    print(f"machine: {machine}\nversions: {versions()}", flush=True)
    first, others = split_stacks(stacks(a.data_root, a.robot, a.stacks, a.microscope_seed),
                                 a.results / "stacks")  # fmt: skip
    tests = {"other_stacks": others,
             "other_poses": dataset(a.data_root, a.robot, "test", a.microscope_seed)}  # fmt: skip
    runs = [one(a, start, seed, first, tests) for start in a.starts for seed in a.seeds]
    summary = {
        start: {name: statistics.median(r[name]["mse_um2"] for r in runs if r["start"] == start)
                for name in tests}
        for start in a.starts
    }  # fmt: skip
    args = {k: (portable_path(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}
    record = {"machine": machine, "versions": versions(), "load": os.getloadavg(), "args": args,
              "median_mse_um2": summary, "runs": runs}  # fmt: skip
    a.results.mkdir(parents=True, exist_ok=True)
    (a.results / "calibrate.json").write_text(json.dumps(record, indent=1))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()

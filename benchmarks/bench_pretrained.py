"""The shipped generalist with no fine-tuning, on robots and microscopes it never saw.

``microdepth evaluate --data`` of ``microdepth.pretrained``'s checkpoint on the
test sets of `bench_accuracy.dataset` (300 frames of `heldout_sim.py`, an
independent simulator, depths uniform in -5..5 um) for each ``--robots``, on
one microscope (``--microscope-seed``) and with a microscope drawn per scan.
Reported: MSE, RMSE, R^2, sign error near focus. Writes
``<results>/pretrained.json``.

    python benchmarks/bench_pretrained.py --robots ring tripod
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

from bench_accuracy import _cli, dataset, portable_path
from microdepth.cost import cpu_name, versions
from microdepth.pretrained import pretrained_path

RESULTS = Path(__file__).resolve().parent / "results" / "pretrained"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["ring", "tripod"])
    ap.add_argument("--microscope-seed", type=int, default=7)
    ap.add_argument("--data-root", type=Path, default=Path("data/heldout_one_microscope"))
    ap.add_argument("--per-scan-root", type=Path, default=Path("data/heldout"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--results", type=Path, default=RESULTS)
    a = ap.parse_args()
    machine = {"cpu": cpu_name(), "cores": os.cpu_count(), "platform": platform.platform()}
    print(f"machine: {machine}\nversions: {versions()}", flush=True)
    a.results.mkdir(parents=True, exist_ok=True)
    rows = []
    for robot in a.robots:
        for case, data in (
            ("one-microscope", dataset(a.data_root, robot, "test", a.microscope_seed)),
            ("per-scan", dataset(a.per_scan_root, robot, "test")),
        ):
            out = a.results / f"{robot}-{case}"
            ev = json.loads(_cli("evaluate", "--checkpoint", str(pretrained_path()), "--data",
                                 str(data), "--json", "--no-bound", "--out", str(out),
                                 threads=a.threads, log=a.results / "evaluate.log"))  # fmt: skip
            row = {"robot": robot, "case": case, "mse_um2": ev["mse"], "rmse_um": ev["rmse"],
                   "r2": ev["r2"], "n": ev["n"],
                   "sign_error_near_focus": ev.get("sign_error_rate_near_focus")}  # fmt: skip
            print(json.dumps(row), flush=True)
            rows.append(row)
    args = {k: (portable_path(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}
    record = {"machine": machine, "versions": versions(), "args": args, "rows": rows}
    (a.results / "pretrained.json").write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()

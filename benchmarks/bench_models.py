"""Throughput and latency of the registered models (Table I's cost columns).

Per model: parameters, GFLOPs (thop MACs), throughput in frames/s at batch
128 FP32 and single-frame latency, median of timed repeats after warm-up
with the device synchronised, physics branch included. Results and the
machine's description go to a JSON file.

    python benchmarks/bench_models.py --device cuda --out bench_models.json
    python benchmarks/bench_models.py --models cnn resnet18 --batch-size 32 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import torch


def main(argv: list[str] | None = None) -> int:
    from microdepth.cost import measure_cost
    from microdepth.models import create_model, list_models

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="*", default=None, help="default: all registered")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--out", default=None, help="JSON file for the results")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.device.startswith("cuda"):
        torch.backends.cudnn.benchmark = True
    names = args.models or list_models()
    rows = []
    print(f"{'model':<18} {'params M':>9} {'GFLOPs':>7} {'frames/s':>10} {'latency ms':>11}")
    for name in names:
        model = create_model(name, image_size=args.image_size)
        cost = measure_cost(
            model,
            batch_size=args.batch_size,
            device=args.device,
            warmup=args.warmup,
            repeats=args.repeats,
            latency_repeats=max(args.repeats, 10),
        )
        rows.append({"model": name, **cost})
        print(
            f"{name:<18} {cost['params_m']:>9.2f} {cost['gflops']:>7.2f} "
            f"{cost['throughput_fps']:>10.1f} {cost['latency_ms']:>11.2f}",
            flush=True,
        )
    meta = {
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
        "device": args.device,
        "device_name": rows[0]["device_name"] if rows else "",
        "threads": torch.get_num_threads(),
        "batch_size": args.batch_size,
        "image_size": args.image_size,
        "dtype": "float32",
    }
    print(
        f"# {meta['device_name']} ({args.device}), {meta['threads']} threads, batch "
        f"{args.batch_size}, FP32, torch {torch.__version__}"
    )
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"meta": meta, "results": rows}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Does a constant-learning-rate Adam head get worse with 312 more standardised inputs?

On frozen features (a trained backbone's pooled features from `lab.py
--save-features`, alone or with the paper's physics features standardised
as the fused model does), train only a linear head with minibatch Adam
(batch 16, 12 epochs) started at the least-squares optimum, at a constant
learning rate and with warm-up + cosine decay, and compare the test MSE with
the optimum it started from. If the extra inputs leave the optimum alone
but raise the constant-lr head's MSE, the harm of the paper's fusion is the
optimizer's noise floor on a wide head, not the signal.

    python benchmarks/research/head_jitter.py data/feats/F1.npz tune_spring --size 112
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from probe import _fit, ridge

from microdepth.schedule import LRSchedule, StepBudget

CACHE_DIR = Path(__file__).resolve().parent.parent / "results" / "cache"


def train_head(
    xtr: np.ndarray,
    ytr: np.ndarray,
    xte: np.ndarray,
    lr: float,
    cosine: bool,
    seed: int,
    init: tuple[np.ndarray, float] | None = None,
) -> np.ndarray:
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    xt, yt = torch.from_numpy(xtr).float(), torch.from_numpy(ytr).float()
    head = torch.nn.Linear(xt.shape[1], 1)
    if (
        init is not None
    ):  # start at the least-squares optimum: what is left is the optimizer's noise
        with torch.no_grad():
            head.weight.copy_(torch.from_numpy(init[0]).float()[None])
            head.bias.fill_(init[1])
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    n, epochs = len(yt), 12
    steps = epochs * math.ceil(n / 16)
    sched = LRSchedule(opt, StepBudget(steps), warmup=0.05) if cosine else None
    for _ in range(epochs):
        order = torch.randperm(n, generator=g)
        for i in range(0, n, 16):
            idx = order[i : i + 16]
            if sched is not None:
                sched.step()
            loss = (head(xt[idx]).squeeze(-1) - yt[idx]).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        return head(torch.from_numpy(xte).float()).squeeze(-1).numpy().astype(np.float64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("features", type=Path)
    ap.add_argument("robot")
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument("--lr", type=float, default=1e-3)
    a = ap.parse_args()
    torch.set_num_threads(1)
    f = np.load(a.features)
    tr = np.load(CACHE_DIR / f"{a.robot}_train_s{a.size}.npz")
    te = np.load(CACHE_DIR / f"{a.robot}_test_s{a.size}.npz")
    ztr, zte = tr["depth_um"].astype(np.float64), te["depth_um"].astype(np.float64)

    def phys(d: np.lib.npyio.NpzFile) -> np.ndarray:
        return np.log1p(np.clip(d["physics"].reshape(len(d["physics"]), -1), 0, None))

    ptr, pte = phys(tr), phys(te)
    mu, sd = ptr.mean(0), ptr.std(0)
    sd = np.where(sd > 1e-6, sd, 1.0)
    ptr, pte = (ptr - mu) / sd, (pte - mu) / sd
    sets = {
        "deep": (f["train"], f["test"]),
        "deep+paper": (np.hstack([f["train"], ptr]), np.hstack([f["test"], pte])),
    }
    out = {}
    for name, (xtr, xte) in sets.items():
        w, b = _fit(xtr, ztr, 1e-2)
        row: dict[str, object] = {
            "ridge_cv": ridge(xtr, ztr, xte, zte, zte)["mse"],
            "start": float(np.mean((xte @ w + b - zte) ** 2)),
        }
        for lr in (a.lr, a.lr / 10):
            for cosine in (False, True):
                key = f"adam_{'cosine' if cosine else 'const'}_lr{lr:g}"
                row[key] = [
                    float(np.mean((train_head(xtr, ztr, xte, lr, cosine, s, (w, b)) - zte) ** 2))
                    for s in range(3)
                ]
        out[name] = row
        print(name, {k: np.round(np.mean(v), 4) for k, v in row.items()})
    a.features.with_suffix(".jitter.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

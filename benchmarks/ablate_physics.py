"""Ablation of the physics branch: measures paper vs signed, fusion concat vs mlp, and no physics.

On one tuning set (train on ``<name>_train``, report on ``<name>_test``: other
z-scans of the same robot, OTMR layout, depths +-5 um), five models are
trained on one thread with the same short fixed budget (steps, batch, Adam,
MSE), all from the same initialisation seed: ``resnet18`` and
``physics-resnet18`` with ``measures`` in {paper, signed} x ``fusion`` in
{concat, mlp}. Images come from the prepared cache of
``benchmarks/research/cache.py`` (``<cache>/<name>_s64.npz``: 64 px frames
through the project's frame -> image path, their robot boxes and the paper's
raw features); the signed measures are computed here with
`microdepth.physics.extract_features` on those images. The physics features
are computed once, not per step, and fed through the model's own
``physics.normalise`` and ``join``.

Reports test MSE (um^2), R^2 and the sign error (share of test frames with
|z| < 1 um whose predicted depth has the other sign), plus a Spearman probe:
per feature column, rho against z over the training frames with
|z| < 1.5 um, and the share of columns with |rho| > 0.3, for the paper's six
and for the two signed measures; and the sign error near focus of a logistic
regression of sign(z) on the physics features alone (paper, signed, or the
signed two only). Writes ``benchmarks/results/ablate_physics.json``
(``--probe-only``: the probes alone, to ``ablate_physics_probe.json``).

    nice -n 5 python benchmarks/ablate_physics.py --sets tune_spring tune_cross4 --steps 300
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

import microdepth
from microdepth.metrics import regression_metrics
from microdepth.models import create_model
from microdepth.physics import PhysicsBranch, extract_features
from microdepth.physics.focus import NUM_METRICS

CACHE_DIR = Path(__file__).resolve().parent / "results" / "cache"
RESULTS = Path(__file__).parent / "results" / "ablate_physics.json"
VARIANTS = (
    ("resnet18", {}),
    ("physics-resnet18", {"measures": "paper", "fusion": "concat"}),
    ("physics-resnet18", {"measures": "paper", "fusion": "mlp"}),
    ("physics-resnet18", {"measures": "signed", "fusion": "concat"}),
    ("physics-resnet18", {"measures": "signed", "fusion": "mlp"}),
)


def load(name: str, size: int) -> dict[str, torch.Tensor]:
    """Cached images, depths and raw features (paper and signed) of one split."""
    z = np.load(CACHE_DIR / f"{name}_s{size}.npz")
    images = torch.from_numpy(z["images"]).float()
    boxes = torch.from_numpy(z["boxes"])
    signed = torch.cat(
        [
            extract_features(images[i : i + 64, None], boxes=boxes[i : i + 64], measures="signed")
            for i in range(0, len(images), 64)
        ]
    )
    paper = torch.from_numpy(z["physics"]).float()
    return {
        "images": images[:, None],
        "depth": torch.from_numpy(z["depth_um"]).float(),
        "paper": paper,
        "signed": signed,
        "paper_check": (signed[..., :NUM_METRICS] - paper).abs().max(),
    }


def features(
    model: torch.nn.Module, images: torch.Tensor, raw: torch.Tensor | None
) -> torch.Tensor:
    m: object = model
    if raw is None:
        return model.forward_features(images)  # type: ignore[operator, no-any-return]
    deep = m.backbone.forward_features(images)  # type: ignore[attr-defined]
    return m.join(deep, m.physics.normalise(raw))  # type: ignore[attr-defined, no-any-return]


def run_one(
    name: str, kwargs: dict[str, str], train: dict, test: dict, args: argparse.Namespace
) -> dict[str, object]:
    torch.manual_seed(args.seed)
    model = create_model(name, image_size=args.size, **kwargs)
    measures = kwargs.get("measures")
    raw_tr = train[measures] if measures else None
    raw_te = test[measures] if measures else None
    if raw_tr is not None:
        model.physics.fit_normalisation(raw_tr)  # type: ignore[operator, union-attr]
    with torch.no_grad():
        model.head.bias[0] = float(train["depth"].mean())  # type: ignore[index, union-attr]
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    gen = torch.Generator().manual_seed(args.seed)
    n = len(train["depth"])
    t0 = time.perf_counter()
    model.train()
    for _ in range(args.steps):
        idx = torch.randint(0, n, (args.batch,), generator=gen)
        feats = features(model, train["images"][idx], None if raw_tr is None else raw_tr[idx])
        loss = torch.nn.functional.mse_loss(model.forward_head(feats), train["depth"][idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    seconds = time.perf_counter() - t0
    model.eval()
    preds = []
    with torch.no_grad():
        for i in range(0, len(test["depth"]), 100):
            sl = slice(i, i + 100)
            raw = None if raw_te is None else raw_te[sl]
            preds.append(model.forward_head(features(model, test["images"][sl], raw)))
    pred = torch.cat(preds).numpy().astype(np.float64)
    z = test["depth"].numpy().astype(np.float64)
    reg = regression_metrics(pred, z)
    near = np.abs(z) < 1.0
    sign_err = float(np.mean(np.sign(pred[near]) != np.sign(z[near])))
    label = name if not kwargs else f"{name} {kwargs['measures']}/{kwargs['fusion']}"
    row = {
        "model": label,
        "params": int(sum(p.numel() for p in model.parameters())),
        "test_mse_um2": float(reg["mse"]),
        "test_r2": float(reg["r2"]),
        "sign_error_near_focus": sign_err,
        "n_near_focus": int(near.sum()),
        "train_seconds": seconds,
    }
    print(json.dumps(row), flush=True)
    return row


def spearman_probe(train: dict, limit_um: float = 1.5) -> dict[str, float]:
    """Share of feature columns with |rho| > 0.3 against z near focus, per measure group."""
    z = train["depth"].numpy()
    near = np.abs(z) < limit_um
    raw = train["signed"].numpy()[near]  # (n, cells, 8): the paper's six, then the signed two
    rho = np.array(
        [
            [spearmanr(raw[:, c, k], z[near]).statistic for k in range(raw.shape[2])]
            for c in range(raw.shape[1])
        ]
    )
    rho = np.nan_to_num(rho)  # constant columns (always-empty cells) count as no correlation
    strong = np.abs(rho) > 0.3
    return {
        "n_frames": int(near.sum()),
        "paper_share_abs_rho_gt_0.3": float(strong[:, :NUM_METRICS].mean()),
        "signed_share_abs_rho_gt_0.3": float(strong[:, NUM_METRICS:].mean()),
        "paper_max_abs_rho": float(np.abs(rho[:, :NUM_METRICS]).max()),
        "signed_max_abs_rho": float(np.abs(rho[:, NUM_METRICS:]).max()),
    }


def sign_probe(train: dict, test: dict, columns: str, limit_um: float = 1.0) -> float:
    """Sign error on the test frames with |z| < limit of an L2 logistic regression of
    sign(z) on the standardised physics features alone (``columns``: ``paper``, ``signed``
    or ``odd``, the signed two only), fitted on the training frames with |z| < 1.5 um."""
    z_tr, z_te = train["depth"], test["depth"]
    near_tr, near_te = z_tr.abs() < 1.5, z_te.abs() < limit_um
    branch = PhysicsBranch(measures="paper" if columns == "paper" else "signed")
    raw = "paper" if columns == "paper" else "signed"
    branch.fit_normalisation(train[raw][near_tr])
    keep = slice(None) if columns != "odd" else slice(NUM_METRICS, None)
    x_tr = branch.normalise(train[raw][near_tr]).view(int(near_tr.sum()), -1, branch.num_metrics)
    x_te = branch.normalise(test[raw][near_te]).view(int(near_te.sum()), -1, branch.num_metrics)
    x_tr, x_te = x_tr[..., keep].flatten(1), x_te[..., keep].flatten(1)
    y = (z_tr[near_tr] > 0).float()
    w = torch.zeros(x_tr.shape[1] + 1, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=200, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        logits = x_tr @ w[:-1] + w[-1]
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, y)
        loss = loss + 1e-2 * (w[:-1] ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        pred = (x_te @ w[:-1] + w[-1]) > 0
    return float((pred != (z_te[near_te] > 0)).float().mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", nargs="+", default=["tune_spring", "tune_cross4"])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--probe-only", action="store_true", help="the feature probes, no training")
    args = p.parse_args()
    torch.set_num_threads(1)
    out: dict[str, object] = {
        "machine": platform.processor() or platform.machine(),
        "load_average_start": os.getloadavg(),
        "versions": {"microdepth": microdepth.__version__, "torch": torch.__version__},
        "config": vars(args),
        "sets": {},
    }
    for name in args.sets:
        train, test = load(f"{name}_train", args.size), load(f"{name}_test", args.size)
        print(name, "paper features recomputed, max |diff| =", float(train["paper_check"]))
        probe = spearman_probe(train)
        signs = {c: sign_probe(train, test, c) for c in ("paper", "signed", "odd")}
        probe["logistic_sign_error_near_focus"] = signs  # type: ignore[assignment]
        print(name, json.dumps(probe), flush=True)
        rows = [] if args.probe_only else [run_one(m, kw, train, test, args) for m, kw in VARIANTS]
        out["sets"][name] = {"spearman": probe, "models": rows}  # type: ignore[index]
    out["load_average_end"] = os.getloadavg()
    dest = RESULTS.with_name("ablate_physics_probe.json") if args.probe_only else RESULTS
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=2))
    print("wrote", dest)


if __name__ == "__main__":
    main()

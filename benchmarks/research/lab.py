"""Research trainer for the accuracy study: one run per call, results appended as JSON lines.

Frames come from the caches of `cache.py` (the project's frame -> image path
and raw physics features, computed once), so a run spends its time on the
network. Everything a recipe can vary is an option: backbone, input size,
optimizer, schedule, budget (epochs or seconds), target standardisation,
EMA, augmentation (`microdepth.augment`), physics fusion and its knock-outs.

    python benchmarks/research/lab.py --train tune_spring_train --test tune_spring_test \
        --size 112 --model resnet18 --opt adamw --lr 2e-3 --schedule cosine --seconds 600 \
        --ema 0.998 --aug all --tag pilot

Metrics: test MSE (um^2), R^2, the share of test frames with |z| < 1 um whose
predicted sign is wrong, seconds per epoch, the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from signed import signed_features
from torch import nn

from microdepth.augment import AugmentConfig, augment_batch
from microdepth.models import create_model
from microdepth.physics import extract_features, locate_robots
from microdepth.schedule import LRSchedule, ModelEMA, StepBudget, TimeBudget

CACHE_DIR = Path(__file__).resolve().parent.parent / "results" / "cache"
RESULTS = Path(__file__).resolve().parent.parent / "results" / "lab.jsonl"


@dataclass
class Data:
    images: torch.Tensor  # (N, 1, S, S)
    depth: torch.Tensor  # (N,)
    physics: torch.Tensor  # (N, P) raw, flattened
    extra: torch.Tensor | None  # (N, Q) extra (signed) features, raw


def load(name: str, size: int, raw: bool, extra: str | None) -> Data:
    z = np.load(CACHE_DIR / f"{name}_s{size}{'_raw' if raw else ''}.npz")
    ex = None
    if extra:
        ex = torch.from_numpy(np.load(CACHE_DIR / f"{name}_s{size}_{extra}.npy")).float()
    return Data(
        torch.from_numpy(z["images"])[:, None].contiguous(),
        torch.from_numpy(z["depth_um"]).float(),
        torch.from_numpy(z["physics"]).reshape(len(z["physics"]), -1).float(),
        ex,
    )


# --------------------------------------------------------------------------- models
class NarrowResNet(nn.Module):
    """A ResNet of BasicBlocks with chosen widths and depths (torchvision's blocks)."""

    def __init__(self, widths: tuple[int, ...], blocks: tuple[int, ...]) -> None:
        super().__init__()
        from torchvision.models.resnet import BasicBlock

        w0 = widths[0]
        self.stem = nn.Sequential(
            nn.Conv2d(1, w0, 7, 2, 3, bias=False), nn.BatchNorm2d(w0), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )  # fmt: skip
        layers: list[nn.Module] = []
        cin = w0
        for i, (w, n) in enumerate(zip(widths, blocks, strict=True)):
            stride = 1 if i == 0 else 2
            down = None
            if stride != 1 or cin != w:
                down = nn.Sequential(nn.Conv2d(cin, w, 1, stride, bias=False), nn.BatchNorm2d(w))
            layers.append(BasicBlock(cin, w, stride, down))
            layers += [BasicBlock(w, w) for _ in range(n - 1)]
            cin = w
        self.body = nn.Sequential(*layers)
        self.num_features = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - 0.45) / 0.25
        return self.body(self.stem(x)).mean((2, 3))


def make_backbone(name: str, size: int) -> tuple[nn.Module, int]:
    """(module mapping (B,1,S,S) -> (B,D), D)."""
    if name.startswith("nrn"):  # nrn-32-64-128-256-1-1-1-1
        parts = [int(v) for v in name.split("-")[1:]]
        k = len(parts) // 2
        net = NarrowResNet(tuple(parts[:k]), tuple(parts[k:]))
        return net, net.num_features
    model = create_model(name, image_size=size)
    model.head = nn.Identity()

    class Wrap(nn.Module):
        def __init__(self, m: nn.Module) -> None:
            super().__init__()
            self.m = m

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.m.forward_features(x)

    return Wrap(model), int(model.num_features)


class Fused(nn.Module):
    """Backbone features and physics features through one of several fusions."""

    def __init__(self, backbone: nn.Module, d: int, p: int, fusion: str, phys_dropout: float):
        super().__init__()
        self.backbone, self.fusion = backbone, fusion
        self.deep_head = nn.Linear(d, 1)
        self.drop = nn.Dropout(phys_dropout)
        if fusion == "concat":
            self.phys_head = nn.Linear(p, 1)
        elif fusion in ("mlp", "gate"):
            self.phys_mlp = nn.Sequential(
                nn.LayerNorm(p), nn.Linear(p, 256), nn.GELU(), nn.Linear(256, 128), nn.GELU()
            )
            self.phys_head = nn.Linear(128, 1)
            if fusion == "gate":
                self.gate = nn.Linear(128, d)
                nn.init.zeros_(self.gate.weight)
                nn.init.zeros_(self.gate.bias)
        elif fusion == "probe":  # physics alone through the MLP (no backbone)
            self.phys_mlp = nn.Sequential(
                nn.LayerNorm(p), nn.Linear(p, 256), nn.GELU(), nn.Linear(256, 128), nn.GELU()
            )
            self.phys_head = nn.Linear(128, 1)

    def physics_parameters(self) -> list[nn.Parameter]:
        mods = [getattr(self, n) for n in ("phys_head", "phys_mlp", "gate") if hasattr(self, n)]
        return [q for m in mods for q in m.parameters()]

    def forward(self, x: torch.Tensor, phys: torch.Tensor | None) -> torch.Tensor:
        if self.fusion == "probe":
            assert phys is not None
            return self.phys_head(self.phys_mlp(self.drop(phys))).squeeze(-1)
        deep = self.backbone(x)
        if self.fusion == "none" or phys is None:
            return self.deep_head(deep).squeeze(-1)
        phys = self.drop(phys)
        if self.fusion == "concat":
            return (self.deep_head(deep) + self.phys_head(phys)).squeeze(-1)
        h = self.phys_mlp(phys)
        if self.fusion == "gate":
            deep = deep * (1.0 + torch.tanh(self.gate(h)))
        return (self.deep_head(deep) + self.phys_head(h)).squeeze(-1)


# --------------------------------------------------------------------------- physics input
class PhysicsInput:
    """log1p (``log``) + standardisation fitted on the training set; ``zeros`` knocks out."""

    def __init__(self, train_raw: torch.Tensor, mode: str, *, log: bool = True) -> None:
        self.log = log
        flat = self._pre(train_raw).double()
        self.mean = flat.mean(0).float()
        std = flat.std(0, unbiased=False)
        self.std = torch.where(std > 1e-6, std, torch.ones_like(std)).float()
        self.mode = mode

    def _pre(self, raw: torch.Tensor) -> torch.Tensor:
        return torch.log1p(raw.clamp(min=0)) if self.log else raw

    def __call__(self, raw: torch.Tensor) -> torch.Tensor:
        x = (self._pre(raw) - self.mean) / self.std
        return torch.zeros_like(x) if self.mode == "zeros" else x


def physics_of(images: torch.Tensor) -> torch.Tensor:
    return physics_and_signed(images, False)[0]


def physics_and_signed(
    images: torch.Tensor, signed: bool
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Paper features (B, 312) and, with ``signed``, the signed ones (B, 156) of a batch."""
    boxes, _ = locate_robots(images[:, 0])
    paper = extract_features(images, "adaptive", boxes=boxes).reshape(len(images), -1)
    extra = None
    if signed:
        extra = torch.from_numpy(signed_features(images[:, 0].numpy(), boxes.numpy()))
    return paper, extra


# --------------------------------------------------------------------------- run
def parse_aug(spec: str, noise_dn: float) -> AugmentConfig | None:
    if spec == "none":
        return None
    parts = set(spec.split(",")) if spec != "all" else {"geo", "shift", "photo", "noise"}
    return AugmentConfig(
        flips="geo" in parts,
        rot90="geo" in parts,
        shift_px=4 if "shift" in parts else 0,
        gain=(0.85, 1.15) if "photo" in parts else (1.0, 1.0),
        offset=0.02 if "photo" in parts else 0.0,
        gamma=(0.9, 1.1) if "photo" in parts else (1.0, 1.0),
        noise_std=(0.0, noise_dn / 255.0) if "noise" in parts else (0.0, 0.0),
        noise_p=0.5 if "noise" in parts else 0.0,
    )


def evaluate(model: nn.Module, data: Data, pin: PhysicsInput | None, mu: float, sd: float,
             extra_in: PhysicsInput | None) -> np.ndarray:  # fmt: skip
    model.eval()
    preds = []
    with torch.no_grad():
        for i in range(0, len(data.depth), 100):
            x = data.images[i : i + 100]
            ph = phys_input(data, slice(i, i + 100), pin, extra_in)
            preds.append(model(x, ph) * sd + mu)
    model.train()
    return torch.cat(preds).numpy().astype(np.float64)


def phys_input(
    data: Data,
    idx: object,
    pin: PhysicsInput | None,
    extra_in: PhysicsInput | None,
    raw: torch.Tensor | None = None,
    raw_extra: torch.Tensor | None = None,
) -> torch.Tensor | None:
    parts = []
    if pin is not None:
        parts.append(pin(data.physics[idx] if raw is None else raw))
    if extra_in is not None and data.extra is not None:
        parts.append(extra_in(data.extra[idx] if raw_extra is None else raw_extra))
    return torch.cat(parts, 1) if parts else None


def metrics(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    err = pred - true
    near = np.abs(true) < 1.0
    wrong = np.sign(pred[near]) != np.sign(true[near])
    return {
        "mse": float(np.mean(err**2)),
        "r2": float(1 - np.mean(err**2) / np.var(true)),
        "sign_wrong_near": float(wrong.mean()) if near.any() else float("nan"),
        "n_near": int(near.sum()),
        "max_abs_err": float(np.abs(err).max()),
    }


def run(a: argparse.Namespace) -> dict[str, object]:
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    train = load(a.train, a.size, a.raw, a.extra)
    test = load(a.test, a.size, a.raw, a.extra)
    use_phys = a.fusion != "none" and a.measures in ("paper", "paper+extra")
    use_extra = a.fusion != "none" and a.measures in ("extra", "paper+extra")
    if a.phys_mode == "noise":  # 312 inputs of the same scale that carry nothing, fixed per frame
        g = torch.Generator().manual_seed(10_000 + a.seed)
        for dset in (train, test):
            dset.physics = torch.expm1(torch.randn(dset.physics.shape, generator=g).abs() * 3)
    pin = PhysicsInput(train.physics, a.phys_mode) if use_phys else None
    ein = None
    if use_extra and train.extra is not None:  # signed features: no log1p
        ein = PhysicsInput(train.extra, "real", log=False)
    p_dim = (train.physics.shape[1] if use_phys else 0) + (
        train.extra.shape[1] if use_extra and train.extra is not None else 0
    )
    backbone, d = make_backbone(a.model, a.size)
    model = Fused(backbone, d, p_dim, a.fusion, a.phys_dropout)
    mu, sd = (float(train.depth.mean()), float(train.depth.std())) if a.standardise else (0.0, 1.0)
    phys_params = model.physics_parameters()
    ids = {id(q) for q in phys_params}
    groups = [{"params": [q for q in model.parameters() if id(q) not in ids], "lr": a.lr}]
    if phys_params:
        groups.append({"params": phys_params, "lr": a.lr * a.phys_lr_mult})
    if a.freeze_backbone:
        for q in model.backbone.parameters():
            q.requires_grad_(False)
    opt_cls = torch.optim.AdamW if a.opt == "adamw" else torch.optim.Adam
    opt = opt_cls(groups, lr=a.lr, weight_decay=a.wd)
    n = len(train.depth)
    steps_per_epoch = math.ceil(n / a.batch) if not a.drop_last else n // a.batch
    budget: TimeBudget | StepBudget
    if a.cpu_seconds:  # CPU time of this process: comparable between runs on a shared machine
        budget = TimeBudget(a.cpu_seconds, clock=time.process_time)
    elif a.seconds:
        budget = TimeBudget(a.seconds)
    else:
        budget = StepBudget(a.epochs * steps_per_epoch)
    sched = LRSchedule(opt, budget, warmup=a.warmup, start=0.01) if a.schedule == "cosine" else None
    ema = ModelEMA(model, a.ema) if a.ema > 0 else None
    aug = parse_aug(a.aug, a.noise_dn)
    gen = torch.Generator().manual_seed(a.seed)
    load0, cpu0, t_start = os.getloadavg()[0], time.process_time(), time.perf_counter()
    if isinstance(budget, TimeBudget):
        budget.start()
    step, epoch, t_phys = 0, 0, 0.0
    epoch_times: list[float] = []
    y_all = (train.depth - mu) / sd
    while True:
        te = time.perf_counter()
        order = torch.randperm(n, generator=gen)
        for i in range(0, n if not a.drop_last else n - a.batch + 1, a.batch):
            idx = order[i : i + a.batch]
            x = train.images[idx]
            raw, raw_extra = None, None
            if aug is not None:
                x = augment_batch(x, gen, aug)
            if (pin is not None or ein is not None) and a.phys_aug == "recompute":
                tp = time.perf_counter()
                raw, raw_extra = physics_and_signed(x, ein is not None)
                t_phys += time.perf_counter() - tp
            ph = phys_input(train, idx, pin, ein, raw, raw_extra)
            if sched is not None:
                sched.step()
            loss = nn.functional.mse_loss(model(x, ph), y_all[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if ema is not None:
                ema.update(model)
            step += 1
            if budget.done(step):
                break
        epoch += 1
        epoch_times.append(time.perf_counter() - te)
        if budget.done(step) or (isinstance(budget, StepBudget) and epoch >= a.epochs):
            break
    train_s = time.perf_counter() - t_start
    cpu_s = time.process_time() - cpu0
    load1 = os.getloadavg()[0]
    true = test.depth.numpy().astype(np.float64)
    res: dict[str, object] = {k: v for k, v in vars(a).items()}
    res.update(
        steps=step, epochs_done=epoch, train_s=round(train_s, 1), cpu_s=round(cpu_s, 1),
        s_per_epoch=round(float(np.median(epoch_times[:-1] or epoch_times)), 2),
        physics_s=round(t_phys, 1), load_before=load0, load_after=load1,
        params=sum(q.numel() for q in model.parameters()),
    )  # fmt: skip
    res["raw"] = metrics(evaluate(model, test, pin, mu, sd, ein), true)
    res["train_fit"] = metrics(
        evaluate(ema.module if ema is not None else model, train, pin, mu, sd, ein),
        train.depth.numpy().astype(np.float64),
    )
    if ema is not None:
        res["ema_m"] = metrics(evaluate(ema.module, test, pin, mu, sd, ein), true)
    final = res["ema_m"] if ema is not None else res["raw"]
    res["final"] = final
    best = ema.module if ema is not None else model
    if a.save_pred:
        np.save(a.save_pred, evaluate(best, test, pin, mu, sd, ein))
    if a.save_features:  # the backbone's pooled features of the final weights, no augmentation
        best.eval()
        with torch.no_grad():
            feats = {
                k: torch.cat(
                    [best.backbone(d.images[i : i + 100]) for i in range(0, len(d.depth), 100)]
                )
                for k, d in (("train", train), ("test", test))
            }
        np.savez(a.save_features, train=feats["train"].numpy(), test=feats["test"].numpy(),
                 pred=evaluate(best, test, pin, mu, sd, ein))  # fmt: skip
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--train", required=True)
    p.add_argument("--test", required=True)
    p.add_argument("--size", type=int, default=112)
    p.add_argument("--raw", action="store_true", help="frames without the ROI preprocessing")
    p.add_argument("--model", default="resnet18")
    p.add_argument("--fusion", default="none", choices=["none", "concat", "mlp", "gate", "probe"])
    p.add_argument("--measures", default="paper", choices=["paper", "extra", "paper+extra"])
    p.add_argument(
        "--extra", default=None, help="name of an extra feature cache (<name>_s<S>_X.npy)"
    )
    p.add_argument("--phys-mode", default="real", choices=["real", "zeros", "noise"])
    p.add_argument("--phys-aug", default="cached", choices=["cached", "recompute"])
    p.add_argument("--phys-lr-mult", type=float, default=1.0)
    p.add_argument("--phys-dropout", type=float, default=0.0)
    p.add_argument("--freeze-backbone", action="store_true")
    p.add_argument("--opt", default="adam", choices=["adam", "adamw"])
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--wd", type=float, default=0.0)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--drop-last", action="store_true")
    p.add_argument("--schedule", default="const", choices=["const", "cosine"])
    p.add_argument("--warmup", type=float, default=0.05)
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--seconds", type=float, default=0.0, help="time budget; overrides epochs")
    p.add_argument("--cpu-seconds", type=float, default=0.0, help="CPU-time budget; overrides")
    p.add_argument("--standardise", action="store_true")
    p.add_argument("--ema", type=float, default=0.0)
    p.add_argument("--aug", default="none", help="none | all | comma list of geo,shift,photo,noise")
    p.add_argument("--noise-dn", type=float, default=1.5, help="largest added noise, DN at input")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--tag", default="")
    p.add_argument("--save-pred", default=None)
    p.add_argument("--save-features", default=None, help="npz of the final backbone features")
    a = p.parse_args()
    res = run(a)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    with RESULTS.open("a") as f:
        f.write(json.dumps(res) + "\n")
    fin = res["final"]
    assert isinstance(fin, dict)
    print(
        f"{a.tag} {a.model} s{a.size} {a.fusion}: mse {fin['mse']:.4f} r2 {fin['r2']:.4f} "
        f"sign {fin['sign_wrong_near']:.3f} | raw {res['raw']['mse']:.4f} "  # type: ignore[index]
        f"train {res['train_fit']['mse']:.4f} | "  # type: ignore[index]
        f"{res['epochs_done']} ep, {res['s_per_epoch']} s/ep, load {res['load_before']:.1f}"
        f"->{res['load_after']:.1f}"
    )


if __name__ == "__main__":
    main()

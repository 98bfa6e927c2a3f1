"""What the physics features say about z: Spearman correlations and ridge probes.

For each dataset pair (train, test) of cached features: the Spearman
correlation with z and with |z| of each measure averaged over the 36 fine
cells (the robot box), for the paper's six measures (log1p) and the signed
prototypes of `signed.py`; then ridge regressions of z (and |z|) on the
paper's 312 features, the 156 signed ones and both, fitted on the training
frames with the penalty chosen by 5-fold cross-validation on them, scored on
the test frames (MSE um^2, R^2, sign wrong for |z| < 1 um).

    python benchmarks/research/probe.py tune_spring tune_cross4 tune_dumbbell --size 112
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from microdepth.physics.focus import METRICS

CACHE_DIR = Path(__file__).resolve().parent.parent / "results" / "cache"
SIGNED = ("contrast", "curv_sign", "curv_corr")


def load(name: str, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z = np.load(CACHE_DIR / f"{name}_s{size}.npz")
    paper = np.log1p(np.clip(z["physics"].reshape(len(z["physics"]), -1), 0, None))
    signed = np.load(CACHE_DIR / f"{name}_s{size}_signed.npy")
    return paper, signed, z["depth_um"].astype(np.float64)


def box_means(paper: np.ndarray, signed: np.ndarray) -> dict[str, np.ndarray]:
    p = paper.reshape(len(paper), 52, 6)[:, :36].mean(1)
    s = signed.reshape(len(signed), 52, 3)[:, :36].mean(1)
    out = {m: p[:, i] for i, m in enumerate(METRICS)}
    out.update({m: s[:, i] for i, m in enumerate(SIGNED)})
    return out


def _fit(x: np.ndarray, y: np.ndarray, alpha: float) -> tuple[np.ndarray, float]:
    xm, ym = x.mean(0), y.mean()
    xc = x - xm
    w = np.linalg.solve(xc.T @ xc + alpha * np.eye(x.shape[1]), xc.T @ (y - ym))
    return w, float(ym - xm @ w)


def ridge(xtr: np.ndarray, ytr: np.ndarray, xte: np.ndarray, yte: np.ndarray, zte: np.ndarray):
    """Ridge on standardised features, penalty by 5-fold CV on the training frames."""
    mu, sd = xtr.mean(0), xtr.std(0)
    sd = np.where(sd > 1e-9, sd, 1.0)
    xtr, xte = (xtr - mu) / sd, (xte - mu) / sd
    folds = np.arange(len(ytr)) % 5
    best = (np.inf, 1.0)
    for alpha in np.logspace(-3, 4, 15):
        err = 0.0
        for k in range(5):
            w, b = _fit(xtr[folds != k], ytr[folds != k], alpha)
            err += float(np.sum((xtr[folds == k] @ w + b - ytr[folds == k]) ** 2))
        best = min(best, (err, float(alpha)))
    w, b = _fit(xtr, ytr, best[1])
    pred = xte @ w + b
    mse = float(np.mean((pred - yte) ** 2))
    near = np.abs(zte) < 1
    sign = float(np.mean(np.sign(pred[near]) != np.sign(zte[near])))
    return {"mse": mse, "r2": 1 - mse / float(np.var(yte)), "sign_wrong_near": sign,
            "alpha": best[1]}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("robots", nargs="+")
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument(
        "--json",
        type=Path,
        default=Path(__file__).resolve().parent.parent / "results" / "probe.json",
    )
    a = ap.parse_args()
    report = {}
    for robot in a.robots:
        ptr, str_, ztr = load(f"{robot}_train", a.size)
        pte, ste, zte = load(f"{robot}_test", a.size)
        corr = {}
        for m, v in box_means(ptr, str_).items():
            rz = float(spearmanr(v, ztr).statistic)
            ra = float(spearmanr(v, np.abs(ztr)).statistic)
            near = np.abs(ztr) < 1.5
            rn = float(spearmanr(v[near], ztr[near]).statistic)
            corr[m] = {"rho_z": round(rz, 3), "rho_absz": round(ra, 3), "rho_z_near": round(rn, 3)}
        probes = {}
        for label, xtr, xte in (
            ("paper", ptr, pte),
            ("signed", str_, ste),
            ("paper+signed", np.hstack([ptr, str_]), np.hstack([pte, ste])),
        ):
            probes[f"{label}->z"] = ridge(xtr, ztr, xte, zte, zte)
            probes[f"{label}->|z|"] = ridge(xtr, np.abs(ztr), xte, np.abs(zte), zte)
        report[robot] = {"spearman": corr, "ridge": probes}
        print(robot)
        for m, c in corr.items():
            print(f"  {m:14s} rho(z) {c['rho_z']:+.2f}  rho(|z|) {c['rho_absz']:+.2f}  "
                  f"rho(z, |z|<1.5) {c['rho_z_near']:+.2f}")  # fmt: skip
        for k, v in probes.items():
            print(
                f"  ridge {k:18s} mse {v['mse']:.3f} r2 {v['r2']:.3f} "
                f"sign {v['sign_wrong_near']:.3f}"
            )
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()

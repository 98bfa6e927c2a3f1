"""Frozen-backbone probes: does a trained backbone's head gain from the physics features?

Reads the pooled features that `lab.py --save-features` wrote for a plain
(no physics) model, and fits ridge heads (penalty by 5-fold CV on the
training frames) on the backbone features alone and with the paper's 312
physics features, the 156 signed ones of `signed.py`, both, or 312 columns
of noise; scores them on the test frames next to the model's own head.

    python benchmarks/research/frozen.py data/feats/F1.npz tune_spring --size 112
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from probe import ridge

CACHE_DIR = Path(__file__).resolve().parent.parent / "results" / "cache"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("features", type=Path)
    ap.add_argument("robot")
    ap.add_argument("--size", type=int, default=112)
    a = ap.parse_args()
    f = np.load(a.features)
    out = {}
    tr = np.load(CACHE_DIR / f"{a.robot}_train_s{a.size}.npz")
    te = np.load(CACHE_DIR / f"{a.robot}_test_s{a.size}.npz")
    ztr, zte = tr["depth_um"].astype(np.float64), te["depth_um"].astype(np.float64)
    err = f["pred"] - zte
    near = np.abs(zte) < 1
    out["own head"] = {
        "mse": float(np.mean(err**2)),
        "sign_wrong_near": float(np.mean(np.sign(f["pred"][near]) != np.sign(zte[near]))),
    }

    def phys(d: np.lib.npyio.NpzFile) -> np.ndarray:
        return np.log1p(np.clip(d["physics"].reshape(len(d["physics"]), -1), 0, None))

    signed_tr = np.load(CACHE_DIR / f"{a.robot}_train_s{a.size}_signed.npy")
    signed_te = np.load(CACHE_DIR / f"{a.robot}_test_s{a.size}_signed.npy")
    rng = np.random.default_rng(0)
    sets = {
        "deep": (f["train"], f["test"]),
        "deep+paper": (np.hstack([f["train"], phys(tr)]), np.hstack([f["test"], phys(te)])),
        "deep+signed": (np.hstack([f["train"], signed_tr]), np.hstack([f["test"], signed_te])),
        "deep+paper+signed": (
            np.hstack([f["train"], phys(tr), signed_tr]),
            np.hstack([f["test"], phys(te), signed_te]),
        ),
        "deep+noise312": (
            np.hstack([f["train"], rng.standard_normal((len(ztr), 312))]),
            np.hstack([f["test"], rng.standard_normal((len(zte), 312))]),
        ),
    }
    for name, (xtr, xte) in sets.items():
        out[name] = ridge(xtr, ztr, xte, zte, zte)
    for k, v in out.items():
        print(f"{k:20s} mse {v['mse']:.4f} sign {v['sign_wrong_near']:.3f}")
    path = a.features.with_suffix(".frozen.json")
    path.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

"""Make docs/figures/simulator_real_vs_sim.png: real OTMR frames beside simulated springs.

python docs/make_simulator_figure.py
"""

from __future__ import annotations

from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from microdepth.simulate import render_scan

HERE = Path(__file__).resolve().parent
REAL_DIR = HERE.parents[1] / "shared" / "data" / "otmr_frames"
OUT = HERE / "figures" / "simulator_real_vs_sim.png"
DEPTHS_UM = (-5.0, -3.0, -1.5, 0.0, 1.5, 3.0)


def main() -> None:
    real = sorted(REAL_DIR.glob("*.jpg"))
    scan = render_scan("spring", DEPTHS_UM, seed=1, size=256)
    fig, axes = plt.subplots(2, 6, figsize=(15, 5.6))
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, path in zip(axes[0], real, strict=False):
        ax.imshow(cv2.imread(str(path))[..., 0], cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"real {path.stem}", fontsize=9)
    for ax, img, z in zip(axes[1], scan.images, DEPTHS_UM, strict=True):
        ax.imshow(img, cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"simulated spring, z = {z:+.1f} um", fontsize=9)
    fig.suptitle("OTMR robot 16 (top) and the simulator's spring robot, fast preset (bottom)")
    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=80)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()

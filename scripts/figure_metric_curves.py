"""Training curves of a recipe run logged with ``logger.backend=csv`` (one panel per scalar).

Usage:
    python scripts/figure_metric_curves.py results/<run> [--out results/<run>/curves.png]

Reads ``<run>/logs/<exp>/scalars/<group>/<name>.csv`` (TorchRL's ``CSVLogger`` layout: ``step,value`` rows).
For wandb runs, the same curves are in the wandb run (``wandb sync`` the offline folder to see them).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def load_scalars(run: Path) -> dict[str, np.ndarray]:
    files = sorted(run.glob("logs/*/scalars/**/*.csv"))
    if not files:
        raise SystemExit(f"no CSV scalars under {run}/logs: run the recipe with logger.backend=csv")
    curves = {}
    for f in files:
        data = np.loadtxt(f, delimiter=",", ndmin=2)
        if data.size:
            curves[f"{f.parent.name}/{f.stem}"] = data
    return curves


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the recipe's output_dir, e.g. results/pinch-cpu-seed0")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    curves = load_scalars(args.run)
    cols = 4
    rows = math.ceil(len(curves) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    for ax, (name, data) in zip(axes.flat, curves.items(), strict=False):
        ax.plot(data[:, 0], data[:, 1], marker="o", ms=2)
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("update", fontsize=7)
        ax.tick_params(labelsize=7)
        if name.endswith(("loss_rec", "loss_embedding", "embedding_mse")) and (data[:, 1] > 0).all():
            ax.set_yscale("log")
    for ax in list(axes.flat)[len(curves):]:
        ax.set_axis_off()
    fig.tight_layout()
    out = args.out or args.run / "curves.png"
    fig.savefig(out, dpi=110)
    print(f"wrote {out} ({len(curves)} curves)")


if __name__ == "__main__":
    main()

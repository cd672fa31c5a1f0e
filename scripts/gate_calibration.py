"""Is the stop gate's predicted gain worth trusting? Predicted gain against the true change of the cost.

For evaluations run with the gain logged and the gate open (``planning.stop_margin=-inf``), one panel per
file: every decision of every episode as a point, x = the model's predicted gain of the chosen action (the
objective's unit), y = the true fraction of the episode's No-op cost that the step removed (above 0: the
step helped). First steps are drawn apart from later ones. Vertical lines: the gate at 0 and, where the
evaluation recorded it, ``planning.stop_margin=auto`` (the model's one-step error norm). A gate is worth
having where the points right of its line sit above 0.

    deformnet-rl evaluate checkpoint=<run>/checkpoint.pt planning.stop_margin=-inf evaluation.goal_split=train
    python scripts/gate_calibration.py <run>/evaluate/metrics.json [...] --out gate_calibration.png
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from deformnet_rl.scoring import cost_metric_name, cost_source, cost_trace


def decisions(entry: dict, metrics: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(gain, removed, first)`` per executed decision: the predicted gain, the true cost removed by the
    step as a fraction of the episode's start cost, and whether it was the episode's first step."""
    name = cost_metric_name(metrics)
    gains, removed, first = [], [], []
    for i, ep in enumerate(entry["episodes"]):
        if ep.get("predicted_gain") is None:
            raise ValueError(f"episodes[{i}]: no 'predicted_gain'; evaluate with planning.stop_margin=-inf")
        cost = cost_trace(ep, name, f"episodes[{i}]")
        start = cost[0] if cost[0] > 0 else 1.0
        for k, gain in enumerate(ep["predicted_gain"][: len(cost) - 1]):
            gains.append(gain)
            removed.append((cost[k] - cost[k + 1]) / start)
            first.append(k == 0)
    return np.asarray(gains), np.asarray(removed), np.asarray(first, dtype=bool)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+", type=Path, help="metrics.json files evaluated with stop_margin=-inf")
    parser.add_argument("--labels", nargs="*", default=None, help="one panel title per file (default: its folder)")
    parser.add_argument("--method", default=None, help="the method to plot (default: each file's first)")
    parser.add_argument("--cols", type=int, default=4, help="panels per row")
    parser.add_argument("--out", type=Path, default=Path("gate_calibration.png"))
    args = parser.parse_args()
    if args.labels and len(args.labels) != len(args.files):
        raise SystemExit(f"--labels: {len(args.labels)} labels for {len(args.files)} files")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if args.cols < 1:
        raise SystemExit(f"--cols: expected a positive number of panels per row, got {args.cols}")
    cols = min(len(args.files), args.cols)
    rows = -(-len(args.files) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.0 * rows), squeeze=False)
    for ax in axes.flat[len(args.files):]:
        ax.set_axis_off()
    for n, (path, ax) in enumerate(zip(args.files, axes.flat, strict=False)):
        methods = json.loads(path.read_text())["methods"]
        method = args.method or next(iter(methods))
        if method not in methods:
            raise SystemExit(f"{path}: no method {method!r}; it has {sorted(methods)}")
        entry = methods[method]
        name = (entry.get("reduction") or {}).get("cost_metric")
        if name is None:
            raise SystemExit(f"{path}: {method!r} has no 'reduction' entry naming its cost metric")
        try:
            gain, removed, first = decisions(entry, [cost_source(name)])
        except ValueError as err:
            raise SystemExit(f"{path}: {err}") from None
        ax.axhline(0, color="0.5", lw=0.8)
        ax.axvline(0, color="k", ls="--", lw=0.8, label="gate 0")
        auto = (entry.get("gate") or {}).get("one_step_error_norm")
        if auto is not None:
            ax.axvline(auto, color="C3", ls="--", lw=1.0, label=f"auto {auto:.2f}")
        ax.scatter(gain[first], removed[first], s=14, c="C0", label="first step")
        ax.scatter(gain[~first], removed[~first], s=10, c="C1", marker="x", label="later steps")
        title = args.labels[n] if args.labels else path.parent.parent.name + "/" + path.parent.name
        ax.set_title(f"{title} ({len(entry['episodes'])} ep.)", fontsize=9)
        ax.set_xlabel("predicted gain", fontsize=8)
        ax.set_ylabel(f"{name} removed / start cost", fontsize=8)
        ax.legend(fontsize=6)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

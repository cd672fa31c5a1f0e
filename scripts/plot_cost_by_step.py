"""Cost after each step, divided by the No-op cost, for one method of several evaluated runs, in one figure.

Each ``metrics.json`` (of a recipe run or of ``deformnet-rl evaluate``) holds, per episode, the metrics at the
start and after every step (``"per_step"``); this draws ``mean cost after step k / mean No-op cost`` of the
chosen method for each file, in the cost its results table was scored by (CD, else D2CD, else 1 - SIoU).

Usage::

    python scripts/plot_cost_by_step.py results/pinch-cpu_long-seed0/metrics.json \
        results/pile-cpu_long-seed0/evaluate/metrics.json --labels Pinch Pile --out cost_by_step.png
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from deformnet_rl.scoring import cost_metric_name, cost_source, step_ratios  # noqa: E402


def _task_metrics(entry: dict) -> list[str]:
    """The task's cost as the table scored it (``"reduction"``'s ``cost_metric``, e.g. ``"1 - soft_iou"``)."""
    name = (entry.get("reduction") or {}).get("cost_metric")
    if name is None:
        raise SystemExit("metrics.json: the method has no 'reduction' entry naming its cost metric")
    return [cost_source(name)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+", type=Path, help="metrics.json files with per-step traces")
    parser.add_argument("--labels", nargs="+", default=None, help="one label per file (default: the folder)")
    parser.add_argument("--method", default=None, help="the method to draw (default: each file's first)")
    parser.add_argument("--out", type=Path, default=Path("cost_by_step.png"))
    args = parser.parse_args()
    labels = args.labels or [f.parent.name for f in args.files]
    if len(labels) != len(args.files):
        raise SystemExit(f"--labels: expected {len(args.files)} labels, got {len(labels)}")
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    ax.axhline(1.0, color="0.5", linestyle="--", label="No-op")
    for path, label in zip(args.files, labels, strict=True):
        methods = json.loads(path.read_text())["methods"]
        method = args.method or next(iter(methods))
        if method not in methods or "No-op" not in methods:
            raise SystemExit(f"{path}: no {method!r} or 'No-op' method; it has {sorted(methods)}")
        episodes = methods[method]["episodes"]
        if not all("per_step" in ep for ep in episodes):
            raise SystemExit(f"{path}: the episodes have no 'per_step' traces (evaluated before they were "
                             "recorded); re-run `deformnet-rl evaluate checkpoint=...`")
        metrics = _task_metrics(methods[method])
        steps = max(len(ep["per_step"][metrics[0]]) for ep in episodes) - 1
        ratios = step_ratios({method: methods[method], "No-op": methods["No-op"]}, metrics, steps)[method]
        ax.plot(range(steps + 1), ratios, marker="o",
                label=f"{label} ({cost_metric_name(metrics)}, {len(episodes)} episodes)")
        print(f"{label}: {method} cost / No-op at the start and after each step: "
              + ", ".join(f"{r:.2f}" for r in ratios))
    ax.set_xlabel("step")
    ax.set_ylabel("mean cost / No-op cost")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

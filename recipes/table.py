"""``deformnet-rl table``: every (task, method, seed) cell as its own run, then the paper's Table I.

    deformnet-rl table tasks=[synthetic_poke] methods=[deformnet,nerf_dy] seeds=[0,1,2] preset=cpu \\
        output_dir=results/table [key=value ...]

Each cell runs its method's recipe in a subprocess (``python -m deformnet_recipes.<method>.<method>``) in
``output_dir/<task>/<method>/seed<seed>/`` with ``resume=true``, its output in ``log.txt`` there. A cell
with a ``metrics.json`` is finished and not run again, so a killed table resumes where it stopped (the
cell that was running resumes from its own checkpoint). Other ``key=value`` arguments go to every cell.

Rows: each method, and the **No-op** and **Random** rows (and the oracle where the task has one) that
every cell evaluates on the same goals and seeds, taken from the first method's cells. A number is the
mean over seeds of each seed's mean over its episodes, ± the std over seeds (0 for one seed), in the
paper's units (CD and EMD x100). A crashed cell is reported as failed with its log, never dropped.
Writes ``table.md`` (tasks as column groups, as Table I), ``table.csv`` (``task,method,metric,mean,std,n``,
``n`` = seeds) and ``table.png``.
"""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml
from omegaconf import OmegaConf

from deformnet_rl.scoring import short_name

__all__ = ["METHODS", "main", "parse_arguments", "run_table", "write_table"]

# method name -> recipe package (deformnet_recipes.<package>.<package> is its hydra main)
METHODS = {"deformnet": "deformnet", "nerf_dy": "nerf_dy", "ppo": "ppo", "nerf_rl": "nerf_rl",
           "dreamer_v2": "dreamer_v2"}
_TASK_DIR = Path(__file__).parent / "deformnet" / "task"


def _tasks() -> list[str]:
    return sorted(p.stem for p in _TASK_DIR.glob("*.yaml"))


def _as_list(value, key: str) -> list:
    parsed = yaml.safe_load(value) if isinstance(value, str) else value
    if not isinstance(parsed, list):
        parsed = [parsed]
    if not parsed:
        raise ValueError(f"{key}: expected a non-empty list, e.g. {key}=[a,b], got {value!r}")
    return parsed


def parse_arguments(argv: list[str]) -> dict:
    """``tasks=[..] methods=[..] seeds=[..] preset=.. output_dir=..`` plus overrides for every cell.

    Raises:
        ValueError: a missing or empty list, an unknown task or method, a non-integer seed, or an argument
            that is not ``key=value`` (checked before any cell runs).
    """
    args = {"preset": "cpu", "output_dir": "results/table", "overrides": []}
    for item in argv:
        if "=" not in item:
            raise ValueError(f"argument {item!r}: expected key=value")
        key, value = item.split("=", 1)
        if key in ("tasks", "methods", "seeds"):
            args[key] = _as_list(value, key)
        elif key in ("preset", "output_dir"):
            args[key] = value
        elif key in ("task", "method", "seed"):
            raise ValueError(f"{key}=...: the table takes lists, {key}s=[...]")
        else:
            args["overrides"].append(item)
    for key in ("tasks", "methods", "seeds"):
        if key not in args:
            raise ValueError(f"{key}=[...] is required (e.g. tasks=[synthetic_poke] methods=[deformnet,nerf_dy] "
                             "seeds=[0,1,2])")
    unknown = [t for t in args["tasks"] if t not in _tasks()]
    if unknown:
        raise ValueError(f"tasks: unknown {unknown}; expected some of {_tasks()}")
    for method in args["methods"]:
        if method not in METHODS:
            raise ValueError(f"methods: unknown {method!r}; available: {sorted(METHODS)} (No-op and Random rows come "
                             "with every cell)")
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in args["seeds"]):
        raise ValueError(f"seeds: expected integers, got {args['seeds']}")
    if len(set(args["seeds"])) != len(args["seeds"]):
        raise ValueError(f"seeds: repeated values in {args['seeds']}")
    presets = sorted(p.stem for p in (_TASK_DIR.parent / "preset").glob("*.yaml"))
    if args["preset"] not in presets:
        raise ValueError(f"preset: unknown {args['preset']!r}; expected one of {presets}")
    return args


def _cell_dir(output_dir: Path, task: str, method: str, seed: int) -> Path:
    return output_dir / task / method / f"seed{seed}"


def run_cell(output_dir: Path, task: str, method: str, seed: int, preset: str, overrides: list[str]) -> dict:
    """Run one cell unless it is finished; returns ``{"status": "done" | "failed", "dir", "log"}``."""
    cell = _cell_dir(output_dir, task, method, seed)
    log = cell / "log.txt"
    if (cell / "metrics.json").exists():
        return {"status": "done", "dir": cell, "log": log, "ran": False}
    cell.mkdir(parents=True, exist_ok=True)
    package = METHODS[method]
    command = [sys.executable, "-m", f"deformnet_recipes.{package}.{package}", f"task={task}", f"preset={preset}",
               f"seed={seed}", f"output_dir={cell}", "resume=true", *overrides]
    with open(log, "a") as out:
        out.write("$ " + " ".join(command) + "\n")
        out.flush()
        rc = subprocess.call(command, stdout=out, stderr=subprocess.STDOUT)
    ok = rc == 0 and (cell / "metrics.json").exists()
    return {"status": "done" if ok else "failed", "dir": cell, "log": log, "ran": True, "returncode": rc}


def _episode_means(methods: dict, metric: str, scale: float) -> dict[str, float]:
    return {name: float(np.mean([ep[metric] for ep in entry["episodes"]])) * scale for name, entry in methods.items()}


def write_table(output_dir: Path, tasks: list[str], methods: list[str], seeds: list[int], cells: dict) -> dict:
    """Aggregate the cells into ``table.md``, ``table.csv`` and ``table.png`` under ``output_dir``.

    ``cells[(task, method, seed)]`` is :func:`run_cell`'s result. Returns ``{(task, row, metric): (mean, std,
    n)}`` and the failed cells under ``"failed"``.
    """
    rows: dict = {}  # (task, row) -> metric -> list over seeds
    order: list[str] = []
    failed = []
    task_metrics: dict[str, list[str]] = {}
    episodes_per_seed: dict[str, set] = {}
    for task in tasks:
        for m_index, method in enumerate(methods):
            for seed in seeds:
                cell = cells[(task, method, seed)]
                if cell["status"] != "done":
                    failed.append((task, method, seed, cell["log"]))
                    continue
                payload = json.loads((cell["dir"] / "metrics.json").read_text())
                cfg = OmegaConf.load(cell["dir"] / "hydra" / ".hydra" / "config.yaml") \
                    if (cell["dir"] / "hydra" / ".hydra" / "config.yaml").exists() else None
                metrics = list(cfg.task.metrics) if cfg is not None else _metrics_of(payload)
                scale = dict(cfg.task.table_scale) if cfg is not None else {}
                task_metrics.setdefault(task, metrics)
                names = list(payload["methods"])
                # the method's own row always; the shared rows (No-op, Random, oracle) from the first method
                keep = names[:1] if m_index > 0 else names
                for name in keep:
                    if name not in order:
                        order.append(name)
                    entry = payload["methods"][name]
                    episodes_per_seed.setdefault(task, set()).add(len(entry["episodes"]))
                    for metric in metrics:
                        value = _episode_means({name: entry}, metric, float(scale.get(metric, 1.0)))[name]
                        rows.setdefault((task, name), {}).setdefault(metric, []).append(value)
    stats = {}
    for (task, name), by_metric in rows.items():
        for metric, values in by_metric.items():
            stats[(task, name, metric)] = (float(np.mean(values)), float(np.std(values)), len(values))
    output_dir.mkdir(parents=True, exist_ok=True)
    with open(output_dir / "table.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["task", "method", "metric", "mean", "std", "n"])
        for (task, name, metric), (mean, std, n) in stats.items():
            writer.writerow([task, name, metric, f"{mean:.6g}", f"{std:.6g}", n])
    lines = _markdown(tasks, order, task_metrics, stats, seeds, episodes_per_seed, failed)
    (output_dir / "table.md").write_text("\n".join(lines) + "\n")
    _figure(output_dir / "table.png", tasks, order, task_metrics, stats)
    return {"stats": stats, "failed": failed}


def _metrics_of(payload: dict) -> list[str]:
    first = next(iter(payload["methods"].values()))["episodes"][0]
    return [k for k in ("chamfer_distance", "earth_movers_distance", "soft_iou", "d2cd") if k in first]


def _markdown(tasks, order, task_metrics, stats, seeds, episodes_per_seed, failed) -> list[str]:
    header = ["method"] + [f"{task} {short_name(m)}" for task in tasks for m in task_metrics.get(task, [])]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name in order:
        row = [name]
        for task in tasks:
            for metric in task_metrics.get(task, []):
                value = stats.get((task, name, metric))
                if value is None:
                    row.append("—")
                else:  # a row with fewer seeds than asked (failed cells) says how many stand behind it
                    fewer = f" (n={value[2]})" if value[2] != len(seeds) else ""
                    row.append(f"{value[0]:.3f} ± {value[1]:.3f}{fewer}")
        lines.append("| " + " | ".join(row) + " |")
    per_seed = {t: sorted(v) for t, v in episodes_per_seed.items()}
    lines += ["", f"Mean ± std over {len(seeds)} seed(s) {seeds} of each seed's mean over its episodes "
              f"(episodes per seed: {per_seed}); CD and EMD x100 where the task scales them (the paper's unit); "
              "No-op is each episode's start state scored against its goal; No-op, Random and the oracle come "
              "from the first method's cells (every cell evaluates them on the same goals and seeds)."]
    for task, method, seed, log in failed:
        lines.append(f"- **failed**: {task} / {method} / seed {seed}: see {log}")
    return lines


def _figure(path: Path, tasks, order, task_metrics, stats) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(task, metric) for task in tasks for metric in task_metrics.get(task, [])]
    fig, axes = plt.subplots(1, max(len(panels), 1), figsize=(3.2 * max(len(panels), 1), 3.2), squeeze=False)
    for ax, (task, metric) in zip(axes[0], panels, strict=False):
        names = [n for n in order if (task, n, metric) in stats]
        means = [stats[(task, n, metric)][0] for n in names]
        stds = [stats[(task, n, metric)][1] for n in names]
        ax.bar(range(len(names)), means, yerr=stds, color="C0", capsize=3)
        ax.set_xticks(range(len(names)), [n.split(" (")[0] for n in names], rotation=45, ha="right", fontsize=7)
        ax.set_title(f"{task}: {short_name(metric)}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_table(args: dict) -> dict:
    output_dir = Path(args["output_dir"])
    cells = {}
    total = len(args["tasks"]) * len(args["methods"]) * len(args["seeds"])
    i = 0
    for task in args["tasks"]:
        for method in args["methods"]:
            for seed in args["seeds"]:
                i += 1
                cell = run_cell(output_dir, task, method, seed, args["preset"], args["overrides"])
                cells[(task, method, seed)] = cell
                what = "ran" if cell["ran"] else "finished before, not run again"
                print(f"[{i}/{total}] {task} / {method} / seed {seed}: {cell['status']} ({what}); log {cell['log']}",
                      flush=True)
    result = write_table(output_dir, args["tasks"], args["methods"], args["seeds"], cells)
    print((output_dir / "table.md").read_text())
    print(f"table: {output_dir / 'table.md'}, {output_dir / 'table.csv'}, {output_dir / 'table.png'}")
    return result


def main(argv: list[str]) -> int:
    args = parse_arguments(argv)
    result = run_table(args)
    return 1 if result["failed"] else 0

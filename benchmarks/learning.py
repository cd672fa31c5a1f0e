"""Does the DeformNet chain learn? The recipe end to end, scored against doing nothing.

Runs ``deformnet-rl train`` in this process for each (task, preset) asked for and prints, per run, the mean
final cost of every method on the test goals, its ratio to the No-op's (the start state scored against the
same goal, same seeds), the fraction of the No-op cost removed with its 95% paired bootstrap interval,
the wall time, and the issue's target for that run with met / not met. The last round's diagnostics
(NeRF object PSNR, encoder rank correlation, RSSM against copy-last, reward head on train and test goals)
are printed beside it so a failure points at its rung.

    python benchmarks/learning.py                                  # SyntheticPoke, defaults (~5 min)
    python benchmarks/learning.py --task pinch --preset cpu        # the quickstart run
    python benchmarks/learning.py --task pinch --preset cpu_long   # the long CPU preset
    python benchmarks/learning.py --override planning.objective=terminal   # any recipe override

Targets (a ratio is mean method cost / mean No-op cost on the test goals):
    synthetic_poke, defaults: ratio <= 0.5 over >= 20 episodes, wall time <= 600 s
    pinch, cpu:               ratio < 1
    pinch, cpu_long:          ratio <= 0.75 over >= 10 episodes, interval of the removed fraction above 0
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_module

from deformnet_recipes.deformnet import deformnet
from deformnet_rl.scoring import cost_of, step_ratios

TARGETS = {
    ("synthetic_poke", "cpu"): {"ratio": 0.5, "episodes": 20, "seconds": 600.0},
    ("pinch", "cpu"): {"ratio": 1.0, "strict": True},
    ("pinch", "cpu_long"): {"ratio": 0.75, "episodes": 10, "interval_above_zero": True},
}


def run(task: str, preset: str, overrides: list[str], output_dir: Path) -> dict:
    with initialize_config_module(config_module="deformnet_recipes.deformnet", version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"task={task}", f"preset={preset}", "logger.backend=csv",
                                                      f"output_dir={output_dir}", *overrides])
    t0 = time.perf_counter()
    results = deformnet.main(cfg)
    seconds = time.perf_counter() - t0
    payload = json.loads((output_dir / "metrics.json").read_text())
    return {"cfg": cfg, "results": results, "seconds": seconds, "diagnostics": payload.get("diagnostics", [])}


def report(task: str, preset: str, out: dict) -> bool:
    cfg, results = out["cfg"], out["results"]
    metrics = list(cfg.task.metrics)
    noop = results["No-op"]["episodes"]
    noop_cost = float(np.mean([cost_of(e, metrics)[1] for e in noop]))
    name = cost_of(noop[0], metrics)[0]
    print(f"\n== {task}, preset {preset}: {len(noop)} test episodes, seed {cfg.seed}, "
          f"wall time {out['seconds']:.0f} s")
    print(f"| method | mean {name} | ratio to No-op | removed of No-op cost [95% CI] |")
    print("|---|---|---|---|")
    ratios = {}
    for method, r in results.items():
        cost = float(np.mean([cost_of(e, metrics)[1] for e in r["episodes"]]))
        ratios[method] = cost / noop_cost
        red = r.get("reduction", {})
        ci = f"{red['mean']:+.2f} [{red['low']:+.2f}, {red['high']:+.2f}]" if red and method != "No-op" else "—"
        print(f"| {method} | {cost:.5f} | {ratios[method]:.2f} | {ci} |")
    steps = int(cfg.env.max_steps)
    if steps > 1 and noop_cost > 0:
        for method, r_k in step_ratios(results, metrics, steps).items():
            print(f"{method}: cost after step 1..{steps} / No-op: " + ", ".join(f"{x:.2f}" for x in r_k[1:]))
    if out["diagnostics"]:
        last = out["diagnostics"][-1]
        keys = ["nerf/object_psnr", "nerf/object_psnr_background", "nerf/mask_iou", "encoder/embedding_cd_spearman",
                "rssm/rssm_over_copy", "reward/spearman_train", "reward/spearman_test", "planner/cost_train",
                "planner/noop_cost_train", "planner/cost_test", "planner/noop_cost_test",
                "imagined/distance_gain_spearman_train", "imagined/reward_gain_spearman_train",
                "imagined/distance_gain_spearman_test", "imagined/reward_gain_spearman_test"]
        print("last round's rungs: " + ", ".join(f"{k} {last[k]:.3g}" for k in keys if k in last))
    target = TARGETS.get((task, preset))
    if target is None:
        print("no target for this (task, preset)")
        return True
    method = next(iter(results))
    ratio = ratios[method]
    ok_ratio = ratio < target["ratio"] if target.get("strict") else ratio <= target["ratio"]
    checks = [(f"{method} ratio {ratio:.2f} {'<' if target.get('strict') else '<='} {target['ratio']}", ok_ratio)]
    if "episodes" in target:
        checks.append((f"episodes {len(noop)} >= {target['episodes']}", len(noop) >= target["episodes"]))
    if "seconds" in target:
        checks.append((f"wall time {out['seconds']:.0f} s <= {target['seconds']:.0f} s", out["seconds"] <= target["seconds"]))
    if target.get("interval_above_zero"):
        low = results[method]["reduction"]["low"]
        checks.append((f"interval low {low:+.2f} > 0", low > 0))
    for text, ok in checks:
        print(f"target: {text}: {'met' if ok else 'NOT met'}")
    return all(ok for _, ok in checks)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="synthetic_poke")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--override", action="append", default=[], help="recipe override key=value (repeatable)")
    parser.add_argument("--output-dir", default=None, help="run folder (default: a temporary one)")
    args = parser.parse_args()
    out_dir = Path(args.output_dir) if args.output_dir else Path(tempfile.mkdtemp(prefix=f"learning-{args.task}-"))
    out = run(args.task, args.preset, [f"seed={args.seed}", *args.override], out_dir)
    met = report(args.task, args.preset, out)
    print(f"run folder: {out_dir}")
    raise SystemExit(0 if met else 1)


if __name__ == "__main__":
    main()

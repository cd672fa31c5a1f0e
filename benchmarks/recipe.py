"""Wall time and peak memory per stage of the DeformNet recipe (default: Pinch, ``cpu`` preset).

Runs the recipe in this process, then prints a markdown table of each stage's wall time and the process's
peak RSS when the stage ended, and two ratios measured in the same run: an MPC data-collection step over a
random-action step (what planning adds to a real step) and the whole run over the 15-minute target. Beside them it
prints this machine's dense float32 matmul throughput (a 2048^3 sgemm, before and after the run): the same code's
stage times follow it, so wall times from two days compare only with it (2026-12-17: 282-312 GFLOP/s; 2026-12-21:
109-135 GFLOP/s on the same idle 2-core machine, and the quickstart's stages were 1.1-1.9x slower).

Usage:
    python benchmarks/recipe.py [hydra overrides ...]        # e.g. task=poke, preset=cpu, evaluation.episodes=2
    python benchmarks/recipe.py task=synthetic_poke          # the analytic task: seconds, not minutes
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_module
from nerf import matmul_gflops  # benchmarks/nerf.py: the sgemm its fraction-of-peak figures use

from deformnet_recipes.deformnet import deformnet

TARGET_S = 15 * 60


def main(argv: list[str]) -> None:
    out = Path(tempfile.mkdtemp(prefix="deformnet-bench-"))
    overrides = ["task=pinch", "preset=cpu", "logger.backend=csv", f"output_dir={out}", *argv]
    with initialize_config_module(config_module="deformnet_recipes.deformnet", version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    sgemm_before = matmul_gflops()
    t0 = time.perf_counter()
    deformnet.main(cfg)
    total = time.perf_counter() - t0
    sgemm_after = matmul_gflops()
    stages = json.loads((out / "metrics.json").read_text())["stages"]
    print(f"\n## recipe stages: task={cfg.task.name} preset={cfg.preset.name} (output {out})\n")
    print("| stage | wall s | share | peak RSS MiB |\n|---|---:|---:|---:|")
    for name, seconds in stages["seconds"].items():
        print(f"| {name} | {seconds:.1f} | {seconds / total:.0%} | {stages['peak_rss_mb'][name]:.0f} |")
    print(f"| total (incl. env builds, checkpoints) | {total:.1f} | 100% | |")
    steps = cfg.env.max_steps
    random_step = stages["seconds"]["collect_random"] / (cfg.collect.random_trajectories * (cfg.collect.random_steps or steps))
    if cfg.collect.rounds > 0 and "collect_mpc" in stages["seconds"]:
        mpc_step = stages["seconds"]["collect_mpc"] / (cfg.collect.rounds * cfg.collect.trajectories_per_round * steps)
        print(f"\nMPC step {mpc_step:.2f} s vs random-action step {random_step:.2f} s: x{mpc_step / random_step:.2f} "
              f"(planner {cfg.planner}, {cfg.planning.num_candidates} candidates x {cfg.planning.optim_steps} iterations)")
    print(f"whole run {total / 60:.1f} min = x{total / TARGET_S:.2f} of the 15-minute target")
    print(f"this machine's float32 sgemm (2048^3): {sgemm_before:.0f} GFLOP/s before the run, {sgemm_after:.0f} after "
          f"({torch.get_num_threads()} threads)")


if __name__ == "__main__":
    main(sys.argv[1:])

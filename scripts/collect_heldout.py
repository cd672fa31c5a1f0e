"""Collect a fresh held-out set of random trajectories for a run's task, to compare encoders on more states.

The recipe's diagnostics measure every rung on ``diagnostics.trajectories`` random trajectories (seeds
``seed + 500 + i``), and ``representation.rounds=best`` decides on them. To check a decision on states it was
not made on, collect another set from a seed range the recipe never uses and pass it to
``scripts/compare_encoders.py --heldout``:

    python scripts/collect_heldout.py results/run/checkpoint.pt --trajectories 8 --seed 9000 --out heldout_9000.pt
    python scripts/compare_encoders.py results/run/checkpoint.pt:best other/checkpoint.pt --heldout heldout_9000.pt

The env is built from the checkpoint's own config (task, env preset, cameras, points), so its clouds match
what that encoder was trained on. Trajectory ``i`` is seeded ``seed + i``; each is one rendered episode of
``env.max_steps`` uniformly random steps (the recipe's ``collect_heldout``).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from deformnet_recipes.deformnet.deformnet_utils import checkpoint_config, make_env
from deformnet_recipes.deformnet.rungs import collect_heldout
from deformnet_rl.checkpoint import load_checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="a run's checkpoint.pt: its config builds the env")
    parser.add_argument("--trajectories", type=int, default=8, help="random trajectories to collect")
    parser.add_argument("--seed", type=int, default=9000, help="trajectory i is seeded seed + i")
    parser.add_argument("--out", type=Path, required=True, help="where to save the held-out tensordict")
    args = parser.parse_args()
    if args.trajectories < 1:
        raise SystemExit(f"collect_heldout: --trajectories must be >= 1, got {args.trajectories}")
    if args.out.exists():
        raise SystemExit(f"collect_heldout: {args.out} exists; pick another --out (nothing was overwritten)")
    if not args.checkpoint.is_file():
        raise SystemExit(f"collect_heldout: no checkpoint at {args.checkpoint}")
    cfg = checkpoint_config(load_checkpoint(args.checkpoint))
    env = make_env(cfg, goal_split="train")
    t0 = time.perf_counter()
    heldout = collect_heldout(env, args.trajectories, cfg.env.max_steps, seed=args.seed)
    env.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    torch.save(heldout, tmp)
    tmp.replace(args.out)
    B, T = heldout.batch_size
    print(f"{cfg.task.name}: {B} trajectories x {T} steps ({B * (T + 1)} states), seeds {args.seed}.."
          f"{args.seed + B - 1}, {time.perf_counter() - t0:.0f} s -> {args.out}")


if __name__ == "__main__":
    main()

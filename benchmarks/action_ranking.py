"""Does the trained model rank first actions by their true cost? (one rung below the closed loop)

For each test goal of a trained run, from the task's start state: the goal's own scripted first action,
``--random`` uniform actions and ``--random`` perturbations of the scripted one (std 0.25) are each executed
on the real simulator (the start restored every time). For every action it records the true cost after
the step (the env's CD), the distance of the **true** next embedding to the goal's (the encoder's view) and
of the **predicted** one (the world model's one-step prediction from the start embedding; RSSM: mean of 8
prior samples). It prints the Spearman correlations of both distances with the true cost, over all actions
and over the perturbations alone (near the optimum, where the planner must discriminate), and the true
cost of the action each distance would pick. A model that plans well ranks like the encoder; an encoder
that plans well ranks like the true cost.

Goals that need two primitives (Pinch's ``crossed_diagonals``) are scored after the first one only, where
even the right first action need not lower the cost: read their rows as the encoder's and the model's
agreement, not as planning quality.

Usage::

    python benchmarks/action_ranking.py results/pinch-cpu-seed0          # the run folder of a trained model
    python benchmarks/action_ranking.py RUN --random 24 --json out.json
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from deformnet_recipes.deformnet.deformnet_utils import (
    checkpoint_config,
    make_env,
    trained_models,
    unwrapped_env,
)
from deformnet_rl.checkpoint import load_checkpoint


@torch.no_grad()
def rank_actions(run: Path, n_random: int, seed: int = 0) -> dict:
    state = load_checkpoint(run / "checkpoint.pt")
    cfg = checkpoint_config(state)
    env = make_env(cfg, goal_split="test", seed=cfg.seed)
    encoder, _, world_model = trained_models(cfg, state, env)
    raw = unwrapped_env(env)
    if not hasattr(raw, "task"):
        raise SystemExit(f"action_ranking: task {cfg.task.name!r} has no scripted goals on a simulator")
    scripts = raw.task.goal_scripts()
    rng = np.random.default_rng(seed)
    embed = lambda cloud: encoder.embed(cloud.unsqueeze(0))[0]  # noqa: E731
    stochastic = not hasattr(world_model, "member_predictions")  # the RSSM samples its prior
    results = {}
    for goal in raw.task.test_goals:
        raw._goal_names = (goal,)  # every reset draws this goal (the start state is the task's own)
        script = np.asarray(scripts[goal][0], dtype=np.float32)
        actions = [script] + [rng.uniform(-1, 1, script.shape).astype(np.float32) for _ in range(n_random)]
        actions += [np.clip(script + rng.normal(0, 0.25, script.shape), -1, 1).astype(np.float32)
                    for _ in range(n_random)]
        cost, true_d, pred_d = [], [], []
        start_cost = None
        for a in actions:
            td = env.reset()
            start_cost = float(td["chamfer_distance"])
            e0, eg = embed(td["point_cloud"]), embed(td["goal_point_cloud"])
            td["action"] = torch.as_tensor(a)
            nxt = env.step(td)["next"]
            e1 = embed(nxt["point_cloud"])
            act = torch.as_tensor(a)[None, None]
            draws = 8 if stochastic else 1
            pred = torch.stack([world_model.open_loop(e0[None], act)[0, 0] for _ in range(draws)]).mean(0)
            cost.append(float(nxt["chamfer_distance"]))
            true_d.append(float((e1 - eg).norm()))
            pred_d.append(float((pred - eg).norm()))
        cost, true_d, pred_d = map(np.asarray, (cost, true_d, pred_d))
        near = slice(1 + n_random, None)
        results[goal] = {
            "actions": len(actions), "noop_cost": start_cost, "script_cost": float(cost[0]), "best_cost": float(cost.min()),
            "median_cost": float(np.median(cost)),
            "rho_encoder": float(spearmanr(cost, true_d)[0]), "rho_model": float(spearmanr(cost, pred_d)[0]),
            "rho_encoder_near": float(spearmanr(cost[near], true_d[near])[0]),
            "rho_model_near": float(spearmanr(cost[near], pred_d[near])[0]),
            "cost_of_encoder_pick": float(cost[true_d.argmin()]), "cost_of_model_pick": float(cost[pred_d.argmin()]),
        }
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="run folder with checkpoint.pt")
    parser.add_argument("--random", type=int, default=24, help="random and perturbed actions (each)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if not (args.run / "checkpoint.pt").exists():
        raise SystemExit(f"action_ranking: no checkpoint.pt in {args.run}")
    t0 = time.perf_counter()
    res = rank_actions(args.run, args.random)
    print(f"\n## first-action ranking from the start state ({args.run}; {2 * args.random + 1} actions per goal, "
          f"each executed on the simulator; {time.perf_counter() - t0:.0f} s)\n")
    print("| goal | No-op CD | script CD | best CD | median CD | ρ encoder (all / near) | ρ model (all / near) | "
          "CD of encoder's pick | CD of model's pick |\n|---|---|---|---|---|---|---|---|---|")
    for goal, r in res.items():
        print(f"| {goal} | {100 * r['noop_cost']:.3f} | {100 * r['script_cost']:.3f} | {100 * r['best_cost']:.3f} | {100 * r['median_cost']:.3f} | "
              f"{r['rho_encoder']:.2f} / {r['rho_encoder_near']:.2f} | {r['rho_model']:.2f} / {r['rho_model_near']:.2f} | "
              f"{100 * r['cost_of_encoder_pick']:.3f} | {100 * r['cost_of_model_pick']:.3f} |")
    print("\nCD x100 (cm); No-op: the start state against the goal; near: the perturbations of the script.")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

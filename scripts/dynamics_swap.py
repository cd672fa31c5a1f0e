"""Close the loop with another dynamics model on a run's own encoder: NeRF-dy's MLP ensemble in place of the RSSM.

``scripts/imagined_ranking.py --dynamics ensemble`` measures whether NeRF-dy's deterministic MLP ensemble, trained
on a finished run's embeddings, predicts what actions do better than the run's RSSM. This script asks the rung
above: plan with it. The run's encoder, the ensemble (the one ``imagined_ranking.py`` saved to
``<run>/imagined_ranking/ensemble.pt``, or trained the same way: ``deformnet_recipes.deformnet.members``), and the
run's planning settings (iCEM, objective, horizon) over :class:`~deformnet_rl.latent_dynamics.LatentDynamicsEnv`,
with the stop gate of :class:`~deformnet_rl.latent_dynamics.LatentMPCPolicy`:

    python scripts/dynamics_swap.py <run>/checkpoint.pt --split test

Episode ``i`` is seeded ``seed + 1000 + i`` as the recipe's evaluation, so the rows pair with the run's own
``metrics.json`` (same goals, same start states; checked against its No-op costs where the split is the test one).
The episodes run with the gate open (``stop_margin=-inf``, both heads' gains logged), and the gates are replayed on
them (:func:`deformnet_rl.scoring.gate_replay`): none, margin 0, and margin 0 with the check (the recipe's cpu_long
gate). Results go to ``<run>/dynamics_swap/<split>.json``. ``--override planning.KEY=VALUE`` changes the planner's
settings (the file name then says which).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from deformnet_recipes.deformnet.deformnet_utils import (
    episode_options,
    make_env,
    make_policy,
    replay_config,
    trained_models,
)
from deformnet_recipes.deformnet.evaluation import evaluate_policy, noop_episodes
from deformnet_recipes.deformnet.members import nerf_dy_model
from deformnet_rl.scoring import cost_of, cost_reduction, gate_replay, gate_table, scored_gates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="a finished recipe run's checkpoint.pt (an RSSM run)")
    parser.add_argument("--split", default="test", choices=["train", "test"], help="the goals (default: test)")
    parser.add_argument("--episodes", type=int, default=None, help="default: the run's evaluation.episodes")
    parser.add_argument("--goal-order", choices=["cycle", "drawn"], default=None,
                        help="the episodes' goals (evaluation.goal_order; default: the run's own, so its episodes)")
    parser.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                        help="a planning.* key of the run's config to change (repeatable), e.g. planning.optim_steps=1")
    args = parser.parse_args()
    if args.episodes is not None and args.episodes < 1:
        raise SystemExit(f"--episodes: expected a positive integer, got {args.episodes}")
    try:
        state, cfg, opened, own_order = replay_config(args.checkpoint, args.goal_order, args.override)
    except ValueError as err:
        raise SystemExit(f"dynamics_swap: {err}") from None
    if cfg.dynamics.model != "rssm":
        raise SystemExit(f"{args.checkpoint}: dynamics.model={cfg.dynamics.model}; this script swaps an RSSM run's "
                         "dynamics for NeRF-dy's ensemble")
    env = make_env(cfg, goal_split=args.split, seed=cfg.seed + 1000)
    encoder, renderer, _ = trained_models(cfg, state, env)
    model = nerf_dy_model(cfg, state, args.checkpoint, encoder, renderer, env)
    encoder.eval()
    swapped = OmegaConf.merge(opened, {"dynamics": {"model": "ensemble"}})
    policy = make_policy(swapped, encoder, model, env)
    episodes = args.episodes or cfg.evaluation.episodes
    seed = cfg.seed + 1000
    rows, _ = evaluate_policy(env, policy, episodes, cfg.env.max_steps, seed=seed, desc=f"evaluate ({args.split})",
                              options=episode_options(cfg, env, args.split))
    env.close()
    metrics = list(cfg.task.metrics)
    noop = [cost_of(ep, metrics)[1] for ep in noop_episodes(rows)]
    run_rows = None
    run_metrics = args.checkpoint.parent / "metrics.json"
    if args.split == "test" and run_metrics.exists() and cfg.evaluation.goal_order == own_order:
        methods = json.loads(run_metrics.read_text())["methods"]
        run_rows = {name: m["episodes"] for name, m in methods.items() if "episodes" in m}
        own_noop = [cost_of(ep, metrics)[1] for ep in noop_episodes(run_rows.get("DeformNet", rows))]
        if len(own_noop) >= len(noop) and not np.allclose(own_noop[:len(noop)], noop):
            raise SystemExit(f"{run_metrics}: its No-op costs differ from these episodes': not the same goals and "
                             "start states")
    gates = {"no gate": gate_replay(rows, metrics, float("-inf")), "margin 0": gate_replay(rows, metrics, 0.0),
             "margin 0 + check": gate_replay(rows, metrics, 0.0, check=True)}
    out = scored_gates(gates, noop, seed=cfg.seed)
    cost_name = cost_of(rows[0], metrics)[0]
    print(f"\n{cfg.task.name}, {args.split} goals, {episodes} episodes (seed {seed} + i), the run's encoder with "
          f"NeRF-dy's MLP ensemble ({model.members} members){''.join(', ' + o for o in args.override)}; "
          f"No-op {cost_name} {np.mean(noop):.4g}")
    print(gate_table(out, first=("planner", "gate"), label=lambda name: ["MLP ensemble", name]))
    if run_rows:
        for name in ("DeformNet", "Random"):
            if name in run_rows and len(run_rows[name]) >= episodes:
                costs = [cost_of(ep, metrics)[1] for ep in run_rows[name][:episodes]]
                r = cost_reduction(costs, noop, seed=cfg.seed)
                print(f"| the run's {name} (its metrics.json) | the run's | {np.mean(costs) / np.mean(noop):.2f} | "
                      f"{r['mean']:+.2f} [{r['low']:+.2f}, {r['high']:+.2f}] | |")
    suffix = "".join(f"_{item.removeprefix('planning.').replace('=', '')}" for item in args.override)
    suffix += f"_{args.goal_order}" if args.goal_order else ""
    path = args.checkpoint.parent / "dynamics_swap" / f"{args.split}{suffix}.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps({"episodes": rows, "noop": noop, "gates": out, "members": model.members}, indent=1))
    print(f"results: {path}")


if __name__ == "__main__":
    main()

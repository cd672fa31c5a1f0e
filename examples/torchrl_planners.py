"""Plan with a trained DeformNet world model through TorchRL's CEM and MPPI beside DeformNet's iCEM.

The world model of a recipe checkpoint is wrapped once as a TorchRL ``ModelBasedEnvBase``
(:class:`deformnet_rl.world_model.DeformNetLatentEnv`), and each planner plans on that env unchanged:

- ``iCEM``: :class:`deformnet_rl.planners.ICEMPlanner` (coloured noise, elites kept, the gradient step);
- ``CEM``: TorchRL's :class:`~torchrl.modules.CEMPlanner`;
- ``MPPI``: TorchRL's :class:`~torchrl.modules.MPPIPlanner` with :class:`deformnet_rl.planners.RewardToGo`.

Every planner gets the checkpoint's own planning budget (horizon, iterations, candidates, elites), sits in the same
:class:`deformnet_rl.planners.DeformNetMPCPolicy` (the encoder, the posterior filter and the checkpoint's stop gate),
and runs the same test episodes: episode ``i`` is reseeded whole with ``seed + 1000 + i`` and the goals are cycled, so
every row, the No-op row (each episode's start state) and the Random row included, is scored on the same starts.

Usage (``deformnet-rl train task=synthetic_poke`` writes a checkpoint in a few minutes; the README has a measured table)::

    python examples/torchrl_planners.py results/synthetic_poke-cpu-seed0/checkpoint.pt
    python examples/torchrl_planners.py RUN/checkpoint.pt --episodes 20 --planners cem mppi
    python examples/torchrl_planners.py RUN/checkpoint.pt --json planners.json

A NeRF-dy checkpoint (``dynamics.model=ensemble``) plans through
:class:`deformnet_rl.latent_dynamics.LatentDynamicsEnv` and :class:`~deformnet_rl.latent_dynamics.LatentMPCPolicy`
the same way.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from omegaconf import OmegaConf
from torchrl.modules import CEMPlanner, MPPIPlanner

from deformnet_recipes.deformnet.deformnet_utils import (
    checkpoint_config,
    make_env,
    planner_seed,
    resolve_abstain,
    resolve_objective,
    resolve_stop_margin,
    trained_models,
    validate_config,
)
from deformnet_recipes.deformnet.evaluation import compare_policies
from deformnet_rl.checkpoint import load_checkpoint
from deformnet_rl.latent_dynamics import LatentDynamicsEnsemble, LatentDynamicsEnv, LatentMPCPolicy
from deformnet_rl.planners import DeformNetMPCPolicy, ICEMPlanner, RewardToGo
from deformnet_rl.scoring import cost_of
from deformnet_rl.world_model import DeformNetLatentEnv

PLANNERS = ("icem", "cem", "mppi")
LABELS = {"icem": "iCEM (DeformNet)", "cem": "CEM (TorchRL)", "mppi": "MPPI (TorchRL)"}


def make_planner(name: str, latent_env, p, seed: int):
    """One planner over ``latent_env`` with the planning settings ``p`` (the checkpoint's ``planning``)."""
    if name == "icem":
        return ICEMPlanner(latent_env, p.horizon, p.optim_steps, p.num_candidates, p.top_k,
                           grad_steps=p.gradient_steps, init_std=p.init_std, bound_handling=p.bound_handling,
                           noise_beta=p.noise_beta, noise_edge_power=p.noise_edge_power, seed=seed)
    if name == "cem":
        return CEMPlanner(latent_env, p.horizon, p.optim_steps, p.num_candidates, p.top_k)
    if name == "mppi":
        return MPPIPlanner(latent_env, RewardToGo(), temperature=1.0, planning_horizon=p.horizon,
                           optim_steps=p.optim_steps, num_candidates=p.num_candidates, top_k=p.top_k)
    raise ValueError(f"planner {name!r}: expected one of {list(PLANNERS)}")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="a recipe checkpoint (RUN/checkpoint.pt)")
    parser.add_argument("--episodes", type=int, default=None, help="test episodes (default: the run's own)")
    parser.add_argument("--split", default="test", help="goal split (default: test)")
    parser.add_argument("--planners", nargs="+", default=list(PLANNERS), choices=PLANNERS)
    parser.add_argument("--json", type=Path, default=None,
                        help="write every method's summary, reduction and per-episode cost here")
    args = parser.parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        parser.error(f"--episodes: expected a positive count, got {args.episodes}")

    state = load_checkpoint(args.checkpoint)  # CheckpointError names a missing or corrupt file
    cfg = checkpoint_config(state)
    overrides = {"evaluation": {"goal_split": args.split, "video": False, "compare_random": True}}
    if args.episodes is not None:
        overrides["evaluation"]["episodes"] = args.episodes
    cfg = OmegaConf.merge(cfg, overrides)
    validate_config(cfg)  # names an unknown goal split
    env = make_env(cfg, goal_split=args.split, seed=cfg.seed + 1000)
    encoder, _, world_model = trained_models(cfg, state, env)
    if cfg.planning.stop_check == "auto":
        raise SystemExit("this checkpoint's planning.stop_check=auto chooses the gate's check with the recipe's "
                         "train-goal runs; evaluate it with `deformnet-rl evaluate` instead")
    rungs = state.get("diagnostics")  # the run's per-round diagnostics: what the 'auto' settings read
    if cfg.planning.objective == "auto":
        cfg = OmegaConf.merge(cfg, {"planning": {"objective": resolve_objective(cfg, rungs)}})
    p = cfg.planning
    abstain = resolve_abstain(cfg, rungs)  # planning.abstain=true: the gate at an infinite margin, if it abstains
    margin = float("inf") if abstain and abstain["abstained"] else resolve_stop_margin(cfg, world_model, rungs)

    # one latent env, shared by every planner: TorchRL's planners only need a ModelBasedEnvBase
    if isinstance(world_model, LatentDynamicsEnsemble):
        latent_env = LatentDynamicsEnv(world_model, env.action_spec.clone(), objective=p.objective,
                                       disagreement_penalty=p.disagreement_penalty)
    else:
        latent_env = DeformNetLatentEnv(world_model, env.action_spec.clone(), objective=p.objective)
    policies = {}
    for name in args.planners:
        planner = make_planner(name, latent_env, p, planner_seed(cfg))
        if isinstance(world_model, LatentDynamicsEnsemble):
            policy = LatentMPCPolicy(encoder.as_tensordict_module(), planner, stop_margin=margin,
                                     stop_check=bool(p.stop_check))
        else:
            policy = DeformNetMPCPolicy(encoder.as_tensordict_module(), world_model, planner, stop_margin=margin,
                                        gain_start="decoded" if cfg.dynamics.decode_initial else "encoder",
                                        stop_check=bool(p.stop_check))
        policies[LABELS[name]] = policy

    results, table = compare_policies(cfg, env, policies)
    print(f"{cfg.task.name}, {cfg.evaluation.episodes} {args.split}-goal episodes (seeds {cfg.seed + 1000}...), "
          f"horizon {p.horizon}, {p.optim_steps} iterations x {p.num_candidates} candidates, top {p.top_k}; "
          f"stop gate margin {margin}")
    print(table)
    if args.json is not None:
        metrics = list(cfg.task.metrics)
        args.json.write_text(json.dumps({name: {"summary": r["summary"], "reduction": r["reduction"],
                                                "costs": [cost_of(ep, metrics)[1] for ep in r["episodes"]]}
                                         for name, r in results.items()}, indent=1, default=float))
        print(f"written: {args.json}")
    return results


if __name__ == "__main__":
    main()

"""Does a trained SyntheticPoke model rank *candidate actions* like the truth? (the rung under the planner)

Usage:
    python scripts/candidate_ranking.py results/<synthetic_poke run>/checkpoint.pt [--grid 11]
    python scripts/candidate_ranking.py results/<run>/checkpoint.pt --grid 21 --closed-loop [--scorers model]

From the task's start state it takes a grid of single pokes, computes each one's true next state with the
poke rule and its true cost against every train and test goal, and compares, per goal:

* ``reward|prior``: the model's predicted reward after imagining the poke (prior, most likely state), the
  number the planner maximises;
* ``reward|posterior``: the reward head on the latent of the *true* next observation (model error
  removed, only the head and the encoder remain);
* ``-|e^ - e_g|``: the negative distance of the imagined embedding to the goal's.

For each it prints the Spearman correlation with ``-cost`` and the true cost of its best-ranked poke as a
fraction of the No-op cost (below 1: that poke is better than doing nothing), beside the best and mean
poke. It also prints the imagined embedding's squared error against predicting the mean next embedding
and against copying the start one. Only SyntheticPoke has the cheap true model this needs.

``--closed-loop`` then runs greedy one-step MPC over the same grid for ``env.max_steps`` steps from the start,
per goal, with three scorers of a candidate poke, and prints each one's final CD over No-op's: ``truth``
(its true cost: the ceiling of this planner), ``encoder`` (the distance of the *true* next state's
embedding to the goal's: a perfect dynamics model under the learned encoder) and ``model`` (the imagined
embedding's distance, as the recipe plans). The gap between ``encoder`` and ``model`` is the dynamics
rung's; between ``truth`` and ``encoder`` the encoder's. ``model+stop`` is ``model`` that stops the episode
when no poke's imagined embedding is closer to the goal's than the observed one (measured: no help, the
model predicts that further pokes help).
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from scipy.stats import spearmanr
from tensordict import TensorDict

from deformnet_envs.synthetic_poke import poke
from deformnet_recipes.deformnet.deformnet_utils import (
    checkpoint_config,
    make_env,
    trained_models,
)
from deformnet_recipes.deformnet.rungs import goal_set
from deformnet_rl.checkpoint import load_checkpoint
from deformnet_rl.metrics import chamfer_distance


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("--grid", type=int, default=11, help="pokes per axis over [-1, 1]^2")
    parser.add_argument("--closed-loop", action="store_true",
                        help="also run greedy closed-loop episodes on the grid with each scorer (see below)")
    parser.add_argument("--scorers", default="truth,encoder,model",
                        help="closed-loop scorers, comma-separated, of truth, encoder, model, model+stop")
    args = parser.parse_args()
    unknown = sorted(set(args.scorers.split(",")) - {"truth", "encoder", "model", "model+stop"})
    if unknown:
        parser.error(f"--scorers: unknown scorer(s) {unknown}; expected a comma-separated subset of truth, encoder, "
                     "model, model+stop")
    state = load_checkpoint(args.checkpoint)
    cfg = checkpoint_config(state)
    if cfg.task.name != "synthetic_poke":
        raise SystemExit(f"{args.checkpoint}: a {cfg.task.name!r} checkpoint; this probe needs synthetic_poke's "
                         "true poke rule")
    torch.manual_seed(0)
    env = make_env(cfg, goal_split="test", seed=0)
    encoder, _, world_model = trained_models(cfg, state, env)
    world_model.imagine_mode = "mode"
    raw = env.base_env._env.unwrapped
    fusion = env.transform[0]
    start = env.reset()

    axis = torch.linspace(-1, 1, args.grid)
    grid = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    p0 = torch.from_numpy(raw._initial).double()
    particles = [poke(p0, a.double()) for a in grid]
    true_next = _embed_particles(raw, fusion, encoder, particles)
    n = len(grid)
    with torch.no_grad():
        e0 = encoder(start["point_cloud"][None])[0][0]
        _, s0, b0 = world_model.initial_posterior(e0)
        _, _, b1 = world_model.prior(s0.expand(n, -1), b0.expand(n, -1), grid)
        _, s1 = world_model.posterior(b1, true_next)
        latent = TensorDict({"state": s0.expand(n, -1), "belief": b0.expand(n, -1),
                             "goal_embedding": e0.expand(n, -1)}, [n])
        imagined = world_model.imagine(latent, grid[:, None, :])
        predicted = imagined["next", "embedding_prediction"][:, 0]
        belief, z = imagined["next", "belief"][:, 0], imagined["next", "state"][:, 0]
        print(f"imagined next embedding, squared error: {float((predicted - true_next).pow(2).sum(-1).mean()):.1f}; "
              f"predicting the mean: {float((true_next.mean(0) - true_next).pow(2).sum(-1).mean()):.1f}; "
              f"copying the start: {float((e0 - true_next).pow(2).sum(-1).mean()):.1f}")
        print("goal | scorer | Spearman with -cost | best-ranked poke's cost / No-op  (best poke / No-op, mean / No-op)")
        for split in ("train", "test"):
            goals = goal_set(env, split)
            for name, goal_cloud, goal_particles in zip(goals["names"], goals["point_cloud"], goals["particles"],
                                                        strict=True):
                target = torch.as_tensor(goal_particles).double()
                truth = np.array([float(chamfer_distance(p, target)) for p in particles])
                noop = float(chamfer_distance(p0, target))
                eg = encoder(goal_cloud[None])[0][0].expand(n, -1)
                scorers = {
                    "reward|prior": world_model.reward_predictor(belief, z, eg)[:, 0].numpy(),
                    "reward|posterior": world_model.reward_predictor(b1, s1, eg)[:, 0].numpy(),
                    "-|e^ - e_g|": -(predicted - eg).norm(dim=-1).numpy(),
                }
                for scorer, score in scorers.items():
                    rho = spearmanr(score, -truth).statistic
                    print(f"{split}/{name} | {scorer} | {rho:+.2f} | {truth[np.argmax(score)] / noop:.2f}  "
                          f"({truth.min() / noop:.2f}, {truth.mean() / noop:.2f})")
    if args.closed_loop:
        greedy_closed_loop(cfg, env, raw, fusion, encoder, world_model, grid, args.scorers.split(","))


def _embed_particles(raw, fusion, encoder, particles: torch.Tensor) -> torch.Tensor:
    """The encoder's embedding of the fused views of each state in ``particles`` (``(n, P, 3)`` or a list of
    ``(P, 3)``), rendered under the env's current lighting."""
    clouds = []
    for p in particles:
        raw._particles = p.float().numpy()
        views = raw._observe()
        clouds.append(fusion(TensorDict({k: torch.as_tensor(views[k]) for k in
                                         ("rgb", "depth", "intrinsics", "extrinsics")}, []))["point_cloud"])
    with torch.no_grad():
        return encoder(torch.stack(clouds))[0]


def greedy_closed_loop(cfg, env, raw, fusion, encoder, world_model, grid: torch.Tensor,
                       scorers=("truth", "encoder", "model")) -> None:
    """Greedy one-step MPC over the grid of pokes, ``env.max_steps`` steps from the start, per goal, with
    three scorers of a candidate: ``truth`` (-CD of its true next state: the planner's ceiling on this grid),
    ``encoder`` (-|e(true next) - e_g|: a perfect dynamics model under the learned encoder) and ``model``
    (-|e^ - e_g| imagined from the posterior latent, as the recipe plans). An episode stops early at the
    task's success threshold, as the env does. Prints the final CD of each as a fraction of No-op's.
    """
    n, steps = len(grid), int(cfg.env.max_steps)
    threshold = float(raw.success_threshold)
    p0 = torch.from_numpy(raw._initial).double()
    print(f"\ngreedy closed loop on the {int(round(n ** 0.5))}^2 grid, {steps} steps, stop at CD < {threshold}: "
          "final CD / No-op per scorer (actions chosen)")
    print("goal | " + " | ".join(scorers))
    for split in ("train", "test"):
        goals = goal_set(env, split)
        for name, goal_cloud, goal_particles in zip(goals["names"], goals["point_cloud"], goals["particles"],
                                                    strict=True):
            target = torch.as_tensor(goal_particles).double()
            noop = float(chamfer_distance(p0, target))
            with torch.no_grad():
                eg = encoder(goal_cloud[None])[0][0]
            row = []
            for scorer in scorers:
                p, chosen = p0, []
                with torch.no_grad():
                    e = _embed_particles(raw, fusion, encoder, p[None])[0]
                    _, s, b = world_model.initial_posterior(e)
                for _ in range(steps):
                    if float(chamfer_distance(p, target)) < threshold:
                        break
                    nxt = torch.stack([poke(p, a.double()) for a in grid])
                    if scorer == "truth":
                        score = -torch.stack([chamfer_distance(q, target) for q in nxt])
                    elif scorer == "encoder":
                        score = -(_embed_particles(raw, fusion, encoder, nxt) - eg).norm(dim=-1)
                    else:
                        with torch.no_grad():
                            s1, b1 = world_model.transition(s.expand(n, -1), b.expand(n, -1), grid)
                            score = -(world_model.embedding_predictor(b1, s1) - eg).norm(dim=-1)
                    k = int(torch.argmax(score))
                    if scorer == "model+stop" and float(score[k]) <= -float((e - eg).norm()):
                        chosen.append("stop")
                        break
                    chosen.append([round(float(x), 2) for x in grid[k]])
                    p = nxt[k]
                    with torch.no_grad():  # the posterior on the real outcome, as the MPC policy filters
                        e = _embed_particles(raw, fusion, encoder, p[None])[0]
                        _, _, b = world_model.prior(s, b, grid[k])
                        _, s = world_model.posterior(b, e)
                row.append(f"{float(chamfer_distance(p, target)) / noop:.2f} {chosen}")
            print(f"{split}/{name} | " + " | ".join(row))


if __name__ == "__main__":
    main()

"""Do a trained model's two heads rank what actions did, read on its own imagined states, beyond the noise?

The recipe's ``imagined/`` rung (``deformnet_rl.diagnostics.imagined_diagnostics``) asks the planner's question on
the diagnostics' held-out trajectories: from the filtered latent of each held-out state, the model is rolled
``planning.horizon`` steps open loop under the recorded actions, and each head's predicted gain (the embedding
distance's, the reward head's) is ranked against the true gain of those actions, within a goal. The recipe's
held-out set is small (``diagnostics.trajectories``, 2 by default: 10 starts per goal), so this script measures
the same rung on a larger set, with 95% bootstrap intervals over trajectories and the paired difference of the
two heads, which is the choice between ``planning.objective=embedding_distance`` and ``sum``:

    python scripts/collect_heldout.py results/run/checkpoint.pt --trajectories 8 --seed 9000 --out h9000.pt
    python scripts/imagined_ranking.py results/run/checkpoint.pt --heldout h9000.pt

The model is the checkpoint's final encoder and world model (the ones its evaluation plans with); the goals are
the task's train and test goals, their costs the task's own. ``--heldout`` defaults to ``heldout.pt`` beside the
checkpoint; intervals need at least 4 trajectories.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from deformnet_recipes.deformnet.deformnet_utils import (
    checkpoint_config,
    make_env,
    trained_models,
)
from deformnet_recipes.deformnet.rungs import goal_set, heldout_states, start_costs, true_costs
from deformnet_rl.checkpoint import load_checkpoint
from deformnet_rl.diagnostics import imagined_diagnostics


@torch.no_grad()
def measure(checkpoint: Path, heldout_path: Path, samples: int, seed: int) -> dict:
    """``{split: imagined_diagnostics(...)}`` for the checkpoint's model on ``heldout_path``'s trajectories."""
    state = load_checkpoint(checkpoint)
    cfg = checkpoint_config(state)
    env = make_env(cfg, goal_split="train", seed=cfg.seed)
    encoder, _, world_model = trained_models(cfg, state, env)
    encoder.cpu(), world_model.cpu()
    heldout = torch.load(heldout_path, weights_only=False)
    B, T = heldout.batch_size
    clouds, _ = heldout_states(heldout)
    embeddings = encoder(clouds)[0].reshape(B, T + 1, -1)
    out = {}
    for split in ("train", "test"):
        goals = goal_set(env, split)
        costs = true_costs(env, heldout, goals)
        every = torch.cat([torch.as_tensor(start_costs(env, heldout, goals))[:, None], torch.as_tensor(costs)], 1)
        goal_embeddings = encoder(goals["point_cloud"])[0]
        torch.manual_seed(seed)  # the prior's draws
        out[split] = imagined_diagnostics(world_model, embeddings, heldout["action"], goal_embeddings, every.numpy(),
                                          int(cfg.planning.horizon), samples=samples, seed=seed)
        out[split]["goals"] = goals["names"]
    env.close()
    return {"task": cfg.task.name, "trajectories": B, "steps": T, "horizon": int(cfg.planning.horizon),
            "samples": samples, **out}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="a run's checkpoint.pt")
    parser.add_argument("--heldout", type=Path, default=None, help="held-out trajectories (default: beside it)")
    parser.add_argument("--samples", type=int, default=2000, help="bootstrap resamples (0: no intervals)")
    parser.add_argument("--seed", type=int, default=0, help="the bootstrap's and the prior draws' seed")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    if not args.checkpoint.is_file():
        raise SystemExit(f"imagined_ranking: no checkpoint at {args.checkpoint}")
    heldout = args.heldout or args.checkpoint.parent / "heldout.pt"
    if not heldout.is_file():
        raise SystemExit(f"imagined_ranking: no held-out trajectories at {heldout} (pass --heldout, or collect "
                         "them with scripts/collect_heldout.py)")
    samples = args.samples
    trajectories = torch.load(heldout, weights_only=False).batch_size[0]
    if samples and trajectories < 4:
        print(f"imagined_ranking: {heldout} holds {trajectories} trajectories; intervals need at least 4, so none "
              "are printed (collect more with scripts/collect_heldout.py)")
        samples = 0
    try:
        r = measure(args.checkpoint, heldout, samples, args.seed)
    except ValueError as err:
        raise SystemExit(f"imagined_ranking: {err}") from None
    print(f"{r['task']}: {r['trajectories']} held-out trajectories of {r['steps']} steps, k = 1..{r['horizon']}; "
          "within-goal Spearman of predicted gain with true gain, mean over k and goals"
          + (f", 95% bootstrap over trajectories ({r['samples']} resamples)" if r["samples"] else ""))
    interval = lambda d, key: (f" [{d[key + '_low']:+.2f}, {d[key + '_high']:+.2f}]"  # noqa: E731
                               if key + "_low" in d else "")
    print("| goals | head | imagined (the model's k-step state) | observed (the true next state) |")
    print("|---|---|---|---|")
    for split in ("train", "test"):
        d = r[split]
        for head, label in (("distance", "embedding distance"), ("reward", "reward head")):
            key = f"{head}_gain_spearman"
            print(f"| {split} ({', '.join(d['goals'])}) | {label} | {d[key]:+.2f}{interval(d, key)} | "
                  f"{d[key + '_observed']:+.2f}{interval(d, key + '_observed')} |")
        diff = d["distance_gain_spearman"] - d["reward_gain_spearman"]
        print(f"| {split} | distance − reward, imagined | {diff:+.2f}"
              f"{interval(d, 'distance_minus_reward_gain_spearman')} | |")
    if args.json:
        args.json.write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()

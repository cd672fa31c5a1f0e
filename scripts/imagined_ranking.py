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

``--dynamics ensemble`` also asks another model class on the same embeddings: NeRF-dy's deterministic MLP ensemble
(``dynamics.model=ensemble`` with the run's ``dynamics.ensemble`` settings and action encoding), trained on a scratch
copy of the run's buffer with the run's encoder, as many updates as the run's RSSM had and its relabeling
(``deformnet_recipes.deformnet.members``). It is saved to ``<run>/imagined_ranking/ensemble.pt`` and reused. Both
models' k-step open-loop error against copying the last embedding is printed beside their rankings.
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
from deformnet_recipes.deformnet.members import nerf_dy_model
from deformnet_recipes.deformnet.rungs import goal_set, heldout_states, start_costs, true_costs
from deformnet_rl.checkpoint import load_checkpoint
from deformnet_rl.diagnostics import dynamics_diagnostics, imagined_diagnostics


@torch.no_grad()
def measure(checkpoint: Path, heldout_path: Path, samples: int, seed: int, dynamics: str | None = None) -> dict:
    """``{split: imagined_diagnostics(...)}`` for the checkpoint's model on ``heldout_path``'s trajectories, its
    ``dynamics`` (open-loop error against copying), and with ``dynamics="ensemble"`` the same for the MLP
    ensemble under ``"ensemble"``."""
    state = load_checkpoint(checkpoint)
    cfg = checkpoint_config(state)
    env = make_env(cfg, goal_split="train", seed=cfg.seed)
    encoder, renderer, world_model = trained_models(cfg, state, env)
    models = {"run": world_model}
    if dynamics == "ensemble":
        models["ensemble"] = nerf_dy_model(cfg, state, checkpoint, encoder, renderer, env)
    for model in models.values():
        model.cpu()
    encoder.cpu()
    heldout = torch.load(heldout_path, weights_only=False)
    B, T = heldout.batch_size
    clouds, _ = heldout_states(heldout)
    embeddings = encoder(clouds)[0].reshape(B, T + 1, -1)
    goals = {split: goal_set(env, split) for split in ("train", "test")}
    every, goal_embeddings = {}, {}
    for split, goal in goals.items():
        costs = true_costs(env, heldout, goal)
        every[split] = torch.cat([torch.as_tensor(start_costs(env, heldout, goal))[:, None],
                                  torch.as_tensor(costs)], 1).numpy()
        goal_embeddings[split] = encoder(goal["point_cloud"])[0]
    env.close()
    results = {}
    for name, model in models.items():
        out = {"dynamics": dynamics_diagnostics(model, embeddings, heldout["action"])}
        for split in goals:
            torch.manual_seed(seed)  # the prior's draws
            out[split] = imagined_diagnostics(model, embeddings, heldout["action"], goal_embeddings[split],
                                              every[split], int(cfg.planning.horizon), samples=samples, seed=seed)
            out[split]["goals"] = goals[split]["names"]
        results[name] = out
    run = results.pop("run")
    return {"task": cfg.task.name, "trajectories": B, "steps": T, "horizon": int(cfg.planning.horizon),
            "samples": samples, **run, **results}


def print_table(d: dict, name: str) -> None:
    """The rankings of one model (``d``: ``measure``'s splits and ``dynamics``)."""
    interval = lambda d, key: (f" [{d[key + '_low']:+.2f}, {d[key + '_high']:+.2f}]"  # noqa: E731
                               if key + "_low" in d else "")
    dyn = d["dynamics"]
    print(f"\n{name}: open-loop error / copying the last embedding, k = 1: "
          f"{dyn['rssm_error_k1'] / max(dyn['copy_error_k1'], 1e-12):.2f}, mean over k: {dyn['rssm_over_copy']:.2f}")
    print("| goals | head | imagined (the model's k-step state) | observed (the true next state) |")
    print("|---|---|---|---|")
    for split in ("train", "test"):
        s = d[split]
        for head, label in (("distance", "embedding distance"), ("reward", "reward head")):
            key = f"{head}_gain_spearman"
            print(f"| {split} ({', '.join(s['goals'])}) | {label} | {s[key]:+.2f}{interval(s, key)} | "
                  f"{s[key + '_observed']:+.2f}{interval(s, key + '_observed')} |")
        diff = s["distance_gain_spearman"] - s["reward_gain_spearman"]
        print(f"| {split} | distance − reward, imagined | {diff:+.2f}"
              f"{interval(s, 'distance_minus_reward_gain_spearman')} | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="a run's checkpoint.pt")
    parser.add_argument("--heldout", type=Path, default=None, help="held-out trajectories (default: beside it)")
    parser.add_argument("--samples", type=int, default=2000, help="bootstrap resamples (0: no intervals)")
    parser.add_argument("--seed", type=int, default=0, help="the bootstrap's and the prior draws' seed")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--dynamics", default=None, choices=["ensemble"],
                        help="also train and measure NeRF-dy's MLP ensemble on the run's embeddings")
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
        r = measure(args.checkpoint, heldout, samples, args.seed, args.dynamics)
    except ValueError as err:
        raise SystemExit(f"imagined_ranking: {err}") from None
    print(f"{r['task']}: {r['trajectories']} held-out trajectories of {r['steps']} steps, k = 1..{r['horizon']}; "
          "within-goal Spearman of predicted gain with true gain, mean over k and goals"
          + (f", 95% bootstrap over trajectories ({r['samples']} resamples)" if r["samples"] else ""))
    print_table(r, "the run's model")
    if "ensemble" in r:
        print_table(r["ensemble"], "NeRF-dy's MLP ensemble on the run's embeddings")
    if args.json:
        args.json.write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()

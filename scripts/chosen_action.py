"""Is the planner's chosen action any good? Its true gain on the simulator, against random actions' (the planner's rung).

The imagined diagnostics (``scripts/imagined_ranking.py``) ask whether a model ranks what *random* actions do; the
planner needs something else: that the action it picks, the argmax of the model over its search, helps. A model
that ranks random actions fairly well can still pick harmful ones, if its largest predicted gains are its largest
errors (the optimizer's curse). This script asks that directly on a Genesis task, for a finished run's own
model, encoder and planner (the run's planning settings, the gate open so every episode plans all its steps):

    python scripts/chosen_action.py <run>/checkpoint.pt [--split test] [--episodes 10] [--candidates 15]

At every decision it takes the planner's chosen action and ``--candidates`` uniform random actions, and for each
computes the model's predicted gain (the gate's: the planner's objective, one step; the RSSM's prior samples drawn
anew, so the chosen action's differs a little from the gain the gate logged) and the **true** gain, from
the simulator's saved state (:meth:`deformnet_envs.env.DeformableEnv.one_step_model`, the state restored after;
SyntheticPoke's analytic poke likewise):
the cost before the step minus the cost after it, as a fraction of the episode's No-op cost (above 0: the step
helped). Then the episode goes on with the chosen action, as the run's evaluation would with the gate open.

Printed per decision set (all decisions; first decisions only; the decisions the run's gate, margin 0 + the
check, would have executed): the chosen action's mean true gain and the fraction that helped, the same for the
random actions, the best of them (a one-step sim oracle over the same few candidates), the random action the
model ranks first (random shooting with the model), Spearman's rho between predicted and true gain over the chosen
and the random actions (per decision, then the mean), and the chosen action's percentile among the random ones, by its
predicted gain and by its true one. Episode ``i`` is seeded ``seed + 1000 + i`` as the recipe's evaluation, so
the episodes are the run's own (same goals and start states); ``--goal-order cycle`` runs a run from before
``evaluation.goal_order`` on balanced goals instead. Results: ``<run>/chosen_action/<split>.json`` (or ``--json``).
Each candidate is one primitive (0.5-3.5 s on the CPU preset): 10 episodes of 5 steps with 15 candidates run
800 primitives.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from tensordict.nn import TensorDictModuleBase

from deformnet_recipes.deformnet.deformnet_utils import (
    episode_options,
    make_env,
    make_policy,
    replay_config,
    trained_models,
    unwrapped_env,
)
from deformnet_recipes.deformnet.evaluation import evaluate_policy, noop_episodes
from deformnet_rl.latent_dynamics import LatentMPCPolicy
from deformnet_rl.scoring import bootstrap_interval, cost_of, gate_replay


class ProbedPolicy(TensorDictModuleBase):
    """The run's policy, unchanged, that also scores its chosen action and random ones on the simulator.

    After the policy writes its action, it asks the policy's model for the predicted gain of the chosen action and
    of ``candidates`` uniform random actions (drawn from a generator of its own, so the policy's draws are the
    run's), and the simulator (``env.one_step_model()``) for their true gains; one record per decision in
    ``records``. The simulator's state is restored after, so the episode runs on as it would without the probe.
    """

    def __init__(self, policy, raw_env, candidates: int, seed: int):
        super().__init__()
        self.policy, self.raw, self.candidates = policy, raw_env, candidates
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys
        self.model = raw_env.one_step_model()
        self.generator = torch.Generator().manual_seed(seed)
        self.records: list[dict] = []
        self.start_cost: float | None = None
        if hasattr(policy, "make_tensordict_primer"):  # the RSSM's latent travels with the env (evaluate_policy)
            self.make_tensordict_primer = policy.make_tensordict_primer

    def _predicted(self, td, actions: torch.Tensor) -> np.ndarray:
        n = actions.shape[0]

        def rows(key):
            return td.get(key).reshape(1, -1).expand(n, -1)

        if isinstance(self.policy, LatentMPCPolicy):
            gain = self.policy.predicted_gain(rows("embedding"), rows("goal_embedding"), actions)
        else:
            gain = self.policy.predicted_gain(rows("state"), rows("belief"), rows("goal_embedding"), actions,
                                              rows("embedding"), rows("is_init").bool())
        return gain.reshape(-1).numpy()

    def forward(self, td):
        td = self.policy(td)
        current = self.raw.current_cost()
        if bool(td.get("is_init").reshape(-1)[0]):
            self.start_cost = current if current > 0 else 1.0
        chosen = td.get("action").reshape(1, -1)
        dim = chosen.shape[-1]
        rand = torch.rand(self.candidates, dim, generator=self.generator) * 2 - 1
        actions = torch.cat([chosen, rand])
        _, reward = self.model(torch.zeros(len(actions), 1), actions)
        true = (current + reward.reshape(-1).numpy()) / self.start_cost  # reward = -cost after the step
        with torch.random.fork_rng():  # the RSSM's prior samples draw from torch's generator: leave the run's draws
            predicted = self._predicted(td, actions)
        self.records.append({"cost": current, "predicted": predicted.tolist(), "true": true.tolist(),
                             "actions": actions.tolist()})
        return td


def summary(records: list[dict], seed: int) -> dict:
    """The rows the docstring lists, over ``records`` (each: ``predicted`` and ``true``, the chosen action first)."""
    if not records:
        return {"decisions": 0}
    pred = np.asarray([r["predicted"] for r in records])
    true = np.asarray([r["true"] for r in records])
    chosen, rand = true[:, 0], true[:, 1:]
    pick = rand[np.arange(len(rand)), pred[:, 1:].argmax(1)]
    rho = [spearmanr(p, t).statistic for p, t in zip(pred, true, strict=True) if np.ptp(t) > 0 and np.ptp(p) > 0]

    def mean_ci(values) -> list[float]:
        values = np.asarray(values, dtype=float)
        low, high = bootstrap_interval(values, seed=seed)
        return [float(values.mean()), low, high]

    return {
        "decisions": len(records),
        "chosen": mean_ci(chosen), "chosen_helps": float((chosen > 0).mean()),
        "random": mean_ci(rand.mean(1)), "random_helps": float((rand > 0).mean()),
        "best_random": mean_ci(rand.max(1)), "model_pick_of_random": mean_ci(pick),
        "rho": mean_ci(rho) if rho else [float("nan")] * 3,
        "chosen_predicted_percentile": float((pred[:, 1:] < pred[:, :1]).mean()),
        "chosen_true_percentile": float((rand < true[:, :1]).mean()),
    }


def table(summaries: dict) -> str:
    head = ("| decisions | n | chosen: true gain | helps | random: true gain | helps | best of the random | "
            "model's pick of the random | rho(predicted, true) | chosen's percentile: predicted | true |")
    lines = [head, "|" + "---|" * 11]

    def ci(v):
        return f"{v[0]:+.3f} [{v[1]:+.3f}, {v[2]:+.3f}]"

    for name, s in summaries.items():
        if not s["decisions"]:
            lines.append(f"| {name} | 0 |" + " |" * 9)
            continue
        lines.append(f"| {name} | {s['decisions']} | {ci(s['chosen'])} | {s['chosen_helps']:.0%} | {ci(s['random'])} | "
                     f"{s['random_helps']:.0%} | {ci(s['best_random'])} | {ci(s['model_pick_of_random'])} | "
                     f"{ci(s['rho'])} | {s['chosen_predicted_percentile']:.0%} | {s['chosen_true_percentile']:.0%} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path,
                        help="a finished recipe run's checkpoint.pt (a Genesis task or SyntheticPoke)")
    parser.add_argument("--split", default="test", choices=["train", "test"], help="the goals (default: test)")
    parser.add_argument("--episodes", type=int, default=None, help="default: the run's evaluation.episodes")
    parser.add_argument("--candidates", type=int, default=15, help="random actions per decision (default 15)")
    parser.add_argument("--goal-order", choices=["cycle", "drawn"], default=None,
                        help="the episodes' goals (evaluation.goal_order; default: the run's own, so its episodes)")
    parser.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                        help="a planning.* key of the run's config to change (repeatable)")
    parser.add_argument("--json", type=Path, default=None,
                        help="where the results go (default: <run>/chosen_action/<split>[_overrides].json)")
    args = parser.parse_args()
    if args.episodes is not None and args.episodes < 1:
        raise SystemExit(f"--episodes: expected a positive integer, got {args.episodes}")
    if args.candidates < 2:
        raise SystemExit(f"--candidates: expected at least 2, got {args.candidates}")
    try:
        state, cfg, opened, _ = replay_config(args.checkpoint, args.goal_order, args.override)
    except ValueError as err:
        raise SystemExit(f"chosen_action: {err}") from None
    if cfg.env.backend != "genesis":
        raise SystemExit(f"{args.checkpoint}: env.backend={cfg.env.backend}; this script runs candidates from the "
                         "simulator's saved state, which only the Genesis tasks and SyntheticPoke offer")
    seed = cfg.seed + 1000
    env = make_env(cfg, goal_split=args.split, seed=seed)
    encoder, _, world_model = trained_models(cfg, state, env)
    policy = ProbedPolicy(make_policy(opened, encoder, world_model, env), unwrapped_env(env), args.candidates,
                          seed=cfg.seed + 77)
    episodes = args.episodes or cfg.evaluation.episodes
    rows, _ = evaluate_policy(env, policy, episodes, cfg.env.max_steps, seed=seed, desc=f"probe ({args.split})",
                              options=episode_options(cfg, env, args.split))
    env.close()
    metrics = list(cfg.task.metrics)
    noop = [cost_of(ep, metrics)[1] for ep in noop_episodes(rows)]
    # split the records by episode (each episode plans max_steps decisions with the gate open, fewer if done)
    per_episode, k = [], 0
    for ep in rows:
        n = len(ep["predicted_gain"])
        per_episode.append(policy.records[k:k + n])
        k += n
    gated = gate_replay(rows, metrics, 0.0, check=True)["steps"]
    groups = {
        "all": [r for ep in per_episode for r in ep],
        "first": [ep[0] for ep in per_episode if ep],
        "kept by the run's gate": [r for ep, kept in zip(per_episode, gated, strict=True) for r in ep[:kept]],
    }
    out = {name: summary(records, cfg.seed) for name, records in groups.items()}
    cost_name = cost_of(rows[0], metrics)[0]
    print(f"\n{cfg.task.name}, {args.split} goals, {episodes} episodes (seed {seed} + i), {args.candidates} random "
          f"actions per decision, dynamics {cfg.dynamics.model}{''.join(', ' + o for o in args.override)}; "
          f"No-op {cost_name} {np.mean(noop):.4g}; true gain = cost removed by the step / the episode's No-op cost")
    print(table(out))
    suffix = "".join(f"_{item.removeprefix('planning.').replace('=', '')}" for item in args.override)
    suffix += f"_{args.goal_order}" if args.goal_order else ""
    path = args.json or args.checkpoint.parent / "chosen_action" / f"{args.split}{suffix}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"summary": out, "episodes": rows, "records": per_episode, "noop": noop,
                                "candidates": args.candidates}, indent=1))
    print(f"results: {path}")


if __name__ == "__main__":
    main()

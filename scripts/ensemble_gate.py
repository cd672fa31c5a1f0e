"""Would an ensemble of world models stop the steps that raise the cost? Train members on a run's data, replay.

The stop gate (``planning.stop_margin``, ``planning.stop_check``) acts only when the run's model expects a gain.
On Push and Pile it lets through first pushes that both of the model's heads expect to gain and that raise the
true cost. Models trained on the same data from other seeds disagree where the data say little; this script
measures whether asking them too would stop those steps, before any of it goes into the recipe:

    python scripts/ensemble_gate.py <run>/checkpoint.pt --members 2 --split train
    python scripts/ensemble_gate.py <run>/checkpoint.pt --members 2 --split test

1. It copies the run's replay buffer to a scratch folder (the run's own files are only read), re-encodes it with
   the run's encoder (the embeddings its dynamics trained on) and trains ``--members`` fresh RSSMs of the run's
   config on it, seeds ``seed + 1, ...``, each for as many updates as the run's model had, with the run's goal
   relabeling. They are saved to ``<run>/ensemble_gate/members.pt`` and reused by the next call.
2. It evaluates the run's policy on the split's goals with the gate open (``stop_margin=-inf``, both of the run's
   heads logged), episode ``i`` seeded ``seed + 1000 + i`` as the recipe's evaluation is. At every decision each
   member filters the observed embeddings itself and scores the chosen action with both of its heads.
3. It replays gates (the policy acts the same until it stops, so a replay is the gated run,
   :func:`deformnet_rl.scoring.gate_replay`): the run's (margin 0 and the check), that gate with every member's
   two gains required above 0 as well, and with the members' embedding-distance gains only.

It prints each gate's mean cost over the No-op's with the removed fraction's paired 95% bootstrap interval, and
writes the episodes and the member gains to ``<run>/ensemble_gate/<split>.json``.

With ``--plan min`` (or ``mean``) the run's model and the members also *plan* together: iCEM with the run's
settings on :class:`~deformnet_rl.ensemble.DeformNetEnsembleLatentEnv`, a candidate's return the minimum (mean)
over the models of each one's predicted return, each model filtering the observations itself
(:class:`~deformnet_rl.ensemble.DeformNetEnsembleMPCPolicy`). The gates replayed on those open episodes are none,
the run's model's own (its two gains > 0) and every model's (all their gains > 0); results go to
``<split>_plan_<min|mean>.json``:

    python scripts/ensemble_gate.py <run>/checkpoint.pt --members 2 --split test --plan min
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from deformnet_recipes.deformnet.deformnet_utils import (
    checkpoint_config,
    episode_options,
    make_env,
    make_planner,
    make_policy,
    make_world_model,
    trained_models,
)
from deformnet_recipes.deformnet.evaluation import evaluate_policy, noop_episodes
from deformnet_recipes.deformnet.members import train_on_run_buffer
from deformnet_rl.checkpoint import load_checkpoint
from deformnet_rl.ensemble import DeformNetEnsembleMPCPolicy
from deformnet_rl.planners import DeformNetMPCPolicy
from deformnet_rl.scoring import cost_of, gate_replay, gate_table, scored_gates
from deformnet_rl.seeding import seeded_modules


class MemberGains:
    """The run's policy, and after each of its decisions every member's gains of the chosen action.

    Each member carries its own posterior through the episode (reset at ``is_init``), filtering the embeddings
    the run's encoder gives; ``records`` holds, per decision, ``[(distance gain, reward gain) per member]``."""

    def __init__(self, policy: DeformNetMPCPolicy, members: list):
        self.policy = policy
        self.members = [DeformNetMPCPolicy(policy.encoder, m, policy.planner, stop_margin=float("-inf"),
                                           gain_start=policy.gain_start) for m in members]
        self.latents: list[dict | None] = [None] * len(members)
        self.records: list[list[tuple[float, float]]] = []

    def make_tensordict_primer(self):
        return self.policy.make_tensordict_primer()

    def reseed(self, seed: int) -> None:
        """Each episode's reseed (``deformnet_rl.seeding.reseed_episode``) reaches the run's policy (its planner,
        which the members share), as in the run's own evaluation."""
        for module in seeded_modules(policy=self.policy):
            module.reseed(seed)

    @torch.no_grad()
    def __call__(self, td):
        td = self.policy(td)
        is_init = td["is_init"]
        embedding, goal, action = td["embedding"], td["goal_embedding"], td["action"]
        row = []
        # the members' prior samples come from a fork of torch's generator: the run's policy draws what it would
        # draw without them, so its episodes are the gated run's (what the replay assumes)
        with torch.random.fork_rng():
            for k, member in enumerate(self.members):
                row.append(self._gains(k, member, td, is_init, embedding, goal, action))
        self.records.append(row)
        return td

    def _gains(self, k: int, member: DeformNetMPCPolicy, td, is_init, embedding, goal, action) -> tuple:
        """Member ``k``'s posterior after this observation, and its two gains of the chosen action."""
        wm = member.world_model
        latent = self.latents[k]
        if latent is None or bool(is_init.all()):
            latent = {"state": embedding.new_zeros(*td.batch_size, wm.state_dim),
                      "belief": embedding.new_zeros(*td.batch_size, wm.belief_dim),
                      "previous_action": torch.zeros_like(action)}
        estimate = member.state_estimator(TensorDict({**latent, "embedding": embedding, "is_init": is_init},
                                                     td.batch_size))
        state, belief = estimate["state"], estimate["belief"]
        gains = [float(member.predicted_gain(state, belief, goal, action, embedding, is_init, objective=o)
                       .reshape(-1)[0]) for o in ("embedding_distance", "sum")]
        self.latents[k] = {"state": state, "belief": belief, "previous_action": action}
        return tuple(gains)


class RecordMemberGains:
    """An ensemble policy whose ``member_gains`` are recorded per decision, in :class:`MemberGains`'s format."""

    def __init__(self, policy: DeformNetEnsembleMPCPolicy):
        self.policy = policy
        self.records: list[list[tuple[float, float]]] = []

    def make_tensordict_primer(self):
        return self.policy.make_tensordict_primer()

    reseed = MemberGains.reseed  # the wrapped policy's planner, reseeded for each episode

    def __call__(self, td):
        td = self.policy(td)
        self.records.append([tuple(float(g) for g in model) for model in td["member_gains"].reshape(-1, 2)])
        return td


def replay_plan(episodes: list[dict], metrics: list[str], noop: list[float], seed: int) -> dict:
    """The gates on ensemble-planned episodes: none, the run's model's (model 0), every model's."""
    def gated(models):  # models' two gains all > 0, as the gate's margin 0 + check
        rows = [{**ep, "predicted_gain": [min(g[0] for g in d[models]) for d in ep["member_gains"]],
                 "predicted_gain_check": [min(g[1] for g in d[models]) for d in ep["member_gains"]]}
                for ep in episodes]
        return gate_replay(rows, metrics, 0.0, check=True)

    gates = {"no gate": gate_replay(episodes, metrics, float("-inf")),
             "the run's model's gate": gated(slice(0, 1)),
             "every model's gate": gated(slice(None))}
    return scored_gates(gates, noop, seed=seed)


def replay(episodes: list[dict], metrics: list[str], noop: list[float], seed: int) -> dict:
    """Each gate's final costs, replayed, with the removed fraction of the No-op cost."""
    def gated(extra):  # the run's gate, and its check also stopping where ``extra`` (per decision) is <= 0
        rows = [{**ep, "predicted_gain_check": [min(c, x) for c, x in zip(ep["predicted_gain_check"], extra(ep),
                                                                              strict=True)]} for ep in episodes]
        return gate_replay(rows, metrics, 0.0, check=True)

    gates = {
        "no gate": gate_replay(episodes, metrics, float("-inf")),
        "gate + check (the run's)": gate_replay(episodes, metrics, 0.0, check=True),
        "+ members, both heads": gated(lambda ep: [min(min(g) for g in d) for d in ep["member_gains"]]),
        "+ members, embedding distance": gated(lambda ep: [min(g[0] for g in d) for d in ep["member_gains"]]),
    }
    return scored_gates(gates, noop, seed=seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="a finished recipe run's checkpoint.pt")
    parser.add_argument("--members", type=int, default=2, help="extra world models (default 2)")
    parser.add_argument("--split", default="test", choices=["train", "test"],
                        help="the goals to evaluate on (default: test)")
    parser.add_argument("--episodes", type=int, default=None, help="default: the run's evaluation.episodes")
    parser.add_argument("--plan", default=None, choices=["min", "mean"],
                        help="plan on the run's model and the members together, their returns reduced so")
    args = parser.parse_args()
    if args.members < 1:
        raise SystemExit(f"--members: expected a positive integer, got {args.members}")
    state = load_checkpoint(args.checkpoint)
    cfg = checkpoint_config(state)
    if cfg.planning.objective != "embedding_distance" or cfg.dynamics.model != "rssm":
        raise SystemExit(f"{args.checkpoint}: needs an RSSM planning with the embedding distance, got "
                         f"dynamics.model={cfg.dynamics.model}, planning.objective={cfg.planning.objective}")
    cfg = OmegaConf.merge(cfg, {"planning": {"stop_margin": float("-inf"), "stop_check": True}})
    run_dir = args.checkpoint.parent
    out = run_dir / "ensemble_gate"
    out.mkdir(exist_ok=True)
    env = make_env(cfg, goal_split=args.split, seed=cfg.seed + 1000)
    encoder, renderer, world_model = trained_models(cfg, state, env)
    saved = out / "members.pt"
    members = []
    if saved.exists():
        for weights in torch.load(saved, weights_only=True)[:args.members]:
            model = make_world_model(cfg, encoder, env)
            model.load_state_dict(weights)
            members.append(model.eval())
    if len(members) < args.members:
        members = train_on_run_buffer(cfg, state, run_dir, encoder, renderer, env,
                                      [cfg.seed + 1 + k for k in range(args.members)])
        torch.save([m.state_dict() for m in members], saved)
        encoder.eval()
    if args.plan:
        planner = make_planner(cfg, [world_model, *members], env.action_spec, reduce=args.plan)
        policy = RecordMemberGains(DeformNetEnsembleMPCPolicy(
            encoder.as_tensordict_module(), planner, stop_margin=float("-inf"), stop_check=True,
            gain_start="decoded" if cfg.dynamics.decode_initial else "encoder"))
    else:
        policy = MemberGains(make_policy(cfg, encoder, world_model, env, rungs=state.get("diagnostics")), members)
    episodes = args.episodes or cfg.evaluation.episodes
    seed = cfg.seed + 1000
    rows, _ = evaluate_policy(env, policy, episodes, cfg.env.max_steps, seed=seed, desc=f"evaluate ({args.split})",
                              options=episode_options(cfg, env, args.split))
    if len(policy.records) != sum(len(r["predicted_gain"]) for r in rows):
        raise RuntimeError(f"{len(policy.records)} member records for "
                           f"{sum(len(r['predicted_gain']) for r in rows)} logged decisions")
    decisions = iter(policy.records)
    for row in rows:  # the gate is open: every episode decided at each of its steps
        row["member_gains"] = [next(decisions) for _ in row["predicted_gain"]]
    metrics = list(cfg.task.metrics)
    noop = [cost_of(ep, metrics)[1] for ep in noop_episodes(rows)]
    gates = (replay_plan if args.plan else replay)(rows, metrics, noop, cfg.seed)
    cost_name = cost_of(rows[0], metrics)[0]
    planned = f"planned on the run's model and the members ({args.plan})" if args.plan else "the run's plans"
    print(f"\n{cfg.task.name}, {args.split} goals, {episodes} episodes (seed {seed} + i), {len(members)} members, "
          f"{planned}; "
          f"No-op {cost_name} {np.mean(noop):.4g}")
    print(gate_table(gates))
    path = out / (f"{args.split}_plan_{args.plan}.json" if args.plan else f"{args.split}.json")
    path.write_text(json.dumps({"episodes": rows, "noop": noop, "gates": gates, "members": len(members),
                                "plan": args.plan}, indent=1))
    print(f"results: {path}")


if __name__ == "__main__":
    main()

"""Can a run's encoder be taught to measure Chamfer distance? A probe of the planning objective's rung.

The recipe plans with the embedding distance to the goal's embedding. On Push, that distance read on the *true* next
state barely ranks what pushes do to the test goals (docs/learning.md, session 51: +0.07 and -0.12 on 8 fresh
trajectories), so no dynamics model can plan well with it there. The NeRF trains the encoder to reconstruct the
views, not to measure the task's cost. This probe asks whether an auxiliary loss that aligns embedding distances with
the stored states' true Chamfer distance (the same privileged particles the goal relabeling reads) would fix that
rung, before any of it goes into the recipe:

    python scripts/cd_alignment_probe.py <run>/checkpoint.pt --heldout h9000.pt --updates 300 [--close-loop]

It fine-tunes a copy of the run's encoder on the run's stored states (the buffer is only read) with
``mean over pairs of (d_ij / mean d - c_ij / mean c)^2`` (``deformnet_rl.objectives.ChamferAlignmentLoss``; the recipe
adds it beside the NeRF loss as ``representation.cd_alignment``), where ``d`` is the distance between two states' embeddings
(the standardised embedding the planner reads) and ``c`` their particles' Chamfer distance, ``--batch`` states an
update. No NeRF loss is kept, so this measures the objective's rung only. It then reads, for the run's encoder and the
aligned one, on the held-out trajectories: the rank correlation of embedding distance with CD over all pairs of
states, and, per goal split, the within-goal rank correlation of the distance gain on the true next state with the
true gain (``imagined_diagnostics``' ``_observed`` figures, which depend on the embeddings alone), with 95%
intervals over trajectories.

``--close-loop`` goes one rung up, the recipe's way: the buffer is re-encoded with the aligned encoder after refitting
its standardisation (``refresh_embeddings``), a fresh RSSM of the run's config is trained on it (the run's number of
dynamics updates and relabeling, seed ``seed + 1``; ``deformnet_recipes.deformnet.members``), and the run's policy
settings close the loop on the test goals with them, on the run's own evaluation episodes (seeds ``seed + 1000 + i``),
beside the run's own figure. The rung is read again after the refit.
"""
from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from deformnet_recipes.deformnet.deformnet_utils import (
    checkpoint_config,
    episode_options,
    make_env,
    make_policy,
    trained_models,
)
from deformnet_recipes.deformnet.evaluation import evaluate_policy, noop_episodes
from deformnet_recipes.deformnet.members import run_buffer, train_on_run_buffer
from deformnet_recipes.deformnet.rungs import goal_set, heldout_states, start_costs, true_costs
from deformnet_rl.checkpoint import load_checkpoint
from deformnet_rl.diagnostics import encoder_diagnostics, imagined_diagnostics
from deformnet_rl.objectives import ChamferAlignmentLoss
from deformnet_rl.scoring import cost_of, cost_reduction


def stored_states(cfg, state, run_dir: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """Every stored next state of the run's buffer: clouds ``(N, n, 6)`` and particles ``(N, P, 3)`` (read only)."""
    with run_buffer(cfg, state, run_dir) as sequences:
        stored = sequences.storage[: len(sequences)]
        return stored["next", "point_cloud"].clone(), stored["next", "particles"].clone()


def align(encoder, clouds: torch.Tensor, particles: torch.Tensor, updates: int, batch: int, lr: float, seed: int):
    """A copy of ``encoder`` fine-tuned with :class:`~deformnet_rl.objectives.ChamferAlignmentLoss` alone (module
    docstring; the loss the recipe adds beside the NeRF's as ``representation.cd_alignment``); each update's CD is
    that of its own ``batch`` states only."""
    aligned = copy.deepcopy(encoder).train()
    loss = ChamferAlignmentLoss(aligned)
    optim = torch.optim.Adam(aligned.parameters(), lr=lr)
    generator = torch.Generator().manual_seed(seed)
    losses = []
    for _ in tqdm(range(updates), desc="align", unit="update"):
        idx = torch.randperm(clouds.shape[0], generator=generator)[:batch]
        out = loss(TensorDict({"point_cloud": clouds[idx], "particles": particles[idx]}, [len(idx)]))
        optim.zero_grad()
        out["loss_cd_alignment"].backward()
        optim.step()
        losses.append(float(out["cd_alignment_error"]))
    return aligned.eval(), losses


@torch.no_grad()
def rungs(encoder, world_model, heldout, goals: dict, every: dict, horizon: int, samples: int, seed: int) -> dict:
    """The encoder's CD ranking on the held-out states and its observed distance-gain ranking per goal split."""
    B, T = heldout.batch_size
    clouds, particles = heldout_states(heldout)
    out = {"embedding_cd_spearman": encoder_diagnostics(encoder, clouds, particles)["embedding_cd_spearman"]}
    embeddings = encoder(clouds)[0].reshape(B, T + 1, -1)
    for split, goal in goals.items():
        goal_embeddings = encoder(goal["point_cloud"])[0]
        torch.manual_seed(seed)
        d = imagined_diagnostics(world_model, embeddings, heldout["action"], goal_embeddings, every[split], horizon,
                                 samples=samples, seed=seed)
        out[split] = {k: v for k, v in d.items() if k.startswith("distance_gain_spearman_observed")}
    return out


def close_loop(cfg, state, checkpoint: Path, aligned, renderer, episodes: int | None) -> dict:
    """The aligned encoder with a fresh RSSM on its embeddings, closing the loop on the test goals (``--close-loop``)."""
    env = make_env(cfg, goal_split="test", seed=cfg.seed + 1000)
    (model,) = train_on_run_buffer(cfg, state, checkpoint.parent, aligned, renderer, env, [cfg.seed + 1],
                                   same_encoder=False)
    aligned.eval()
    policy = make_policy(cfg, aligned, model, env)
    episodes = episodes or cfg.evaluation.episodes
    rows, _ = evaluate_policy(env, policy, episodes, cfg.env.max_steps, seed=cfg.seed + 1000, desc="evaluate (test)",
                              options=episode_options(cfg, env, "test"))
    env.close()
    metrics = list(cfg.task.metrics)
    noop = [cost_of(ep, metrics)[1] for ep in noop_episodes(rows)]
    costs = [cost_of(ep, metrics)[1] for ep in rows]
    out = {"costs": costs, "noop": noop, "steps": [ep["steps"] for ep in rows],
           "ratio": float(np.mean(costs) / np.mean(noop)), "reduction": cost_reduction(costs, noop, seed=cfg.seed)}
    run_metrics = checkpoint.parent / "metrics.json"
    if run_metrics.exists():
        run = json.loads(run_metrics.read_text())["methods"]["DeformNet"]["episodes"][:episodes]
        if np.allclose([cost_of(ep, metrics)[1] for ep in noop_episodes(run)], noop):
            run_costs = [cost_of(ep, metrics)[1] for ep in run]
            out["run"] = {"ratio": float(np.mean(run_costs) / np.mean(noop)),
                          "reduction": cost_reduction(run_costs, noop, seed=cfg.seed)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="a finished recipe run's checkpoint.pt")
    parser.add_argument("--heldout", type=Path, required=True, help="held-out trajectories (scripts/collect_heldout.py)")
    parser.add_argument("--updates", type=int, default=300, help="fine-tuning updates (default 300)")
    parser.add_argument("--batch", type=int, default=16, help="stored states per update (default 16)")
    parser.add_argument("--lr", type=float, default=1e-4, help="Adam's learning rate (default 1e-4)")
    parser.add_argument("--samples", type=int, default=2000, help="bootstrap resamples (0: no intervals)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--close-loop", action="store_true",
                        help="also train a fresh RSSM on the aligned embeddings and evaluate it on the test goals")
    parser.add_argument("--episodes", type=int, default=None, help="--close-loop's episodes (default: the run's)")
    args = parser.parse_args()
    if args.episodes is not None and args.episodes < 1:
        raise SystemExit(f"--episodes: expected a positive integer, got {args.episodes}")
    for name in ("updates", "batch"):
        if getattr(args, name) < (1 if name == "updates" else 3):
            raise SystemExit(f"--{name}: expected at least {1 if name == 'updates' else 3}, got {getattr(args, name)}")
    for path in (args.checkpoint, args.heldout):
        if not path.is_file():
            raise SystemExit(f"cd_alignment_probe: no file at {path}")
    state = load_checkpoint(args.checkpoint)
    cfg = checkpoint_config(state)
    if cfg.task.metrics[0] != "chamfer_distance":
        raise SystemExit(f"cd_alignment_probe: task {cfg.task.name} is scored by {cfg.task.metrics[0]}; the probe "
                         "aligns with Chamfer distance")
    env = make_env(cfg, goal_split="train", seed=cfg.seed)
    encoder, renderer, world_model = trained_models(cfg, state, env)
    encoder.eval()
    clouds, particles = stored_states(cfg, state, args.checkpoint.parent)
    if clouds.shape[0] < args.batch:
        raise SystemExit(f"{args.checkpoint.parent / 'buffer'}: {clouds.shape[0]} stored states, fewer than --batch")
    heldout = torch.load(args.heldout, weights_only=False)
    goals = {split: goal_set(env, split) for split in ("train", "test")}
    every = {split: np.concatenate([start_costs(env, heldout, g)[:, None], true_costs(env, heldout, g)], axis=1)
             for split, g in goals.items()}
    env.close()
    samples = args.samples if heldout.batch_size[0] >= 4 else 0
    horizon = int(cfg.planning.horizon)
    before = rungs(encoder, world_model, heldout, goals, every, horizon, samples, cfg.seed)
    aligned, losses = align(encoder, clouds, particles, args.updates, args.batch, args.lr, cfg.seed)
    after = rungs(aligned, world_model, heldout, goals, every, horizon, samples, cfg.seed)
    closed = refit = None
    if args.close_loop:
        closed = close_loop(cfg, state, args.checkpoint, aligned, renderer, args.episodes)
        refit = rungs(aligned, world_model, heldout, goals, every, horizon, samples, cfg.seed)
    print(f"\n{cfg.task.name}: {clouds.shape[0]} stored states, {args.updates} updates of {args.batch}; alignment loss "
          f"{np.mean(losses[:10]):.3f} (first 10) -> {np.mean(losses[-10:]):.3f} (last 10); "
          f"{heldout.batch_size[0]} held-out trajectories")
    interval = lambda d, k: f" [{d[k + '_low']:+.2f}, {d[k + '_high']:+.2f}]" if k + "_low" in d else ""  # noqa: E731
    key = "distance_gain_spearman_observed"
    print("| encoder | embedding-CD rho, held-out pairs | train goals: distance gain on the true next state | "
          "test goals: the same |\n|---|---|---|---|")
    table = [("the run's", before), ("aligned", after)] + ([("aligned, standardisation refit", refit)] if refit else [])
    for name, r in table:
        print(f"| {name} | {r['embedding_cd_spearman']:+.2f} | {r['train'][key]:+.2f}{interval(r['train'], key)} | "
              f"{r['test'][key]:+.2f}{interval(r['test'], key)} |")
    if closed:
        print(f"\nclosed loop, test goals, {len(closed['costs'])} episodes (seed {cfg.seed + 1000} + i), the run's gate "
              "settings:\n| model | cost / No-op | removed [95%] | steps |\n|---|---|---|---|")
        rows = [("aligned encoder + fresh RSSM", closed)] + ([("the run's (its metrics.json)", closed["run"])]
                                                              if "run" in closed else [])
        for name, r in rows:
            red = r["reduction"]
            steps = f"{np.mean(r['steps']):.1f}" if "steps" in r else ""
            print(f"| {name} | {r['ratio']:.2f} | {red['mean']:+.2f} [{red['low']:+.2f}, {red['high']:+.2f}] | {steps} |")
    if args.json:
        args.json.write_text(json.dumps({"task": cfg.task.name, "updates": args.updates, "batch": args.batch,
                                         "lr": args.lr, "losses": losses, "before": before, "after": after,
                                         "refit": refit, "closed_loop": closed}, indent=1))


if __name__ == "__main__":
    main()

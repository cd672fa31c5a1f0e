"""The recipe's learning diagnostics: one measurement per rung on held-out data, each round, and a figure.

Held-out data are random trajectories collected once with their own seeds and never put in the replay
buffer, plus the task's train and test goals. :func:`measure_rungs` runs every check of
:mod:`deformnet_rl.diagnostics` and the closed-loop planner on train and test goals, so that a reader can
tell which rung is broken: a NeRF no better than the background, an encoder whose distances do not rank
shapes, an RSSM worse than copying, a reward head that does not rank states on test goals, heads that rank
observed states but not what the model imagines the actions do, or a planner no better than doing nothing.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from deformnet_recipes.deformnet.deformnet_utils import unwrapped_env
from deformnet_recipes.deformnet.evaluation import save_figure
from deformnet_rl.diagnostics import (
    dynamics_diagnostics,
    encoder_diagnostics,
    goal_distance_diagnostics,
    imagined_diagnostics,
    nerf_diagnostics,
    reward_diagnostics,
)

__all__ = ["collect_heldout", "goal_set", "heldout_states", "measure_rungs", "save_rungs_figure", "start_costs",
           "true_costs"]

_HELDOUT_KEYS = ("point_cloud", "rgb", "depth", "intrinsics", "extrinsics", "particles")


@torch.no_grad()
def collect_heldout(env, trajectories: int, max_steps: int, *, seed: int) -> TensorDict:
    """``trajectories`` uniformly random episodes of ``max_steps`` steps, as a ``(B, T)`` tensordict with the
    views, depth, clouds, particles, actions and the ``next`` frames (never stored in the replay buffer)."""
    if trajectories < 1:
        raise ValueError(f"diagnostics.trajectories: expected >= 1, got {trajectories}")
    rows = []
    for i in range(trajectories):
        env.set_seed(seed + i)
        td = env.rollout(max_steps, None, break_when_any_done=False, auto_reset=True)
        keep = TensorDict({k: td[k] for k in (*_HELDOUT_KEYS, "action")}, td.batch_size)
        keep["next"] = TensorDict({k: td["next", k] for k in _HELDOUT_KEYS}, td.batch_size)
        rows.append(keep)
    return torch.stack(rows)


def goal_set(env, split: str) -> dict:
    """The split's goals: names, fused ``point_cloud (G, N, 6)`` and ``particles`` (list of ``(P, 3)``)."""
    raw = unwrapped_env(env)
    names = raw.split_goal_names(split)
    if not names:
        raise ValueError(f"goal split {split!r} of this task has no goals")
    fusion = env.transform[0]
    clouds, particles = [], []
    for name in names:
        views = raw.goal_views(name)
        td = TensorDict({k: torch.as_tensor(views[k]) for k in ("rgb", "depth", "intrinsics", "extrinsics")}, [])
        clouds.append(fusion(td)["point_cloud"])
        particles.append(views["particles"])
    return {"names": names, "point_cloud": torch.stack(clouds), "particles": particles}


def true_costs(env, heldout: TensorDict, goals: dict) -> np.ndarray:
    """``(B, T, G)`` the task's cost of every held-out next state against every goal."""
    raw = unwrapped_env(env)
    B, T = heldout.batch_size
    out = np.empty((B, T, len(goals["names"])))
    for b in range(B):
        for t in range(T):
            p = heldout["next", "particles"][b, t].numpy()
            for g, name in enumerate(goals["names"]):
                out[b, t, g] = raw.goal_cost(p, name)
    return out


def start_costs(env, heldout: TensorDict, goals: dict) -> np.ndarray:
    """``(B, G)`` the task's cost of every held-out trajectory's first state against every goal."""
    raw = unwrapped_env(env)
    return np.array([[raw.goal_cost(p.numpy(), name) for name in goals["names"]] for p in heldout["particles"][:, 0]],
                    dtype=np.float64).reshape(heldout.batch_size[0], len(goals["names"]))


def heldout_states(heldout: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
    """Every state of the held-out trajectories, in order: clouds ``(B (T+1), N, 6)``, particles ``(B (T+1), P, 3)``."""
    B, T = heldout.batch_size
    clouds = torch.cat([heldout["point_cloud"][:, :1], heldout["next", "point_cloud"]], dim=1)  # (B, T+1)
    particles = torch.cat([heldout["particles"][:, :1], heldout["next", "particles"]], dim=1)
    return clouds.reshape(B * (T + 1), *clouds.shape[2:]), particles.reshape(B * (T + 1), *particles.shape[2:])


@torch.no_grad()
def measure_rungs(cfg, encoder, renderer, world_model, heldout: TensorDict, goals: dict, costs: dict,
                  closed_loop=None, first_costs: dict | None = None) -> dict[str, float]:
    """Every rung's figure on held-out data (see the module docstring); flat ``{"rung/name": value}``.

    Args:
        goals: ``{"train": goal_set(...), "test": goal_set(...)}``; costs: the same keys, :func:`true_costs`.
        first_costs: the same keys, :func:`start_costs`; given, the ``imagined/`` rung
            (:func:`~deformnet_rl.diagnostics.imagined_diagnostics`: do the heads rank what actions did, read on
            the model's open-loop prediction, over ``planning.horizon`` steps) is measured too.
        closed_loop: optional callable ``(split, rung) -> (mean final cost, mean No-op cost)`` of the MPC
            policy; ``rung`` holds this round's figures measured before it (``planning.stop_margin=auto``
            reads its one-step error).
    """
    if heldout.batch_size.numel() == 0:
        raise ValueError("diagnostics: the held-out set is empty")
    B, T = heldout.batch_size
    out: dict[str, float] = {}
    frames = heldout.reshape(-1)[: cfg.diagnostics.nerf_frames]
    nerf = nerf_diagnostics(encoder, renderer, frames["point_cloud"], frames["rgb"], frames["depth"],
                            frames["intrinsics"], frames["extrinsics"], [list(b) for b in cfg.env.bounds])
    out.update({f"nerf/{k}": v for k, v in nerf.items()})
    states, particles = heldout_states(heldout)
    enc = encoder_diagnostics(encoder, states, particles)
    out["encoder/embedding_cd_spearman"] = enc["embedding_cd_spearman"]
    encoder.eval()
    embeddings = encoder(states)[0].reshape(B, T + 1, -1)
    dyn = dynamics_diagnostics(world_model, embeddings, heldout["action"])
    out.update({f"rssm/{k}": v for k, v in dyn.items()})
    for split, goal in goals.items():
        goal_embeddings = encoder(goal["point_cloud"])[0]
        # the planner's objective on observed states: does the distance to the goal's embedding rank them?
        near = goal_distance_diagnostics(embeddings[:, 1:].reshape(B * T, -1), goal_embeddings,
                                         costs[split].reshape(B * T, -1))
        out[f"encoder/goal_spearman_{split}"] = near["goal_spearman"]
        out[f"encoder/goal_spearman_within_goal_{split}"] = near["goal_spearman_within_goal"]
        rew = reward_diagnostics(world_model, embeddings, heldout["action"], goal_embeddings, costs[split])
        out[f"reward/spearman_{split}"] = rew["reward_spearman"]
        out[f"reward/spearman_within_goal_{split}"] = rew["reward_spearman_within_goal"]
        if first_costs is not None:
            every = np.concatenate([first_costs[split][:, None], costs[split]], axis=1)  # (B, T + 1, G)
            # its prior draws come from a fork, so adding this rung leaves every later draw (the closed loop's, the
            # MPC rounds') as it was
            device = embeddings.device
            with torch.random.fork_rng(devices=[device.index or 0] if device.type == "cuda" else []):
                # 95% intervals over the held-out trajectories where there are enough of them (planning.abstain
                # reads the lower end); the resamples draw from their own numpy generator
                samples = int(cfg.diagnostics.samples) if B >= 4 else 0
                imagined = imagined_diagnostics(world_model, embeddings, heldout["action"], goal_embeddings, every,
                                                int(cfg.planning.horizon), samples=samples, seed=int(cfg.seed))
            out.update({f"imagined/{k}_{split}": v for k, v in imagined.items() if k != "pairs"})
    if closed_loop is not None:
        for split in goals:
            cost, noop = closed_loop(split, out)
            out[f"planner/cost_{split}"], out[f"planner/noop_cost_{split}"] = cost, noop
    return out


def _rank_panel(ax, rounds, curves: dict, baseline: str, title: str) -> None:
    """A rank-correlation panel: one line per curve over rounds, the uninformed 0 dashed."""
    for (label, values), style in zip(curves.items(), ("o-", "s-", "o:", "s:"), strict=False):
        if not np.all(np.isnan(np.asarray(values, dtype=float))):
            ax.plot(rounds, values, style, label=label)
    ax.axhline(0, color="k", ls="--", label=baseline)
    ax.set_ylim(-1, 1)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)


def save_rungs_figure(history: list[dict], path: Path, *, logger=None, step: int = 0) -> Path:
    """One panel per rung, each against its trivial baseline, over training rounds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rounds = list(range(len(history)))
    get = lambda key: [h.get(key, np.nan) for h in history]  # noqa: E731
    imagined = any(k.startswith("imagined/") for h in history for k in h)
    fig, axes = plt.subplots(1, 6 if imagined else 5, figsize=(20.5 if imagined else 17, 3.2))
    ax = axes[0]
    ax.plot(rounds, get("nerf/object_psnr"), "o-", label="NeRF, object pixels")
    ax.plot(rounds, get("nerf/object_psnr_background"), "k--", label="background only")
    ax2 = ax.twinx()
    ax2.plot(rounds, get("nerf/mask_iou"), "s-", color="tab:green", label="mask IoU")
    ax2.set_ylim(0, 1)
    ax.set_title("1 NeRF: object PSNR (dB), mask IoU", fontsize=9)
    ax.legend(fontsize=7, loc="lower left"), ax2.legend(fontsize=7, loc="lower right")
    # representation.rounds=best: the rho of a round's representation that was discarded (x), and the round each
    # model's encoder comes from on the x axis ("2 (1)": round 2 uses round 1's encoder and NeRF)
    _rank_panel(axes[1], rounds, {"pairs of states": get("encoder/embedding_cd_spearman"),
                                  "to a train goal": get("encoder/goal_spearman_within_goal_train"),
                                  "to a test goal": get("encoder/goal_spearman_within_goal_test")}, "shape-blind",
                "2 encoder: Spearman(|e_d - e_d'|, CD); (-|e - e_g|, -cost)")
    for key in ("encoder/embedding_cd_spearman_discarded", "encoder/goal_spearman_within_goal_train_discarded"):
        discarded = get(key)
        if not np.all(np.isnan(discarded)):
            axes[1].plot(rounds, discarded, "x", color="tab:red", ms=8, label="discarded (rounds=best)")
            axes[1].legend(fontsize=7)
    ax = axes[2]
    last = history[-1]
    ks = sorted(int(k.split("_k")[1]) for k in last if k.startswith("rssm/rssm_error_k"))
    for r, h in enumerate(history):
        ax.plot(ks, [h.get(f"rssm/rssm_error_k{k}", np.nan) for k in ks], "o-", label=f"RSSM round {r}")
    ax.plot(ks, [last.get(f"rssm/copy_error_k{k}", np.nan) for k in ks], "k--", label="copy last")
    ax.set_xlabel("k (open-loop steps; 0: the first posterior decoded)")
    ax.set_title("3 RSSM: k-step embedding MSE", fontsize=9)
    ax.legend(fontsize=7)
    # within one goal: how the head ranks states for a fixed goal, which is what a planner asks of it
    _rank_panel(axes[3], rounds, {"train goals": get("reward/spearman_train"), "test goals": get("reward/spearman_test"),
                                  "train, within a goal": get("reward/spearman_within_goal_train"),
                                  "test, within a goal": get("reward/spearman_within_goal_test")},
                "uninformed", "4 reward head: Spearman(r^, -cost)")
    ax = axes[4]
    for split, marker in (("train", "o"), ("test", "s")):
        ax.plot(rounds, get(f"planner/cost_{split}"), f"{marker}-", label=f"MPC, {split} goals")
        ax.plot(rounds, get(f"planner/noop_cost_{split}"), f"{marker}--", color="gray", label=f"No-op, {split}")
    ax.set_title("5 closed loop: final cost", fontsize=9)
    ax.legend(fontsize=7)
    if imagined:
        # the planner's question on the model's own open-loop states: solid the imagined gains, the same heads on
        # the observed states (a perfect dynamics model) in gray
        _rank_panel(axes[5], rounds, {"distance, train": get("imagined/distance_gain_spearman_train"),
                                      "reward head, train": get("imagined/reward_gain_spearman_train"),
                                      "distance, test": get("imagined/distance_gain_spearman_test"),
                                      "reward head, test": get("imagined/reward_gain_spearman_test")},
                    "uninformed", "6 imagined: Spearman(gain^, true gain)")
        for key, style in (("distance", "o-"), ("reward", "s-")):
            values = get(f"imagined/{key}_gain_spearman_observed_train")
            if not np.all(np.isnan(values)):
                axes[5].plot(rounds, values, style, color="0.7", zorder=0,
                             label=f"{'distance' if key == 'distance' else 'reward head'}, observed, train")
        axes[5].legend(fontsize=6)
    used = get("representation/round")
    labels = [str(r) if np.isnan(u) or int(u) == r else f"{r} ({int(u)})" for r, u in zip(rounds, used, strict=True)]
    for i, ax in enumerate(axes):
        if i != 2:
            ax.set_xticks(rounds, labels)
        ax.set_xlabel(ax.get_xlabel() or "round")
    return save_figure(fig, path, "figures/rungs", logger=logger, step=step)

"""PPO baseline (paper Sec. IV-C): model-free, on a PointNet of the fused cloud and of the goal cloud.

    python -m deformnet_recipes.ppo.ppo task=synthetic_poke [key=value ...]
    deformnet-rl train method=ppo task=synthetic_poke [key=value ...]

TorchRL's ``ClipPPOLoss`` and ``GAE`` with a ``TanhNormal`` actor inside the action bounds and a separate
critic, each reading this project's PointNet (:class:`deformnet_rl.modules.PointNetEncoder`) of the current
cloud and of the goal cloud. The paper ran Stable-Baselines3's PPO; TorchRL's defaults differ from SB3's,
so ``ppo.yaml`` sets SB3's: no entropy bonus (TorchRL 0.01), critic weight 0.5 (TorchRL 1.0), an L2
critic loss (TorchRL smooth-L1), advantages normalised per minibatch, gradient norm clipped at 0.5,
10 epochs of minibatches of 64 per batch, lr 3e-4, gamma 0.99, GAE lambda 0.95.

Fair budget: by default PPO gets exactly the environment steps of DeformNet's data on the same config
(``(collect.random_trajectories + collect.rounds * collect.trajectories_per_round) * env.max_steps``) on the
train goals, goal-conditioned; ``ppo.fixed_goal=<name>`` trains on that one train goal instead, as the paper
did. It is scored like every method (:func:`deformnet_recipes.deformnet.evaluation.compare_policies`): on the
test goals and seeds, beside the No-op and Random rows. ``resume=true`` continues from the last batch.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm.auto import tqdm

from deformnet_recipes.deformnet.deformnet_utils import (
    load_resume_checkpoint,
    make_env,
    make_logger,
    validate_config,
    write_results,
)
from deformnet_recipes.deformnet.evaluation import compare_policies
from deformnet_rl.allocator import retain_freed_memory
from deformnet_rl.checkpoint import (
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from deformnet_rl.modules import PointNetEncoder

__all__ = ["CloudGoalNet", "evaluate_and_write", "make_ppo_modules", "ppo_budget", "start_ppo_run", "train_ppo",
           "validate_ppo", "main"]


class CloudGoalNet(nn.Module):
    """``(cloud (*B, N, 6), goal_cloud (*B, N, 6)) -> (*B, out_dim)``: one PointNet embeds both clouds, an
    MLP reads the two embeddings side by side (the goal is what the policy is conditioned on)."""

    def __init__(self, out_dim: int, *, embedding_dim: int, hidden: int, position_center, position_scale: float):
        super().__init__()
        self.pointnet = PointNetEncoder(deformation_dim=embedding_dim, appearance_dim=8, point_dims=(64, 128, 256),
                                        head_dims=(256,), position_center=position_center,
                                        position_scale=position_scale, embedding_latents="deformation")
        self.head = MLP(in_features=2 * embedding_dim, out_features=out_dim, num_cells=[hidden, hidden],
                        activation_class=nn.Tanh)

    def forward(self, cloud: torch.Tensor, goal_cloud: torch.Tensor) -> torch.Tensor:
        e = self.pointnet(cloud)[0]
        g = self.pointnet(goal_cloud)[0]
        return self.head(torch.cat([e, g], dim=-1))


def make_ppo_modules(cfg: DictConfig, action_spec, features: TensorDictModule | None = None,
                     feature_dim: int | None = None) -> tuple[ProbabilisticActor, TensorDictModule]:
    """The actor (``TanhNormal`` inside the action bounds; its mean when no exploration mode is set, so
    evaluation is deterministic and the collector samples) and the critic, separate networks as SB3's.

    Default: each reads the fused cloud and the goal cloud through its own :class:`CloudGoalNet`. With
    ``features`` (a module writing ``"features"`` of size ``feature_dim``, e.g. NeRF-RL's frozen image
    encoder), each is an MLP on those features instead."""
    p = cfg.ppo
    action_dim = int(action_spec.shape[-1])
    if features is None:
        lo, hi = np.asarray(cfg.env.bounds, dtype=np.float64)
        net = dict(embedding_dim=p.embedding_dim, hidden=p.hidden_dim,
                   position_center=tuple(float(c) for c in (lo + hi) / 2), position_scale=float(np.linalg.norm(hi - lo) / 4))
        keys = ["point_cloud", "goal_point_cloud"]

        def head(out_dim, out_key):
            return TensorDictModule(CloudGoalNet(out_dim, **net), in_keys=keys, out_keys=[out_key])
    else:
        def head(out_dim, out_key):
            mlp = MLP(in_features=feature_dim, out_features=out_dim, num_cells=[p.hidden_dim, p.hidden_dim],
                      activation_class=nn.Tanh)
            return TensorDictSequential(features, TensorDictModule(mlp, in_keys=["features"], out_keys=[out_key]))
    policy_net = TensorDictSequential(
        head(2 * action_dim, "policy_params"),
        TensorDictModule(NormalParamExtractor(), in_keys=["policy_params"], out_keys=["loc", "scale"]),
    )
    actor = ProbabilisticActor(policy_net, in_keys=["loc", "scale"], spec=action_spec.clone(),
                               distribution_class=TanhNormal,
                               distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
                               return_log_prob=True, default_interaction_type=InteractionType.DETERMINISTIC)
    critic = head(1, "state_value") if features is not None else ValueOperator(CloudGoalNet(1, **net), in_keys=keys)
    return actor.to(cfg.device), critic.to(cfg.device)


def ppo_budget(cfg: DictConfig) -> int:
    """Environment steps PPO may take: ``ppo.total_frames``, or DeformNet's data on the same config."""
    if cfg.ppo.total_frames is not None:
        return int(cfg.ppo.total_frames)
    c = cfg.collect
    return (c.random_trajectories + c.rounds * c.trajectories_per_round) * cfg.env.max_steps


def validate_ppo(cfg: DictConfig, budget: int) -> None:
    """Reject ``ppo.*`` values PPO cannot run with (before any work)."""
    if cfg.collect.scripted.trajectories:
        raise ValueError("collect.scripted.trajectories > 0 is the model-based recipes' collection option (DeformNet, "
                         "NeRF-dy); PPO and NeRF-RL spend their budget on their own rollouts: leave it at 0")
    p = cfg.ppo
    for key in ("frames_per_batch", "minibatch_size", "epochs", "embedding_dim", "hidden_dim"):
        value = p[key]
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"ppo.{key}: expected a positive integer, got {value!r}")
    if budget < cfg.env.max_steps:
        raise ValueError(f"ppo.total_frames: a budget of {budget} frames is less than one episode "
                         f"(env.max_steps={cfg.env.max_steps})")


def train_ppo(cfg: DictConfig, env, actor, critic, out: Path, logger, *, budget: int) -> tuple[dict, dict]:
    """PPO on ``env`` for ``budget`` frames (equal batches of whole episodes, at most ``ppo.frames_per_batch``
    each), checkpointed to ``out/checkpoint.pt`` after every batch and resumed from it with ``resume=true``.

    Returns:
        ``(progress, stages)``: frames and updates done, and the training wall time.
    """
    p = cfg.ppo
    ckpt_path = out / "checkpoint.pt"
    # deactivate_vmap: the PointNet checks its input for NaN, a data-dependent branch vmap cannot trace
    advantage = GAE(gamma=p.gamma, lmbda=p.gae_lambda, value_network=critic, average_gae=False, deactivate_vmap=True)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=p.clip_epsilon, entropy_bonus=p.entropy_coeff > 0,
                       entropy_coeff=p.entropy_coeff if p.entropy_coeff > 0 else None, critic_coeff=p.critic_coeff,
                       loss_critic_type=p.loss_critic_type, normalize_advantage=p.normalize_advantage)
    trainable = [q for q in loss.parameters() if q.requires_grad]
    optim = torch.optim.Adam(trainable, lr=p.lr)
    progress = {"frames": 0, "updates": 0}
    stages: dict[str, float] = {}

    def checkpoint() -> None:
        save_checkpoint({"progress": dict(progress), "actor": actor.state_dict(), "critic": critic.state_dict(),
                         "optim": optim.state_dict(), "rng": rng_state(), "stages": stages,
                         "config": OmegaConf.to_container(cfg, resolve=True)}, ckpt_path)

    if cfg.resume and ckpt_path.exists():
        state = load_resume_checkpoint(ckpt_path)
        actor.load_state_dict(state["actor"])
        critic.load_state_dict(state["critic"])
        optim.load_state_dict(state["optim"])
        progress.update(state["progress"])
        stages.update(state["stages"])
        set_rng_state(state["rng"])
        print(f"resumed from {ckpt_path}: {progress}")

    steps = cfg.env.max_steps
    # the budget in equal batches of whole episodes, each at most ppo.frames_per_batch (SB3's n_steps) if it can
    batches = math.ceil(budget / p.frames_per_batch)
    per_batch = max(steps, budget // batches // steps * steps)
    usable = budget // per_batch * per_batch
    remaining = usable - progress["frames"]
    if usable < budget and progress["frames"] < usable:
        print(f"ppo: {budget} frames do not split into whole episodes of {steps} in {batches} batch(es); training on "
              f"{usable} ({usable // per_batch} x {per_batch})")
    t0 = time.perf_counter()
    if remaining > 0:
        collector = Collector(env, actor, frames_per_batch=per_batch, total_frames=remaining, split_trajs=False,
                              exploration_type=InteractionType.RANDOM)
        collector.set_seed(cfg.seed + progress["frames"])
        buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(per_batch),
                                        sampler=SamplerWithoutReplacement(), batch_size=min(p.minibatch_size, per_batch))
        bar = tqdm(total=usable, initial=progress["frames"], desc="ppo", unit="frame")
        for batch in collector:
            batch = batch.reshape(-1)
            batch.set(("next", "reward"), batch.get(("next", "reward")) * p.reward_scale)
            with torch.no_grad():
                advantage(batch)  # once per batch, with the values of collection time (as SB3)
            buffer.empty()
            buffer.extend(batch)
            for _ in range(p.epochs):
                for minibatch in buffer:
                    losses = loss(minibatch)
                    total = losses["loss_objective"] + losses["loss_critic"] + losses.get("loss_entropy", 0.0)
                    optim.zero_grad()
                    total.backward()
                    nn.utils.clip_grad_norm_(trainable, p.max_grad_norm)
                    optim.step()
                    progress["updates"] += 1
            progress["frames"] += batch.numel()
            collector.update_policy_weights_()
            episode_reward = float(batch.get(("next", "reward")).sum() / max(1, int(batch.get(("next", "done")).sum())))
            if logger is not None:
                logger.log_scalar("ppo/episode_reward", episode_reward, step=progress["frames"])
                logger.log_scalar("ppo/loss_critic", float(losses["loss_critic"].detach()), step=progress["frames"])
            bar.update(batch.numel())
            bar.set_postfix(episode_reward=f"{episode_reward:.3f}")
            checkpoint()
        bar.close()
        collector.shutdown()
    stages["train"] = stages.get("train", 0.0) + time.perf_counter() - t0
    checkpoint()
    return progress, stages


def evaluate_and_write(cfg: DictConfig, out: Path, actor, label: str, logger, stages: dict, info: dict, *,
                       fixed_goal: str | None = None) -> dict:
    """Score the trained ``actor`` (its mean action) as ``label`` on the evaluation goals beside No-op and
    Random, and write ``metrics.json``/``metrics.md`` (``info`` goes into the stages record). ``fixed_goal``:
    the one goal it trained on, if any, for the printed summary."""
    t0 = time.perf_counter()
    test_env = make_env(cfg, goal_split=cfg.evaluation.goal_split, seed=cfg.seed + 1000)
    results, table = compare_policies(cfg, test_env, {label: actor.eval()}, strips_dir=out, logger=logger)
    stages["evaluate"] = time.perf_counter() - t0
    write_results(out, results, table, {"seconds": stages, label.lower().replace("-", "_"): info})
    goal = f"goal {fixed_goal!r} only" if fixed_goal else "the train goals"
    print(f"\n{cfg.task.name} ({cfg.preset.name} preset), {label} trained on {info['frames']} env steps on {goal}; "
          f"{cfg.evaluation.episodes} episodes on {cfg.evaluation.goal_split} goals:\n{table}\n")
    print(f"results: {out / 'metrics.json'}, {out / 'metrics.md'}")
    test_env.close()
    return results


def start_ppo_run(cfg: DictConfig) -> tuple[int, object, Path, object]:
    """What the PPO-trained recipes (PPO, NeRF-RL) start with: the budget, the checked config, the train
    env (the train goals or ``ppo.fixed_goal``), the run folder and the logger; bad values stop here."""
    retain_freed_memory()  # large temporaries reuse the heap (deformnet_rl.allocator)
    budget = ppo_budget(cfg)
    try:
        validate_config(cfg)
        validate_ppo(cfg, budget)
        env = make_env(cfg, goal_split=cfg.ppo.fixed_goal or "train", seed=cfg.seed)
    except ValueError as err:
        raise SystemExit(f"deformnet-rl train: {err}") from None
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    return budget, env, out, make_logger(cfg, out)


@hydra.main(config_path=".", config_name="ppo", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    budget, env, out, logger = start_ppo_run(cfg)
    actor, critic = make_ppo_modules(cfg, env.action_spec)
    progress, stages = train_ppo(cfg, env, actor, critic, out, logger, budget=budget)
    env.close()
    return evaluate_and_write(cfg, out, actor, "PPO", logger, stages,
                              {"frames": progress["frames"], "budget": budget, "updates": progress["updates"]},
                              fixed_goal=cfg.ppo.fixed_goal)


if __name__ == "__main__":
    main()

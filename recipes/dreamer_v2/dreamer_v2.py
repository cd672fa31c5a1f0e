"""Dreamer-V2 baseline (paper Sec. IV-C; Hafner et al. 2021): an image world model and an actor-critic
learned in its imagination, conditioned on the goal.

    python -m deformnet_recipes.dreamer_v2.dreamer_v2 task=synthetic_poke [key=value ...]
    deformnet-rl train method=dreamer_v2 task=synthetic_poke [key=value ...]

Built from TorchRL's Dreamer pieces, set to V2's choices (``dreamer:`` in the recipe's ``config.yaml``):

- **Encoder**: this project's multi-view 2-D CNN (:class:`deformnet_rl.modules.MultiViewCNNEncoder`) over
  the RGB views; the goal views go through the same encoder (the goal embedding).
- **RSSM**: TorchRL's ``RSSMPriorV3``/``RSSMPosteriorV3`` (categorical latents, straight-through) through
  ``RSSMRolloutV3``. The goal embedding rides at the end of the ``belief`` (:class:`GoalCarryingPrior`
  passes it through every transition unchanged), so that TorchRL's imagination env, actor and value losses,
  which carry only ``state`` and ``belief``, see the goal: the actor, the critic, the reward and the
  continue heads all read ``[state | belief | goal embedding]``, as the paper's Dreamer-V2 (Sec. IV-D).
- **World-model loss**: ``DreamerV3ModelLoss`` with ``kl_mode="separate"`` (V2's KL balancing: 0.8 on the
  prior's term, 0.2 on the posterior's, each summed over the categoricals), ``free_bits`` 1 nat, image
  reconstruction as a plain L2 (``reco_symlog=False``; TorchRL's image decoder), a continue head trained on
  the env's ``terminated`` (success). Its reward term is symlog-MSE or two-hot only; V2's is a plain MSE,
  computed here beside it (the TorchRL term weighted 0).
- **Behaviour**: ``DreamerV3ActorLoss`` with V2's continuous-control settings: dynamics backpropagation
  (``use_reinforce=False``), entropy 1e-4, no return normalisation (a V3 addition), TD(lambda) returns from
  the slow critic; the critic regresses them with V2's plain MSE (``DreamerV3ValueLoss`` offers symlog-MSE
  and two-hot only, so that loss is written here), the slow critic copied every ``slow_critic_every``
  updates.

Fair budget: the environment steps of DeformNet's data on the same config: ``collect.random_trajectories``
random trajectories, then ``collect.rounds`` rounds of ``collect.trajectories_per_round`` trajectories
collected by the actor (sampling), each round after ``dreamer.updates`` updates. Train goals only (no
hindsight relabelling). It is scored like every method
(:func:`deformnet_recipes.deformnet.evaluation.compare_policies`), with the actor's mean action.
``resume=true`` continues from the last finished stage (the buffer and the models are checkpointed).
"""
from __future__ import annotations

import copy
import time
from pathlib import Path

import hydra
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictModuleBase,
)
from torch import nn
from torchrl.data import Composite, LazyMemmapStorage, TensorDictReplayBuffer, Unbounded
from torchrl.data.replay_buffers.samplers import SliceSampler
from torchrl.envs import TensorDictPrimer, TransformedEnv
from torchrl.envs.model_based.dreamer import DreamerEnv
from torchrl.modules import MLP, DreamerV3ImageDecoder, RSSMRolloutV3, WorldModelWrapper
from torchrl.modules.distributions import TanhNormal
from torchrl.modules.models.model_based import DreamerActor
from torchrl.objectives import DreamerV3ActorLoss, DreamerV3ModelLoss
from torchrl.objectives.utils import ValueEstimators
from tqdm.auto import tqdm

from deformnet_recipes.deformnet.deformnet import Periodic, collect
from deformnet_recipes.deformnet.deformnet_utils import (
    load_resume_checkpoint,
    make_env,
    make_logger,
    validate_config,
)
from deformnet_recipes.ppo.ppo import evaluate_and_write, ppo_budget
from deformnet_rl.allocator import retain_freed_memory
from deformnet_rl.checkpoint import rng_state, save_checkpoint, set_rng_state
from deformnet_rl.modules import MultiViewCNNEncoder
from deformnet_rl.modules.rssm import CategoricalRSSMPrior, RSSMPosteriorV3

__all__ = ["DreamerV2Agent", "DreamerV2Policy", "DreamerV2Trainer", "GoalCarryingPrior", "GoalStrippingPosterior", "main",
           "validate_dreamer"]


class GoalCarryingPrior(nn.Module):
    """``(z, [h | e_g], a) -> (prior logits, z^, [h' | e_g])``: the RSSM prior with the goal embedding carried
    unchanged at the end of the belief, so every module that reads ``belief`` is goal-conditioned."""

    def __init__(self, prior: CategoricalRSSMPrior, goal_dim: int):
        super().__init__()
        self.prior, self.goal_dim = prior, int(goal_dim)

    def forward(self, state, belief, action):
        h, goal = belief[..., :-self.goal_dim], belief[..., -self.goal_dim:]
        logits, state, h = self.prior(state, h, action)
        return logits, state, torch.cat([h, goal], dim=-1)


class GoalStrippingPosterior(nn.Module):
    """``([h | e_g], e) -> (posterior logits, z)``: the posterior reads the recurrent part only."""

    def __init__(self, posterior: RSSMPosteriorV3, goal_dim: int):
        super().__init__()
        self.posterior, self.goal_dim = posterior, int(goal_dim)

    def forward(self, belief, embedding):
        return self.posterior(belief[..., :-self.goal_dim], embedding)


def _mlp(in_features: int, out_features: int, hidden: int, depth: int) -> MLP:
    return MLP(in_features=in_features, out_features=out_features, num_cells=[hidden] * depth,
               activation_class=nn.ELU)


class DreamerV2Agent(nn.Module):
    """Every network of the baseline, and the TensorDict wiring TorchRL's Dreamer losses expect.

    Keys (a ``(B, T)`` batch of whole trajectories): ``rgb``, ``goal_rgb``, ``action``, ``("next", "rgb")``,
    ``("next", "reward")``, ``("next", "terminated")``; :meth:`world_model` writes ``state``/``belief``
    (the latent of ``rgb``), ``("next", ...)`` ``state``, ``belief``, ``prior_logits``,
    ``posterior_logits``, ``pixels`` (target), ``reco_pixels``, ``reward``, ``continue_pred``.
    """

    def __init__(self, cfg: DictConfig, num_views: int, action_spec):
        super().__init__()
        d = cfg.dreamer
        self.action_dim = int(action_spec.shape[-1])
        self.num_views, self.image_size = int(num_views), int(d.image_size)
        self.encoder = MultiViewCNNEncoder(num_views, deformation_dim=d.embedding_dim // 2,
                                           appearance_dim=d.embedding_dim - d.embedding_dim // 2,
                                           channels=tuple(d.cnn_channels), feature_dim=d.hidden_dim)
        self.goal_dim = self.encoder.embedding_dim
        self.state_dim = d.num_categoricals * d.num_classes
        self.belief_dim = d.belief_dim + self.goal_dim  # [h | e_g]
        prior = CategoricalRSSMPrior(self.action_dim, hidden_dim=d.hidden_dim, belief_dim=d.belief_dim,
                                     num_categoricals=d.num_categoricals, num_classes=d.num_classes, unimix=0.0)
        posterior = RSSMPosteriorV3(hidden_dim=d.hidden_dim, num_categoricals=d.num_categoricals,
                                    num_classes=d.num_classes, rnn_hidden_dim=d.belief_dim,
                                    obs_embed_dim=self.goal_dim)
        self.prior = GoalCarryingPrior(prior, self.goal_dim)
        self.posterior = GoalStrippingPosterior(posterior, self.goal_dim)
        features = self.state_dim + self.belief_dim
        self.decoder = DreamerV3ImageDecoder(features - self.goal_dim, image_shape=(3 * num_views,) + (self.image_size,) * 2,
                                             depth=d.decoder_depth, mults=tuple(d.decoder_mults), num_blocks=1)
        self.reward_head = _mlp(features, 1, d.hidden_dim, 2)
        self.continue_head = _mlp(features, 1, d.hidden_dim, 2)
        self.value_head = _mlp(features, 1, d.hidden_dim, 2)
        self.actor_net = DreamerActor(out_features=self.action_dim, depth=2, num_cells=d.hidden_dim,
                                      activation_class=nn.ELU)
        self.rollout = RSSMRolloutV3(
            TensorDictModule(self.prior, in_keys=["state", "belief", "action"],
                             out_keys=[("next", "prior_logits"), ("next", "state"), ("next", "belief")]),
            TensorDictModule(self.posterior, in_keys=[("next", "belief"), ("next", "encoded_latents")],
                             out_keys=[("next", "posterior_logits"), ("next", "state")]),
            reset_key=None,  # whole trajectories from their first frame: the start latent is set below
        )
        low, high = action_spec.space.low, action_spec.space.high
        # the actor reads [z | h | e_g] (DreamerActor concatenates its inputs), TanhNormal inside the bounds;
        # its mean when no exploration mode is set (evaluation), a sample under InteractionType.RANDOM
        self.actor = ProbabilisticTensorDictSequential(
            TensorDictModule(self.actor_net, in_keys=["state", "belief"], out_keys=["loc", "scale"]),
            ProbabilisticTensorDictModule(in_keys=["loc", "scale"], out_keys=["action"],
                                          default_interaction_type=InteractionType.DETERMINISTIC,
                                          distribution_class=TanhNormal,
                                          distribution_kwargs={"low": low, "high": high}),
        )
        self.value = TensorDictModule(_Cat(self.value_head), in_keys=["state", "belief"], out_keys=["state_value"])
        self.slow_value = copy.deepcopy(self.value).requires_grad_(False)

    # -- pieces ------------------------------------------------------------------------------------------
    def pixels(self, rgb: torch.Tensor) -> torch.Tensor:
        """The reconstruction target: ``(*B, V, H, W, 3)`` uint8 -> ``(*B, 3V, S, S)`` floats in [0, 1]."""
        batch = rgb.shape[:-4]
        x = rgb.reshape(-1, *rgb.shape[-3:]).permute(0, 3, 1, 2).float() / 255.0
        if x.shape[-1] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="area")
        return x.reshape(*batch, 3 * self.num_views, self.image_size, self.image_size)

    def initial_latent(self, embedding: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The latent of an episode's first frame: ``h_0 = f(0, 0, 0)``, ``z_0 ~ q(z | h_0, e_0)``."""
        zeros = embedding.new_zeros
        batch = embedding.shape[:-1]
        _, _, belief = self.prior(zeros(*batch, self.state_dim), torch.cat([zeros(*batch, self.belief_dim - self.goal_dim),
                                  goal], -1), zeros(*batch, self.action_dim))
        _, state = self.posterior(belief, embedding)
        return state, belief

    def heads(self, state: torch.Tensor, belief: torch.Tensor) -> dict:
        x = torch.cat([state, belief], dim=-1)
        return {"reward": self.reward_head(x), "continue_pred": self.continue_head(x)}

    # -- the world model as TorchRL's DreamerV3ModelLoss calls it ---------------------------------------
    def world_model(self, td: TensorDictBase) -> TensorDictBase:
        B, T = td.batch_size
        embedding = self.encoder(td.get(("next", "rgb")))[0]
        first = self.encoder(td.get("rgb")[:, 0])[0]
        goal = self.encoder(td.get("goal_rgb")[:, 0])[0]
        state0, belief0 = self.initial_latent(first, goal)
        zeros = state0.new_zeros
        seq = TensorDict({
            "state": torch.cat([state0[:, None], zeros(B, T - 1, self.state_dim)], 1),
            "belief": torch.cat([belief0[:, None], zeros(B, T - 1, self.belief_dim)], 1),
            "action": td.get("action"),
            ("next", "encoded_latents"): embedding,
        }, [B, T])
        seq = self.rollout(seq)
        nxt = seq.get("next")
        for key in ("state", "belief", "prior_logits", "posterior_logits"):
            td.set(("next", key), nxt.get(key))
        td.set("state", seq.get("state"))
        td.set("belief", seq.get("belief"))
        td.set(("next", "pixels"), self.pixels(td.get(("next", "rgb"))))
        td.set(("next", "reco_pixels"),
               self.decoder(nxt.get("state"), nxt.get("belief")[..., :-self.goal_dim]))
        for key, value in self.heads(nxt.get("state"), nxt.get("belief")).items():
            td.set(("next", key), value)
        return td


class _Cat(nn.Module):
    """``(state, belief) -> net([state | belief])``."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, state, belief):
        return self.net(torch.cat([state, belief], dim=-1))


class _WorldModelModule(TensorDictModuleBase):
    """:meth:`DreamerV2Agent.world_model` as the ``TensorDictModule`` ``DreamerV3ModelLoss`` takes."""

    def __init__(self, agent: DreamerV2Agent):
        super().__init__()
        self.agent = agent
        self.in_keys = ["rgb", "goal_rgb", "action", ("next", "rgb")]
        self.out_keys = [("next", k) for k in ("state", "belief", "prior_logits", "posterior_logits", "pixels",
                                               "reco_pixels", "reward", "continue_pred")]

    def forward(self, td):
        return self.agent.world_model(td)


def make_imagination_env(agent: DreamerV2Agent, action_spec) -> DreamerEnv:
    """TorchRL's ``DreamerEnv`` over the prior (with the goal in the belief) and the reward head."""
    transition = TensorDictModule(agent.prior, in_keys=["state", "belief", "action"],
                                  out_keys=["prior_logits", "state", "belief"])
    reward = TensorDictModule(_Cat(agent.reward_head), in_keys=["state", "belief"], out_keys=["reward"])
    env = DreamerEnv(world_model=WorldModelWrapper(transition, reward), prior_shape=torch.Size([agent.state_dim]),
                     belief_shape=torch.Size([agent.belief_dim]))
    latent = Composite(state=Unbounded((agent.state_dim,)), belief=Unbounded((agent.belief_dim,)))
    env.action_spec = action_spec.clone()
    env.observation_spec = latent.clone()
    env.state_spec = latent.clone()
    env.reward_spec = Unbounded((1,))
    return env


class _Continuation(TensorDictModuleBase):
    """The continue head as the actor loss reads it: the probability that the episode goes on."""

    def __init__(self, agent: DreamerV2Agent):
        super().__init__()
        self.net = _Cat(agent.continue_head)
        self.in_keys, self.out_keys = ["state", "belief"], ["continuation"]

    def forward(self, td):
        td.set("continuation", torch.sigmoid(self.net(td.get("state"), td.get("belief"))))
        return td


class DreamerV2Policy(TensorDictModuleBase):
    """Acting in the real env: filter the views with the posterior, act with the actor.

    Reads ``rgb``, ``goal_rgb``, ``is_init`` (TorchRL's ``InitTracker``) and the latent carried by
    :meth:`make_tensordict_primer` (``state``, ``belief``, ``previous_action``); writes ``action`` and the
    updated latent under ``"next"``. The action is the actor's mean unless an exploration mode is set.
    """

    def __init__(self, agent: DreamerV2Agent):
        super().__init__()
        self.agent = agent
        self.in_keys = ["rgb", "goal_rgb", "is_init", "state", "belief", "previous_action"]
        self.out_keys = ["action", "state", "belief", ("next", "state"), ("next", "belief"),
                         ("next", "previous_action")]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        a = self.agent
        return TensorDictPrimer(Composite(state=Unbounded((a.state_dim,)), belief=Unbounded((a.belief_dim,)),
                                          previous_action=Unbounded((a.action_dim,))), default_value=0.0)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        a = self.agent
        with torch.no_grad():
            embedding = a.encoder(td.get("rgb"))[0]
            goal = a.encoder(td.get("goal_rgb"))[0]
            start_state, start_belief = a.initial_latent(embedding, goal)
            state, belief = td.get("state", None), td.get("belief", None)
            if state is None:
                state, belief = start_state, start_belief
            else:
                is_init = td.get("is_init", None)
                if is_init is None:
                    raise ValueError("DreamerV2Policy: the tensordict carries 'state' but no 'is_init'; add "
                                     "torchrl.envs.InitTracker to the environment so episode starts reset the latent")
                _, _, stepped = a.prior(state, belief, td.get("previous_action"))
                _, filtered = a.posterior(stepped, embedding)
                init = is_init.reshape(*td.batch_size, 1).bool()
                state = torch.where(init, start_state, filtered)
                belief = torch.where(init, start_belief, stepped)
            latent = TensorDict({"state": state, "belief": belief}, td.batch_size)
            action = a.actor(latent).get("action")
        td.set("state", state)
        td.set("belief", belief)
        td.set("action", action)
        td.set(("next", "state"), state)
        td.set(("next", "belief"), belief)
        td.set(("next", "previous_action"), action)
        return td


def validate_dreamer(cfg: DictConfig) -> None:
    """Reject ``dreamer.*`` values the baseline cannot run with (before any work)."""
    if cfg.collect.scripted.trajectories:
        raise ValueError("collect.scripted.trajectories > 0 is the model-based recipes' collection option (DeformNet, "
                         "NeRF-dy); Dreamer-V2 collects random trajectories, then with its actor: leave it at 0")
    d = cfg.dreamer
    for key in ("updates", "batch_size", "embedding_dim", "hidden_dim", "belief_dim", "num_categoricals",
                "num_classes", "image_size", "decoder_depth", "slow_critic_every"):
        value = d[key]
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"dreamer.{key}: expected a positive integer, got {value!r}")
    if not 0.0 <= d.kl_balance <= 1.0:
        raise ValueError(f"dreamer.kl_balance: expected a weight in [0, 1], got {d.kl_balance!r}")
    if d.embedding_dim < 2:
        raise ValueError(f"dreamer.embedding_dim: expected >= 2, got {d.embedding_dim}")
    if d.image_size % 2 ** len(d.decoder_mults):
        raise ValueError(f"dreamer.image_size: {d.image_size} must divide by 2**len(dreamer.decoder_mults) = "
                         f"{2 ** len(d.decoder_mults)}")
    if d.imagination_horizon is not None and (not isinstance(d.imagination_horizon, int) or d.imagination_horizon < 1):
        raise ValueError(f"dreamer.imagination_horizon: expected a positive integer or null, got {d.imagination_horizon!r}")


class DreamerV2Trainer:
    """The three optimisers and one update of each (V2's order: world model, then actor, then critic).

    :meth:`step` takes a ``(B, T)`` batch of whole trajectories (the keys of :class:`DreamerV2Agent`,
    rewards unscaled) and returns the losses and the mean imagined return of the start states as floats.
    Usable in a loop of one's own: ``trainer = DreamerV2Trainer(cfg, agent, env.action_spec)``, then
    ``trainer.step(batch)`` per update and ``DreamerV2Policy(agent)`` to act.
    """

    def __init__(self, cfg: DictConfig, agent: DreamerV2Agent, action_spec):
        d = cfg.dreamer
        self.cfg, self.agent, self.d = cfg, agent, d
        self.model_loss = DreamerV3ModelLoss(
            _WorldModelModule(agent), kl_mode="separate", lambda_kl=d.kl_scale, lambda_dynamic=d.kl_balance,
            lambda_representation=1.0 - d.kl_balance, free_bits=d.free_nats, reco_symlog=False, reco_loss="l2",
            reward_two_hot=False, lambda_reward=0.0, lambda_continue=d.continue_scale, detach_output=False)
        self.actor_loss = DreamerV3ActorLoss(
            agent.actor, agent.slow_value, make_imagination_env(agent, action_spec),
            continuation_model=_Continuation(agent) if d.continue_scale > 0 else None,
            imagination_horizon=d.imagination_horizon or cfg.env.max_steps, discount_loss=True,
            entropy_bonus=d.actor_entropy, use_reinforce=False, return_normalization=False)
        self.actor_loss.make_value_estimator(ValueEstimators.TDLambda, gamma=d.gamma, lmbda=d.lmbda)
        model_params = [*agent.encoder.parameters(), *agent.prior.parameters(), *agent.posterior.parameters(),
                        *agent.decoder.parameters(), *agent.reward_head.parameters(),
                        *agent.continue_head.parameters()]
        self.model_params, self.actor_params = model_params, list(agent.actor_net.parameters())
        self.value_params = list(agent.value_head.parameters())
        self.model_optim = torch.optim.Adam(model_params, lr=d.model_lr, eps=1e-5)
        self.actor_optim = torch.optim.Adam(self.actor_params, lr=d.actor_lr, eps=1e-5)
        self.value_optim = torch.optim.Adam(self.value_params, lr=d.critic_lr, eps=1e-5)
        self.updates = 0

    def optimisers(self) -> dict:
        return {"model": self.model_optim, "actor": self.actor_optim, "value": self.value_optim}

    def step(self, batch: TensorDictBase) -> dict:
        d, agent = self.d, self.agent
        batch.set(("next", "reward"), batch.get(("next", "reward")) * d.reward_scale)
        batch.set(("next", "terminated"), batch.get(("next", "terminated")).bool())
        losses, out = self.model_loss(batch)
        # V2's reward head: a unit-variance Gaussian, i.e. a plain MSE on the (scaled) reward
        reward_loss = (out.get(("next", "reward")) - out.get(("next", "true_reward"))).pow(2).mean()
        model_total = (losses["loss_model_reco"] + losses["loss_model_dynamic"] + losses["loss_model_representation"]
                       + losses.get("loss_model_continue", 0.0) + reward_loss).squeeze()
        self.model_optim.zero_grad()
        model_total.backward()
        nn.utils.clip_grad_norm_(self.model_params, d.grad_clip)
        self.model_optim.step()

        # imagination from every posterior latent of the batch (the first frames' and the next frames')
        starts = torch.cat([out.get("state")[:, :1], out.get(("next", "state"))], 1).detach()
        beliefs = torch.cat([out.get("belief")[:, :1], out.get(("next", "belief"))], 1).detach()
        start = TensorDict({"state": starts.reshape(-1, agent.state_dim),
                            "belief": beliefs.reshape(-1, agent.belief_dim)}, [starts.shape[0] * starts.shape[1]])
        # (the actor loss holds the imagination env's parameters out: the dynamics gradient reaches the actor only)
        actor_losses, imagined = self.actor_loss(start)
        self.actor_optim.zero_grad()
        actor_losses["loss_actor"].backward()
        nn.utils.clip_grad_norm_(self.actor_params, d.grad_clip)
        self.actor_optim.step()

        # the critic: V2's MSE to the (slow critic's) lambda returns on the imagined states, discount-weighted
        imagined = imagined.detach()
        value = agent.value(imagined.select("state", "belief")).get("state_value")
        target = imagined.get("lambda_target")
        weight = imagined.get("discount_weight")
        value_loss = (0.5 * weight * (value - target).pow(2)).mean()
        self.value_optim.zero_grad()
        value_loss.backward()
        nn.utils.clip_grad_norm_(self.value_params, d.grad_clip)
        self.value_optim.step()
        self.updates += 1
        if self.updates % d.slow_critic_every == 0:
            agent.slow_value.load_state_dict(agent.value.state_dict())
        scalars = {"reco": losses["loss_model_reco"], "reward": reward_loss,
                   "kl": losses["loss_model_dynamic"] + losses["loss_model_representation"],
                   "actor": actor_losses["loss_actor"], "value": value_loss, "imagined_return": target[..., 0, :].mean()}
        return {key: float(value.detach()) for key, value in scalars.items()}


def _make_buffer(cfg: DictConfig, out: Path) -> TensorDictReplayBuffer:
    """Whole trajectories (every one starts at its first frame), on disk under ``out/buffer``."""
    storage = LazyMemmapStorage(cfg.collect.buffer_size, scratch_dir=out / "buffer" / "storage", existsok=True)
    steps = cfg.env.max_steps
    return TensorDictReplayBuffer(storage=storage, batch_size=cfg.dreamer.batch_size * steps,
                                  sampler=SliceSampler(slice_len=steps, traj_key=("collector", "traj_ids"),
                                                       strict_length=True, cache_values=True))


_KEYS = ("rgb", "goal_rgb", "action", ("next", "rgb"), ("next", "reward"), ("next", "terminated"))


@hydra.main(config_path=".", config_name="dreamer_v2", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    retain_freed_memory()  # large temporaries reuse the heap (deformnet_rl.allocator)
    budget = ppo_budget(cfg)
    try:
        validate_config(cfg)
        validate_dreamer(cfg)
        env = make_env(cfg, goal_split="train", seed=cfg.seed)
    except ValueError as err:
        raise SystemExit(f"deformnet-rl train: {err}") from None
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    logger = make_logger(cfg, out)
    num_views = int(env.observation_spec["rgb"].shape[-4])
    agent = DreamerV2Agent(cfg, num_views, env.action_spec).to(cfg.device)
    trainer = DreamerV2Trainer(cfg, agent, env.action_spec)
    policy = DreamerV2Policy(agent)
    buffer = _make_buffer(cfg, out)
    steps = cfg.env.max_steps
    progress = {"collected": 0, "next_traj_id": 0, "round": 0, "updates_in_round": 0}
    stages: dict[str, float] = {}
    ckpt_path = out / "checkpoint.pt"

    def checkpoint() -> None:
        buffer.dumps(out / "buffer")
        save_checkpoint({"progress": dict(progress), "agent": agent.state_dict(),
                         "optim": {k: o.state_dict() for k, o in trainer.optimisers().items()},
                         "updates": trainer.updates, "rng": rng_state(), "stages": stages,
                         "config": OmegaConf.to_container(cfg, resolve=True)}, ckpt_path)

    if cfg.resume and ckpt_path.exists():
        state = load_resume_checkpoint(ckpt_path)
        agent.load_state_dict(state["agent"])
        for k, o in trainer.optimisers().items():
            o.load_state_dict(state["optim"][k])
        trainer.updates = state["updates"]
        progress.update(state["progress"])
        stages.update(state["stages"])
        buffer.loads(out / "buffer")
        set_rng_state(state["rng"])
        print(f"resumed from {ckpt_path}: {progress}")

    periodic = Periodic(checkpoint, cfg.checkpoint_every)
    c, d = cfg.collect, cfg.dreamer
    for round_ in range(progress["round"], c.rounds + 1):
        target = c.random_trajectories + round_ * c.trajectories_per_round
        t0 = time.perf_counter()
        if round_ == 0:
            collect(env, None, target, steps, buffer, 1, progress, "collect (random)", periodic, keep=("goal_rgb",))
        else:
            run_env = TransformedEnv(env, policy.make_tensordict_primer(), auto_unwrap=False)
            agent.eval()  # the collector samples the actor (its default exploration type is RANDOM)
            collect(run_env, policy, target, steps, buffer, 1, progress, f"collect (round {round_}, actor)",
                    periodic, keep=("goal_rgb",))
        stages["collect"] = stages.get("collect", 0.0) + time.perf_counter() - t0
        agent.train()
        t0 = time.perf_counter()
        bar = tqdm(total=d.updates, initial=progress["updates_in_round"], desc=f"dreamer (round {round_})",
                   unit="update")
        while progress["updates_in_round"] < d.updates:
            batch = buffer.sample().select(*_KEYS).reshape(d.batch_size, steps).to(cfg.device)
            info = trainer.step(batch)
            progress["updates_in_round"] += 1
            bar.update(1)
            if progress["updates_in_round"] % d.log_every == 0:
                bar.set_postfix(reco=f"{info['reco']:.3g}", reward=f"{info['reward']:.3g}",
                                ret=f"{info['imagined_return']:.3g}")
                if logger is not None:
                    for key, value in info.items():
                        logger.log_scalar(f"dreamer/{key}", value, step=trainer.updates)
            periodic()
        bar.close()
        stages["train"] = stages.get("train", 0.0) + time.perf_counter() - t0
        progress.update(round=round_ + 1, updates_in_round=0)
        checkpoint()
    env.close()
    info = {"frames": len(buffer), "budget": budget, "updates": trainer.updates, "env_steps": len(buffer)}
    return evaluate_and_write(cfg, out, policy.eval(), "Dreamer-V2", logger, stages, info)


if __name__ == "__main__":
    main()

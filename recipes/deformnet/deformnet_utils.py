"""Factories of the DeformNet recipe: each ``make_*`` builds one part from the hydra config.

The recipe (:mod:`deformnet_recipes.deformnet.deformnet`) only wires these together, so each piece can be
reused in a loop of one's own.
"""
from __future__ import annotations

import contextlib
import json
import math
import socket
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Categorical, Composite, LazyMemmapStorage, TensorDictReplayBuffer, Unbounded
from torchrl.data.replay_buffers.samplers import RandomSampler, SliceSampler
from torchrl.envs import Compose, GymEnv, InitTracker, TransformedEnv
from torchrl.envs.gym_like import BaseInfoDictReader
from torchrl.modules import CEMPlanner, MPPIPlanner

from deformnet_recipes.deformnet.config_keys import CONFIG_DIR, known_config_keys, leaf_keys
from deformnet_rl.checkpoint import load_checkpoint
from deformnet_rl.diagnostics import one_step_error_norm
from deformnet_rl.ensemble import DeformNetEnsembleLatentEnv
from deformnet_rl.latent_dynamics import (
    LatentDynamicsEnsemble,
    LatentDynamicsEnv,
    LatentDynamicsLoss,
    LatentMPCPolicy,
)
from deformnet_rl.modules.nerf import ConditionalNeRF
from deformnet_rl.modules.pointnet import PointNetEncoder
from deformnet_rl.modules.rendering import NeRFRenderer
from deformnet_rl.objectives.cd_alignment import ChamferAlignmentLoss
from deformnet_rl.objectives.dynamics_loss import DeformNetDynamicsLoss
from deformnet_rl.objectives.nerf_loss import NeRFLoss
from deformnet_rl.planners.advantage import RewardToGo
from deformnet_rl.planners.icem import ICEMPlanner
from deformnet_rl.planners.mpc import DeformNetMPCPolicy
from deformnet_rl.scoring import SHORT_NAMES, summarise  # noqa: F401  (summarise: re-exported, it lived here)
from deformnet_rl.transforms import RGBDToPointCloud
from deformnet_rl.world_model import DeformNetLatentEnv, DeformNetWorldModel

__all__ = [
    "validate_config",
    "make_env",
    "make_representation",
    "make_world_model",
    "make_losses",
    "make_representation_loss",
    "RepresentationLoss",
    "make_planner",
    "make_policy",
    "resolve_abstain",
    "trained_models",
    "resolve_stop_margin",
    "make_replay_buffer",
    "make_logger",
    "refresh_embeddings",
    "known_config_keys",
    "checkpoint_config",
    "ENV_METRICS",
    "UNSTORED_KEYS",
    "EnvMetricsReader",
    "summarise",
]

# Metrics the task envs put in `info` (deformnet_envs.env.DeformableEnv) and the recipe reads back.
ENV_METRICS = ("chamfer_distance", "earth_movers_distance", "soft_iou", "d2cd")
# env.backend: genesis (the DeformNet/<Task>-v0 envs) | maniskill2 (DeformNet/ManiSkill2-<Task>-v0, own venv).
ENV_BACKENDS = ("genesis", "maniskill2")
# Recipe task name -> the ManiSkill2 task it wraps (deformnet_envs.backends.maniskill2.TASKS).
MANISKILL2_TASKS = {"pinch": "Pinch", "write": "Write"}
# Entries never stored: the goal's views only serve its fused cloud, the MPC policy's latent and
# embeddings are recomputed from the stored clouds (refresh_embeddings), the stop gate's outputs serve the
# evaluation only, and collect.scripted's script_step the collection only. Depth is kept (it marks the object
# pixels the NeRF is supervised on) and so are the particles (privileged: the true costs of relabeled goals and
# the diagnostics, never an input of a model).
_UNSTORED = ("goal_depth", "goal_rgb", "goal_particles", "state", "belief",
             "previous_action", "embedding", "goal_embedding", "predicted_gain", "stop", "script_step")
UNSTORED_KEYS = (*_UNSTORED, *[("next", k) for k in _UNSTORED])


# ----------------------------------------------------------------------------------------------- config
def checkpoint_config(state: dict) -> DictConfig:
    """The config a checkpoint was trained with; keys added to ``config.yaml`` since take their defaults, except
    ``planning.stop_margin``: a checkpoint from before the stop gate is evaluated without it, as it was, and
    ``dynamics.decode_initial``: one from before the option was trained without it."""
    reference = OmegaConf.load(CONFIG_DIR / "config.yaml")
    for key in ("defaults", "hydra"):
        reference.pop(key, None)
    saved = OmegaConf.create(state["config"])
    # renamed keys: checkpoints written before the rename still load
    refresh_every = OmegaConf.select(saved, "dynamics.refresh_every")
    if refresh_every is not None:
        saved.dynamics.pop("refresh_every")
        if OmegaConf.select(saved, "train_block") is None:
            saved.train_block = refresh_every
    if OmegaConf.select(saved, "planning") is not None and "stop_margin" not in saved.planning:
        # written before the stop gate: evaluate it as it was evaluated (every step acted), not with the new default
        saved.planning.stop_margin = None
    if OmegaConf.select(saved, "dynamics") is not None and "decode_initial" not in saved.dynamics:
        saved.dynamics.decode_initial = False  # trained before the option: eq. (4) as written
    if OmegaConf.select(saved, "evaluation") is not None and "goal_order" not in saved.evaluation:
        saved.evaluation.goal_order = "drawn"  # evaluated before the key: its episodes drew their goals
    return OmegaConf.merge(reference, saved)


def trained_models(cfg: DictConfig, state: dict, env):
    """``(encoder, renderer, world_model)`` built for ``cfg`` and ``env`` with a checkpoint's trained weights
    (``state``, :func:`deformnet_rl.checkpoint.load_checkpoint`), in eval mode: what its evaluation plans with."""
    encoder, renderer = make_representation(cfg, env)
    world_model = make_world_model(cfg, encoder, env)
    encoder.load_state_dict(state["encoder"])
    renderer.load_state_dict(state["renderer"])
    world_model.load_state_dict(state["world_model"])
    return encoder.eval(), renderer.eval(), world_model.eval()


def stored_frames_bound(cfg: DictConfig) -> int:
    """The most frames a run stores: its random and scripted trajectories (``collect.random_steps`` each) and every MPC
    round's (``env.max_steps`` each), 4 times over with ``collect.rotation_augmentation``."""
    random_steps = cfg.collect.random_steps or cfg.env.max_steps
    frames = ((cfg.collect.random_trajectories + cfg.collect.scripted.trajectories) * random_steps
              + cfg.collect.rounds * cfg.collect.trajectories_per_round * cfg.env.max_steps)
    return frames * (4 if cfg.collect.rotation_augmentation else 1)


def diagnostics_rng(cfg: DictConfig):
    """The context the diagnostics run in: with ``diagnostics.own_rng``, a fork of torch's generators
    (``torch.random.fork_rng``), restored after them, so that measuring does not move the training's draws
    (rays, minibatches, the planner's samples); otherwise nothing."""
    if not cfg.diagnostics.own_rng:
        return contextlib.nullcontext()
    device = torch.device(cfg.device)
    return torch.random.fork_rng(devices=[device.index or 0] if device.type == "cuda" else [])


def validate_config(cfg: DictConfig) -> None:
    """Reject keys that ``config.yaml`` does not declare (typos in overrides, ``+key=...``, task files).

    Hydra already rejects ``key=value`` for an unknown key; this also catches ``+key=value`` and keys
    introduced by task/preset files, and names every offending key with the known ones nearby.

    Raises:
        ValueError: unknown keys, or a choice outside its allowed values.
    """
    known = known_config_keys()
    seen = leaf_keys(cfg)
    unknown = sorted(seen - known)
    if unknown:
        sections = sorted({k.split(".")[0] for k in known})
        raise ValueError(f"unknown config key(s) {unknown}; known sections are {sections} (see config.yaml)")
    choices = {
        "planner": ("icem", "cem", "mppi", "random", "sim_oracle"),
        "logger.backend": ("wandb", "csv", "none"),
        "logger.mode": ("offline", "online"),
        "evaluation.goal_split": ("train", "test", "all"),
        "evaluation.goal_order": GOAL_ORDERS,
        "planning.objective": ("sum", "terminal", "embedding_distance", "auto"),
        "planning.imagine_mode": ("sample", "mode"),
        "planning.bound_handling": ("clip", "project"),
        "planning.noise_edge_power": ("half", "full"),
        "dynamics.embedding_latents": ("deformation", "both"),
        "dynamics.model": ("rssm", "ensemble"),
        "train_order": ("interleaved", "sequential"),
        "collect.backend": ("local", "ray"),
        "env.backend": ENV_BACKENDS,
    }
    for key, allowed in choices.items():
        value = OmegaConf.select(cfg, key)
        if value not in allowed:
            raise ValueError(f"{key}: expected one of {list(allowed)}, got {value!r}")
    positive = ["collect.random_trajectories", "collect.workers", "representation.batch_size", "representation.num_rays",
                "dynamics.batch_size", "dynamics.sequence_length", "planning.horizon", "planning.optim_steps",
                "planning.num_candidates", "planning.top_k", "evaluation.episodes", "env.num_points",
                "env.max_steps", "train_block", "dynamics.ensemble.members", "dynamics.ensemble.hidden_dim",
                "dynamics.ensemble.depth"]
    for key in positive:
        value = OmegaConf.select(cfg, key)
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{key}: expected a positive integer, got {value!r}")
    for key in ("checkpoint_every", "dynamics.future_relabel_fraction", "dynamics.relabel_fraction",
                "dynamics.lambda_embedding", "dynamics.lambda_kl", "dynamics.lambda_prior"):
        value = OmegaConf.select(cfg, key)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
            raise ValueError(f"{key}: expected a number >= 0, got {value!r}")
    for key in ("dynamics.decode_initial", "dynamics.reward_compare", "diagnostics.own_rng",
                "planning.abstain", "dynamics.relabel_regions"):
        value = OmegaConf.select(cfg, key)
        if not isinstance(value, bool):
            raise ValueError(f"{key}: expected true or false, got {value!r}")
    scripted = cfg.collect.scripted
    if not isinstance(scripted.trajectories, int) or isinstance(scripted.trajectories, bool) or scripted.trajectories < 0:
        raise ValueError(f"collect.scripted.trajectories: expected an integer >= 0, got {scripted.trajectories!r}")
    if not isinstance(scripted.noise, (int, float)) or isinstance(scripted.noise, bool) or not (
            math.isfinite(scripted.noise) and scripted.noise >= 0):
        raise ValueError(f"collect.scripted.noise: expected a finite number >= 0, got {scripted.noise!r}")
    alignment = cfg.representation.cd_alignment
    if not isinstance(alignment.weight, (int, float)) or isinstance(alignment.weight, bool) or not (
            math.isfinite(alignment.weight) and alignment.weight >= 0):
        raise ValueError(f"representation.cd_alignment.weight: expected a finite number >= 0, got {alignment.weight!r}")
    if not isinstance(alignment.batch_size, int) or isinstance(alignment.batch_size, bool) or alignment.batch_size < 3:
        raise ValueError("representation.cd_alignment.batch_size: expected an integer >= 3 (at least 3 pairs), got "
                         f"{alignment.batch_size!r}")
    if alignment.weight > 0 and cfg.task.metrics[0] != "chamfer_distance":
        raise ValueError(f"representation.cd_alignment.weight={alignment.weight}: the alignment follows the particles' "
                         f"Chamfer distance, but task {cfg.task.name} is scored by {cfg.task.metrics[0]}; set it to 0")
    penalty = cfg.planning.disagreement_penalty
    if not isinstance(penalty, (int, float)) or isinstance(penalty, bool) or not (math.isfinite(penalty) and penalty >= 0):
        raise ValueError(f"planning.disagreement_penalty: expected a finite number >= 0, got {penalty!r}")
    if penalty > 0 and (cfg.dynamics.model != "ensemble" or cfg.dynamics.ensemble.members < 2):
        raise ValueError(f"planning.disagreement_penalty={penalty}: the penalty is the disagreement of NeRF-dy's ensemble "
                         f"members, so it needs dynamics.model=ensemble with dynamics.ensemble.members >= 2 (got "
                         f"dynamics.model={cfg.dynamics.model}, members={cfg.dynamics.ensemble.members}); set it to 0")
    if not isinstance(cfg.planning.stop_check, bool) and cfg.planning.stop_check != "auto":
        raise ValueError(f"planning.stop_check: expected true, false or auto, got {cfg.planning.stop_check!r}")
    for key in ("collect.ray.num_cpus", "collect.ray.memory_gb"):
        value = OmegaConf.select(cfg, key)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
            raise ValueError(f"{key}: expected a positive number, got {value!r}")
    address = cfg.collect.ray.address
    if address is not None and not (address == "auto" or _host_port(address) is not None):
        raise ValueError(f"collect.ray.address: expected null, 'auto' or 'host:port', got {address!r}")
    timeout = cfg.distributed.timeout_s
    if not isinstance(timeout, (int, float)) or isinstance(timeout, bool) or not timeout > 0:
        raise ValueError(f"distributed.timeout_s: expected a positive number of seconds, got {timeout!r}")
    planner_seed(cfg)  # a bad planning.seed stops here, before any collection
    for stage in ("representation", "dynamics"):
        round_updates(cfg, stage, 1)  # a bad <stage>.epochs stops here too
    rep_rounds = cfg.representation.rounds
    if cfg.representation.best_by not in BEST_BY:
        raise ValueError(f"representation.best_by: expected one of {sorted(BEST_BY)}, got "
                         f"{cfg.representation.best_by!r}")
    if cfg.representation.freeze_on not in FREEZE_ON:
        raise ValueError(f"representation.freeze_on: expected one of {list(FREEZE_ON)}, got "
                         f"{cfg.representation.freeze_on!r}")
    if cfg.representation.freeze_on == "fall_beyond_noise" and cfg.representation.best_by != "embedding_cd":
        raise ValueError("representation.freeze_on=fall_beyond_noise reads the paired interval of the encoder rho, "
                         f"which only best_by=embedding_cd measures; got best_by={cfg.representation.best_by!r}")
    if rep_rounds == "best":
        if not cfg.diagnostics.enabled:
            raise ValueError("representation.rounds=best keeps the round whose encoder ranks the held-out states best, "
                             "which the diagnostics measure after each round; it needs diagnostics.enabled=true")
    elif rep_rounds is not None and (isinstance(rep_rounds, bool) or not isinstance(rep_rounds, int)
                                     or rep_rounds < 1):
        raise ValueError("representation.rounds: expected null (every round), a positive integer or 'best', "
                         f"got {rep_rounds!r}")
    if cfg.planning.objective == "auto" and not cfg.diagnostics.enabled:
        raise ValueError("planning.objective=auto picks the head that ranks the held-out states against the train goals "
                         "better, which the diagnostics measure after each round; it needs diagnostics.enabled=true "
                         "(or name the objective: embedding_distance, sum or terminal)")
    samples = cfg.diagnostics.samples
    if isinstance(samples, bool) or not isinstance(samples, int) or not (samples == 0 or samples >= 100):
        raise ValueError(f"diagnostics.samples: expected 0 (no intervals) or >= 100 bootstrap resamples, got {samples!r}")
    if cfg.planning.abstain:
        if not cfg.diagnostics.enabled or cfg.diagnostics.trajectories < 4 or samples == 0:
            raise ValueError("planning.abstain=true reads the 95% interval of the planning head's imagined ranking, which "
                             "the diagnostics measure after each round over their held-out trajectories; it needs "
                             "diagnostics.enabled=true, diagnostics.trajectories >= 4 and diagnostics.samples > 0 (got "
                             f"enabled={cfg.diagnostics.enabled}, trajectories={cfg.diagnostics.trajectories}, "
                             f"samples={samples})")
        if cfg.planning.stop_margin is None:
            raise ValueError("planning.abstain=true abstains through the stop gate, which planning.stop_margin=null "
                             "turns off; set planning.stop_margin (e.g. 0)")
    margin = cfg.planning.stop_margin
    if margin == "auto":
        if cfg.planning.objective != "embedding_distance":
            resolve_stop_margin(cfg, None)  # its error names the objective
        if not cfg.diagnostics.enabled:
            raise ValueError("planning.stop_margin=auto reads the one-step error that the diagnostics measure after "
                             "each round; it needs diagnostics.enabled=true (or give a number, e.g. 0)")
    elif margin is not None:
        resolve_stop_margin(cfg, None)  # a non-number stops here
    init_std = cfg.planning.init_std
    if not isinstance(init_std, (int, float)) or isinstance(init_std, bool) or not init_std > 0:
        raise ValueError(f"planning.init_std: expected a positive fraction of the action half-range, got {init_std!r}")
    beta = cfg.planning.noise_beta
    if not isinstance(beta, (int, float)) or isinstance(beta, bool) or not (math.isfinite(beta) and beta >= 0):
        raise ValueError(f"planning.noise_beta: expected a finite coloured-noise exponent >= 0, got {beta!r}")
    if cfg.dynamics.relabel_fraction + cfg.dynamics.future_relabel_fraction > 1:
        raise ValueError("dynamics.relabel_fraction + dynamics.future_relabel_fraction: expected at most 1, got "
                         f"{cfg.dynamics.relabel_fraction + cfg.dynamics.future_relabel_fraction}")
    if cfg.env.backend == "maniskill2" and cfg.task.name not in MANISKILL2_TASKS:
        raise ValueError(f"env.backend=maniskill2: task {cfg.task.name!r} is not wrapped for ManiSkill2; "
                         f"expected task= one of {list(MANISKILL2_TASKS)}")
    if cfg.env.backend == "maniskill2" and cfg.collect.rotation_augmentation:
        raise ValueError("collect.rotation_augmentation=true: ManiSkill2's scene has no quarter-turn symmetry "
                         "(its Panda stands on the -x side); set collect.rotation_augmentation=false")
    if cfg.dynamics.sequence_length > cfg.env.max_steps:
        raise ValueError(f"dynamics.sequence_length ({cfg.dynamics.sequence_length}) must not exceed "
                         f"env.max_steps ({cfg.env.max_steps}): slices are taken inside episodes")
    random_steps = cfg.collect.random_steps
    if random_steps is not None:
        if not isinstance(random_steps, int) or isinstance(random_steps, bool) or not 1 <= random_steps <= cfg.env.max_steps:
            raise ValueError(f"collect.random_steps: expected null or an integer in [1, env.max_steps={cfg.env.max_steps}], "
                             f"got {random_steps!r}")
        if cfg.dynamics.sequence_length > random_steps:
            raise ValueError(f"dynamics.sequence_length ({cfg.dynamics.sequence_length}) must not exceed "
                             f"collect.random_steps ({random_steps}): the random trajectories would never be sampled")
    for key in ("collect.rounds", "collect.trajectories_per_round"):
        value = OmegaConf.select(cfg, key)
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise ValueError(f"{key}: expected an integer >= 0, got {value!r}")
    stored = stored_frames_bound(cfg)
    if not isinstance(cfg.collect.buffer_size, int) or stored > cfg.collect.buffer_size:
        # the storage would wrap: a frame overwritten in place keeps its slot, and the relabeling pool's
        # cost rows and each frame's frame_index would then describe another state
        raise ValueError(f"collect.buffer_size={cfg.collect.buffer_size!r} holds fewer frames than this run stores "
                         f"(up to {stored}: random and MPC trajectories x their steps"
                         f"{' x 4 quarter-turns' if cfg.collect.rotation_augmentation else ''}); "
                         f"set collect.buffer_size={stored} or more")


# ------------------------------------------------------------------------------------------------ env
class EnvMetricsReader(BaseInfoDictReader):
    """Copies the task env's metrics from ``info`` into the tensordict.

    TorchRL's ``default_info_dict_reader`` expects numpy values; the task envs report python floats and
    bools, which this reader converts with a fixed spec (float32 metrics, bool flags).
    """

    def __init__(self, metrics=ENV_METRICS, flags=("success", "unstable")):
        self.metrics, self.flags = tuple(metrics), tuple(flags)
        self._info_spec = Composite(
            {**{k: Unbounded((), dtype=torch.float32) for k in self.metrics},
             **{k: Categorical(2, (), dtype=torch.bool) for k in self.flags}},
            shape=[],
        )

    def __call__(self, info_dict, tensordict):
        for key in self.metrics:
            tensordict.set(key, torch.tensor(float(info_dict[key]), dtype=torch.float32))
        for key in self.flags:
            tensordict.set(key, torch.tensor(bool(info_dict[key])))
        return tensordict

    @property
    def info_spec(self):
        return self._info_spec


def make_env(cfg: DictConfig, *, goal_split: str = "train", seed: int | None = None) -> TransformedEnv:
    """The task env through TorchRL: ``GymEnv`` + fused point clouds (current and goal) + ``InitTracker``.

    The env's metrics (``info``) are read into the tensordict, so evaluation reports the env's own numbers.
    """
    try:
        import deformnet_envs  # noqa: F401  (registers the gymnasium ids)
    except ImportError as err:
        raise ImportError("the recipe needs the task suite: pip install -e '.[genesis]'") from err
    import gymnasium as gym

    if cfg.env.backend not in ENV_BACKENDS:
        raise ValueError(f"env.backend: expected one of {list(ENV_BACKENDS)}, got {cfg.env.backend!r}")
    if cfg.env.backend == "maniskill2":
        env_id, kwargs = _maniskill2_env_args(cfg, goal_split)
        base = GymEnv(env_id, **kwargs)
    else:
        base = _genesis_gym_env(cfg, goal_split, gym)
    base.set_info_dict_reader(EnvMetricsReader())
    env = TransformedEnv(
        base,
        Compose(
            RGBDToPointCloud(cfg.env.num_points, bounds=[list(b) for b in cfg.env.bounds], seed=cfg.seed),
            InitTracker(),
        ),
    )
    if seed is not None:
        env.set_seed(seed)
    return env


def maniskill2_level_dir(cfg: DictConfig) -> Path:
    """``output_dir/maniskill2_levels/<task>``: the ManiSkill2 levels (``deformnet_envs.maniskill2_levels``'s
    default goals) the recipe runs on, written there on first use."""
    from deformnet_envs import maniskill2_levels

    folder = Path(cfg.output_dir) / "maniskill2_levels" / cfg.task.name
    if not any(folder.glob("*.h5")):
        folder.mkdir(parents=True, exist_ok=True)
        make = (maniskill2_levels.generate_pinch_levels if cfg.task.name == "pinch"
                else maniskill2_levels.generate_write_levels)
        make(folder)
    return folder


def _maniskill2_env_args(cfg: DictConfig, goal_split: str):
    """``(env_id, kwargs)`` of ``DeformNet/ManiSkill2-<Task>-v0`` for the recipe: the task's cost as reward
    (as the Genesis envs), ``env.max_steps`` controller steps per episode, the preset's views."""
    from deformnet_envs.tasks.base import PRESETS

    if cfg.task.name not in MANISKILL2_TASKS:
        raise ValueError(f"env.backend=maniskill2: task {cfg.task.name!r} is not wrapped for ManiSkill2; "
                         f"expected task= one of {list(MANISKILL2_TASKS)}")
    if cfg.env.sim_device not in ("cpu", "cuda"):
        raise ValueError(f"env.sim_device: ManiSkill2 expects 'cpu' or 'cuda', got {cfg.env.sim_device!r}")
    preset = PRESETS[cfg.env.preset]
    env_id = f"DeformNet/ManiSkill2-{MANISKILL2_TASKS[cfg.task.name]}-v0"
    kwargs = dict(level_dir=str(maniskill2_level_dir(cfg)), goal_split=goal_split, max_steps=cfg.env.max_steps,
                  reward_mode="cost", device=cfg.env.sim_device,
                  num_views=cfg.env.num_views if cfg.env.num_views is not None else preset.num_views,
                  resolution=cfg.env.resolution if cfg.env.resolution is not None else preset.resolution)
    return env_id, kwargs


def _genesis_gym_env(cfg: DictConfig, goal_split: str, gym) -> GymEnv:
    if cfg.task.env_id not in gym.registry:
        known = sorted(k for k in gym.registry if k.startswith("DeformNet/"))
        raise ValueError(f"task.env_id: {cfg.task.env_id!r} is not registered; available: {known}")
    kwargs = dict(preset=cfg.env.preset, randomize_lighting=cfg.env.randomize_lighting, goal_split=goal_split,
                  max_steps=cfg.env.max_steps, device=cfg.env.sim_device)
    if cfg.env.num_views is not None:
        kwargs["num_views"] = cfg.env.num_views
    if cfg.env.resolution is not None:
        kwargs["resolution"] = cfg.env.resolution
    return GymEnv(cfg.task.env_id, **kwargs)


GOAL_ORDERS = ("cycle", "drawn")


def replay_config(checkpoint, goal_order: str | None, overrides: list[str]) -> tuple[dict, DictConfig, DictConfig, str]:
    """What the scripts that replay a finished run's episodes start from (``scripts/dynamics_swap.py``,
    ``scripts/chosen_action.py``): ``(state, cfg, opened, own_order)``, the checkpoint's state and config
    (:func:`checkpoint_config`) with ``evaluation.goal_order`` set to ``goal_order`` unless ``None``, that config
    with the gate open and ``overrides`` (:func:`gate_opened_config`), and the run's own goal order.

    Raises:
        ValueError: no file at ``checkpoint``, or a bad override (:func:`gate_opened_config`).
    """
    if not Path(checkpoint).is_file():
        raise ValueError(f"no checkpoint at {checkpoint}")
    state = load_checkpoint(checkpoint)
    cfg = checkpoint_config(state)
    own_order = cfg.evaluation.goal_order
    if goal_order is not None:
        cfg.evaluation.goal_order = goal_order
    return state, cfg, gate_opened_config(cfg, overrides), own_order


def gate_opened_config(cfg: DictConfig, overrides: list[str]) -> DictConfig:
    """``cfg`` with ``overrides`` (``planning.KEY=VALUE`` items of keys the config has) and the stop gate open
    (``stop_margin=-inf``, both heads' gains logged, no abstaining): how the scripts that replay the gates on a run's
    episodes plan (``scripts/dynamics_swap.py``, ``scripts/chosen_action.py``).

    Raises:
        ValueError: an item that is not ``planning.KEY=VALUE``, names one of the gate's keys, or a key the config
            does not have.
    """
    for item in overrides:
        key, eq, _ = item.partition("=")
        if not eq or not key.startswith("planning.") or key in ("planning.stop_margin", "planning.stop_check"):
            raise ValueError(f"--override {item!r}: expected planning.KEY=VALUE (the gate's keys are the script's own)")
        if OmegaConf.select(cfg, key, default="__missing__") == "__missing__":
            raise ValueError(f"--override {item!r}: the run's config has no {key}")
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist(overrides),
                           {"planning": {"stop_margin": float("-inf"), "stop_check": True, "abstain": False}})


def episode_options(cfg: DictConfig, env, split: str) -> list[dict] | None:
    """The reset options of closed-loop episodes in turn (:func:`~deformnet_recipes.deformnet.evaluation.
    evaluate_policy` cycles them): with ``evaluation.goal_order=cycle``, one per goal of ``split``, so episode ``i``
    starts on goal ``i mod G`` and every goal is run as often (within one); ``drawn``: ``None``, the env draws each
    episode's goal from its generator, seeded per episode (which can put most episodes on one goal: at the seeds
    1000-1011 of the recipe's seeds 0-2, all but three of 30 test episodes drew the first of two goals)."""
    if cfg.evaluation.goal_order not in GOAL_ORDERS:
        raise ValueError(f"evaluation.goal_order: expected one of {list(GOAL_ORDERS)}, got {cfg.evaluation.goal_order!r}")
    if cfg.evaluation.goal_order == "drawn":
        return None
    key = "level" if cfg.env.backend == "maniskill2" else "goal"  # ManiSkill2Env names its goals' levels
    return [{key: name} for name in unwrapped_env(env).split_goal_names(split)]


def unwrapped_env(env):
    """The gymnasium task env under the TorchRL wrappers of :func:`make_env` (its ``task``, ``goal_scripts``,
    ``oracle_dynamics``, ...)."""
    base = env.base_env if hasattr(env, "base_env") else env
    return base._env.unwrapped


# ------------------------------------------------------------------------------------ representation
def make_representation(cfg: DictConfig, env) -> tuple[PointNetEncoder, NeRFRenderer]:
    """PointNet encoder + conditional NeRF renderer sized by ``cfg.representation``."""
    r = cfg.representation
    lo, hi = np.asarray(cfg.env.bounds, dtype=np.float64)
    center = tuple(float(c) for c in (lo + hi) / 2)
    radius = float(np.linalg.norm(hi - lo) / 2)
    encoder = PointNetEncoder(deformation_dim=r.deformation_dim, appearance_dim=r.appearance_dim,
                              position_center=center, position_scale=radius / 2,
                              embedding_latents=cfg.dynamics.embedding_latents)
    field = ConditionalNeRF(deformation_dim=r.deformation_dim, appearance_dim=r.appearance_dim,
                            hidden_dim=r.nerf_hidden_dim, num_density_layers=r.nerf_layers,
                            scene_center=center, scene_radius=radius)
    bounds = [list(map(float, b)) for b in cfg.env.bounds] if r.clip_to_workspace else None
    renderer = NeRFRenderer(field, near=r.near, far=r.far, num_samples=r.num_samples,
                            num_importance_samples=r.num_fine_samples, bounds=bounds)
    return encoder.to(cfg.device), renderer.to(cfg.device)


def make_world_model(cfg: DictConfig, encoder: PointNetEncoder, env) -> DeformNetWorldModel | LatentDynamicsEnsemble:
    """The dynamics model of ``dynamics.model``: DeformNet's categorical RSSM (``rssm``) or NeRF-dy's
    deterministic MLP, here an ensemble (``ensemble``, :mod:`deformnet_rl.latent_dynamics`)."""
    d = cfg.dynamics
    action_dim = int(env.action_spec.shape[-1])
    if d.model == "ensemble":
        return LatentDynamicsEnsemble(
            embedding_dim=encoder.embedding_dim, action_dim=action_dim, members=d.ensemble.members,
            hidden_dim=d.ensemble.hidden_dim, depth=d.ensemble.depth, action_frequencies=d.action_frequencies,
        ).to(cfg.device)
    return DeformNetWorldModel(
        embedding_dim=encoder.embedding_dim, action_dim=action_dim, belief_dim=d.belief_dim,
        hidden_dim=d.hidden_dim, num_categoricals=d.num_categoricals, num_classes=d.num_classes,
        action_frequencies=d.action_frequencies, imagine_mode=cfg.planning.imagine_mode,
        reward_compare=d.reward_compare,
    ).to(cfg.device)


def method_label(cfg: DictConfig) -> str:
    """The results-table name of the configured model and planner: ``DeformNet`` (the RSSM) or ``NeRF-dy``
    (``dynamics.model=ensemble``; with more than one member, ``NeRF-dy (ensemble of K)``), and the planner
    in brackets unless it is iCEM."""
    d = cfg.dynamics
    name = "DeformNet" if d.model == "rssm" else (
        "NeRF-dy" if d.ensemble.members == 1 else f"NeRF-dy (ensemble of {d.ensemble.members})")
    return name if cfg.planner == "icem" else f"{name} ({cfg.planner})"


def make_nerf_loss(cfg: DictConfig, encoder, renderer) -> NeRFLoss:
    """``NeRFLoss`` of ``encoder`` (a PointNet, or any module writing the latents, e.g. NeRF-RL's image CNN)
    through ``renderer``, with ``representation.*``'s rays, background mask and depth weight."""
    r = cfg.representation
    return NeRFLoss(encoder, renderer, num_rays=r.num_rays,
                    workspace_bounds=[list(map(float, b)) for b in cfg.env.bounds] if r.mask_background else None,
                    object_ray_fraction=r.object_ray_fraction if r.mask_background else 0.0,
                    depth_weight=r.depth_weight if r.mask_background else 0.0)


class RepresentationLoss(nn.Module):
    """The representation stage's losses as one module, so that one DDP wrapper averages all their gradients:
    the NeRF loss on a batch of frames and, when given, :class:`~deformnet_rl.objectives.ChamferAlignmentLoss` on a
    batch of stored states (``representation.cd_alignment``). Returns the NeRF loss's entries and the alignment's."""

    def __init__(self, nerf_loss: NeRFLoss, alignment: ChamferAlignmentLoss | None = None):
        super().__init__()
        self.nerf_loss = nerf_loss
        self.alignment = alignment

    def forward(self, frames: TensorDictBase, states: TensorDictBase | None = None) -> TensorDictBase:
        out = self.nerf_loss(frames)
        if self.alignment is not None:
            if states is None:
                raise ValueError("RepresentationLoss: the CD alignment is on and needs a batch of stored states")
            out.update(self.alignment(states))
        return out


def make_representation_loss(cfg: DictConfig, nerf_loss: NeRFLoss) -> RepresentationLoss:
    """``nerf_loss`` with ``representation.cd_alignment`` beside it when its weight is above 0."""
    weight = cfg.representation.cd_alignment.weight
    alignment = ChamferAlignmentLoss(nerf_loss.encoder, weight=float(weight)) if weight > 0 else None
    return RepresentationLoss(nerf_loss, alignment)


def make_losses(cfg: DictConfig, encoder, renderer, world_model) -> tuple[NeRFLoss, DeformNetDynamicsLoss | LatentDynamicsLoss]:
    nerf_loss = make_nerf_loss(cfg, encoder, renderer)
    if isinstance(world_model, LatentDynamicsEnsemble):
        return nerf_loss, LatentDynamicsLoss(world_model, lambda_embedding=cfg.dynamics.lambda_embedding)
    dynamics_loss = DeformNetDynamicsLoss(world_model, kl_alpha=cfg.dynamics.kl_alpha,
                                          free_nats=cfg.dynamics.free_nats, lambda_prior=cfg.dynamics.lambda_prior,
                                          lambda_embedding=cfg.dynamics.lambda_embedding,
                                          lambda_kl=cfg.dynamics.lambda_kl,
                                          decode_initial=cfg.dynamics.decode_initial)
    return nerf_loss, dynamics_loss


# ------------------------------------------------------------------------------------------- planning
def make_planner(cfg: DictConfig, world_model: DeformNetWorldModel | LatentDynamicsEnsemble | list, action_spec, *,
                 reduce: str = "min"):
    """The configured planner over the latent env of ``world_model``; ``None`` for ``planner=random``. A list of
    DeformNet world models plans on all of them (:class:`~deformnet_rl.ensemble.DeformNetEnsembleLatentEnv`, their
    returns reduced by ``reduce``)."""
    p = cfg.planning
    if isinstance(world_model, list):
        latent_env = DeformNetEnsembleLatentEnv(world_model, action_spec.clone(), device=cfg.device,
                                                objective=p.objective, reduce=reduce)
    elif isinstance(world_model, LatentDynamicsEnsemble):
        latent_env = LatentDynamicsEnv(world_model, action_spec.clone(), device=cfg.device, objective=p.objective,
                                       disagreement_penalty=p.disagreement_penalty)
    else:
        latent_env = DeformNetLatentEnv(world_model, action_spec.clone(), device=cfg.device, objective=p.objective)
    if cfg.planner == "icem":
        return ICEMPlanner(latent_env, p.horizon, p.optim_steps, p.num_candidates, p.top_k,
                           grad_steps=p.gradient_steps, return_threshold=p.return_threshold,
                           init_std=p.init_std, bound_handling=p.bound_handling, num_particles=p.particles,
                           noise_beta=p.noise_beta, noise_edge_power=p.noise_edge_power, seed=planner_seed(cfg))
    if cfg.planner == "cem":
        return CEMPlanner(latent_env, p.horizon, p.optim_steps, p.num_candidates, p.top_k)
    if cfg.planner == "mppi":
        advantage = RewardToGo()
        return MPPIPlanner(latent_env, advantage, temperature=1.0, planning_horizon=p.horizon,
                           optim_steps=p.optim_steps, num_candidates=p.num_candidates, top_k=p.top_k)
    return None


def make_rotation_augmenter(cfg: DictConfig, env):
    """``collect.rotation_augmentation``: a function mapping a collected trajectory to its three copies turned
    by 90, 180 and 270 degrees about z (:func:`deformnet_rl.augmentation.rotate_about_z` with the task's
    ``rotated_action``), or ``None`` when off. A task without the symmetry is an error."""
    if not cfg.collect.rotation_augmentation:
        return None
    from deformnet_rl.augmentation import rotate_about_z

    task = getattr(unwrapped_env(env), "task", None)
    if task is None or not task.rotation_symmetric:
        from deformnet_envs.tasks import rotation_symmetric_tasks

        symmetric = rotation_symmetric_tasks()
        raise ValueError(f"collect.rotation_augmentation: task {cfg.task.name!r} declares no rotation symmetry; "
                         f"tasks that do: {symmetric}")

    def rotate_action(action: torch.Tensor, k: int) -> torch.Tensor:
        return torch.from_numpy(task.rotated_action(action.numpy(), k))

    return lambda batch: [rotate_about_z(batch, k, rotate_action) for k in (1, 2, 3)]


def make_script_policy(cfg: DictConfig, env, *, episodes_before: int = 0):
    """``collect.scripted``: a :class:`deformnet_rl.exploration.ScriptNoisePolicy` on the task's *train* goals'
    scripts (never a test goal's), seeded by the run's seed and ``episodes_before`` (the scripted trajectories
    already stored), whose cycle over the goals goes on from there. A task without goal scripts is an error."""
    from deformnet_rl.exploration import ScriptNoisePolicy

    base = unwrapped_env(env)
    if not hasattr(base, "goal_scripts"):
        raise ValueError(f"collect.scripted.trajectories: task {cfg.task.name!r} has no goal scripts to explore around")
    scripts = base.goal_scripts()
    train = base.split_goal_names("train")
    policy = ScriptNoisePolicy({name: scripts[name] for name in train}, env.action_spec,
                               noise=cfg.collect.scripted.noise, seed=cfg.seed + 7919 * (1 + episodes_before))
    policy.episodes = episodes_before
    return policy


def make_oracle_policy(cfg: DictConfig, env, *, required: bool = True):
    """iCEM with the planning settings of ``cfg`` on the task's true simulator (``planner=sim_oracle``).

    Only tasks whose env offers a cheap batched model (``oracle_dynamics()``: SyntheticPoke) have one; on
    the Genesis tasks each candidate is a primitive on the one CPU scene (``DeformableEnv.one_step_model()``,
    horizon 1, about 1 s a candidate), which ``benchmarks/sim_oracle.py`` runs at a small population instead of
    every evaluation. Returns ``None`` when ``required`` is false and the task has none.
    """
    from deformnet_rl.planners.oracle import SimOraclePolicy

    raw = unwrapped_env(env)
    if not hasattr(raw, "oracle_dynamics"):
        if required:
            raise ValueError(f"planner=sim_oracle: task {cfg.task.name!r} has no cheap simulator model "
                             "(only synthetic_poke has one)")
        return None
    p = cfg.planning
    return SimOraclePolicy(raw.oracle_dynamics(), env.action_spec, planning_horizon=p.horizon,
                           optim_steps=p.optim_steps, num_candidates=p.num_candidates, top_k=p.top_k,
                           grad_steps=p.gradient_steps, init_std=p.init_std, bound_handling=p.bound_handling,
                           seed=planner_seed(cfg))


def planner_seed(cfg: DictConfig) -> int:
    """The seed of the planner's generator: ``planning.seed``, or the run's ``seed`` when it is null."""
    seed = OmegaConf.select(cfg, "planning.seed")
    if seed is None:
        return cfg.seed
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"planning.seed: expected an integer or null, got {seed!r}")
    return seed


def representation_target(cfg: DictConfig, round_: int, progress: dict) -> int:
    """The encoder and NeRF updates the training of round ``round_`` (0 first) goes up to.

    ``representation.rounds``: ``null`` trains them every round; ``N`` in the first N rounds only; ``best`` every
    round until one ranks the held-out states worse than an earlier one (``progress["rep_frozen_at"]``, set by the
    recipe), then never again.
    """
    rounds = cfg.representation.rounds
    if rounds == "best":
        frozen_at = progress.get("rep_frozen_at")
        rounds = None if frozen_at is None else frozen_at + 1
    done = round_ + 1 if rounds is None else min(round_ + 1, rounds)
    return sum(progress["schedule"]["representation"][:done])


def round_updates(cfg: DictConfig, stage: str, stored: int) -> int:
    """The gradient steps one training round of ``stage`` (``"representation"`` or ``"dynamics"``) takes.

    ``<stage>.epochs`` null: ``<stage>.updates``, whatever the buffer holds. A number: the paper's unit, that many
    passes over the ``stored`` transitions, rounded up: ``epochs * stored / drawn``, where one update draws
    ``representation.batch_size`` frames or ``dynamics.batch_size * dynamics.sequence_length`` transitions. The
    count then grows with the data (more random trajectories, every MPC round), and ``<stage>.updates`` is unused.
    """
    section = cfg[stage]
    epochs = section.get("epochs")
    if epochs is None:
        return int(section.updates)
    if isinstance(epochs, bool) or not isinstance(epochs, (int, float)) or not math.isfinite(epochs) or epochs <= 0:
        raise ValueError(f"{stage}.epochs: expected a positive number of passes over the buffer or null, got {epochs!r}")
    if stored <= 0:
        raise ValueError(f"{stage}.epochs={epochs}: the replay buffer is empty, there is nothing to make epochs over")
    drawn = section.batch_size * (section.sequence_length if stage == "dynamics" else 1)  # transitions per update
    return max(1, math.ceil(epochs * stored / drawn))


def extend_schedule(cfg: DictConfig, progress: dict, round_: int, stored: int) -> dict[str, int]:
    """Record in ``progress["schedule"]`` each stage's updates for round ``round_`` (from the ``stored``
    transitions, :func:`round_updates`), once per round, and return them. A checkpoint written before the schedule
    was recorded trained its earlier rounds with ``<stage>.updates`` each: those rounds are filled in with it."""
    schedule = progress.setdefault("schedule", {"representation": [], "dynamics": []})
    for stage, counts in schedule.items():
        while len(counts) < round_:
            counts.append(int(cfg[stage].updates))
        if len(counts) == round_:
            counts.append(round_updates(cfg, stage, stored))
    return {stage: counts[round_] for stage, counts in schedule.items()}


# representation.best_by: the diagnostics key that representation.rounds=best compares between rounds
BEST_BY = {"embedding_cd": "encoder/embedding_cd_spearman", "goal_train": "encoder/goal_spearman_within_goal_train"}


# representation.freeze_on: which fall of the compared figure freezes a rounds=best run
FREEZE_ON = ("any_fall", "fall_beyond_noise")


def fall_is_within_noise(cfg: DictConfig, high: float | None) -> bool:
    """``representation.freeze_on=fall_beyond_noise``: whether a round whose figure fell below the best round's
    trains on, because the upper end ``high`` of the paired 95% interval of (this round's rho - the best
    round's) reaches zero. Never with ``any_fall``; a missing or NaN bound is no evidence of noise."""
    if cfg.representation.freeze_on != "fall_beyond_noise" or high is None or math.isnan(high):
        return False
    return high >= 0.0


def is_better_representation(rho: float, best: dict | None) -> bool:
    """``representation.rounds=best``: whether this round's held-out encoder rank correlation ``rho`` is at least
    the best earlier round's (``best``: ``{"rho": ...}``, ``None`` in round 0). A NaN is never better than a number,
    and any number is better than a NaN."""
    if best is None:
        return True
    if math.isnan(rho):
        return math.isnan(best["rho"])
    return math.isnan(best["rho"]) or rho >= best["rho"]


def clone_state(module: torch.nn.Module) -> dict:
    """A detached copy of ``module``'s state dict (it does not follow later updates)."""
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def last_error_norm(rungs: list[dict] | None, embedding_dim: int) -> float | None:
    """:func:`deformnet_rl.diagnostics.one_step_error_norm` of the last round in ``rungs`` (the run's diagnostics
    rounds) that measured the one-step error, or ``None`` when none did."""
    measured = [r for r in (rungs or []) if "rssm/rssm_error_k1" in r]
    if not measured:
        return None
    return one_step_error_norm({"rssm_error_k1": measured[-1]["rssm/rssm_error_k1"]}, embedding_dim)


# the two heads' rankings that planning.objective=auto compares: the embedding distance to a train goal and the
# reward head's prediction, each against the true cost over held-out states, within a goal (the planner only ever
# compares candidates for one goal)
AUTO_OBJECTIVE_KEYS = {"embedding_distance": "encoder/goal_spearman_within_goal_train",
                       "sum": "reward/spearman_within_goal_train"}


def resolve_objective(cfg: DictConfig, rungs: list[dict] | None = None) -> str:
    """``planning.objective`` as the latent env plans with it.

    ``auto`` is the head that ranks the diagnostics' held-out random states against the **train** goals better,
    within a goal, in the last round in ``rungs`` that measured both: the reward head (``sum``) if its Spearman
    correlation with the true -cost is higher than the embedding distance's, else ``embedding_distance`` (also on a
    tie or a NaN). The test goals never enter the choice.

    Raises:
        ValueError: ``auto`` without a diagnostics round that measured both rankings.
    """
    objective = cfg.planning.objective
    if objective != "auto":
        return objective
    for rung in reversed(rungs or []):
        if all(key in rung for key in AUTO_OBJECTIVE_KEYS.values()):
            better = float(rung[AUTO_OBJECTIVE_KEYS["sum"]]) > float(rung[AUTO_OBJECTIVE_KEYS["embedding_distance"]])
            return "sum" if better else "embedding_distance"
    raise ValueError("planning.objective=auto needs the two heads' rankings that the diagnostics measure after each round "
                     f"({', '.join(AUTO_OBJECTIVE_KEYS.values())}); this run or checkpoint has no diagnostics round "
                     "with them yet: name the objective (embedding_distance, sum or terminal)")


# planning.abstain: the imagined rung's key of each planning objective's head (the reward-head objectives share one)
ABSTAIN_KEYS = {"embedding_distance": "imagined/distance_gain_spearman_low_train",
                "sum": "imagined/reward_gain_spearman_low_train",
                "terminal": "imagined/reward_gain_spearman_low_train"}


def resolve_abstain(cfg: DictConfig, rungs: list[dict] | None = None) -> dict | None:
    """What ``planning.abstain`` decides for ``cfg.planning.objective`` (already resolved): ``{"low", "abstained"}``,
    ``low`` the lower end of the 95% bootstrap interval of the planning head's imagined ranking on the train goals
    (:func:`deformnet_rl.diagnostics.imagined_diagnostics`: its predicted gain on the model's open-loop states
    against the true gain of the held-out actions, within a goal) in the last round in ``rungs`` that measured it;
    ``abstained`` when ``low`` is not above 0 (a NaN included): the model cannot be told, beyond the held-out set's
    noise, to rank what actions do. The test goals never enter. ``None`` without ``planning.abstain``.

    Raises:
        ValueError: ``planning.abstain=true`` without a diagnostics round that measured the interval.
    """
    if not cfg.planning.abstain:
        return None
    key = ABSTAIN_KEYS[cfg.planning.objective]
    for rung in reversed(rungs or []):
        if key in rung:
            low = float(rung[key])
            return {"low": low, "abstained": not low > 0}
    raise ValueError(f"planning.abstain=true needs {key}, the interval the diagnostics measure after each round "
                     "with diagnostics.trajectories >= 4 and diagnostics.samples > 0; this run or checkpoint has no "
                     "diagnostics round with it yet: set planning.abstain=false")


def planned_objective(policy) -> str | None:
    """The objective ``policy``'s planner scores candidates with (``planning.objective=auto`` resolved); ``None``
    for a policy without a latent planner (random actions, the sim oracle)."""
    return getattr(getattr(getattr(policy, "planner", None), "env", None), "objective", None)


def resolve_stop_margin(cfg: DictConfig, world_model, rungs: list[dict] | None = None) -> float | None:
    """``planning.stop_margin`` as the float the gate compares with (``None``: no gate).

    ``auto`` is the length of the model's one-step embedding error on the held-out random trajectories of the
    diagnostics (:func:`deformnet_rl.diagnostics.one_step_error_norm`, from the last round in ``rungs`` that
    measured it): the gate acts only on a predicted gain larger than the model's typical error. It is the
    embedding distance's unit, so it needs ``planning.objective=embedding_distance``.

    Raises:
        ValueError: ``auto`` with another objective or without a diagnostics round; a value that is not a
            number, ``null`` or ``auto``.
    """
    margin = cfg.planning.stop_margin
    if margin is None:
        return None
    if margin == "auto":
        if cfg.planning.objective != "embedding_distance":
            raise ValueError(f"planning.stop_margin=auto is the one-step error of the predicted embedding, the unit of "
                             f"planning.objective=embedding_distance; with objective={cfg.planning.objective} give a "
                             "number (e.g. 0)")
        norm = last_error_norm(rungs, world_model.embedding_dim)
        if norm is None:
            raise ValueError("planning.stop_margin=auto needs the held-out one-step error that the diagnostics measure "
                             "after each round (diagnostics.enabled=true); this run or checkpoint has no diagnostics "
                             "round yet: give a number (e.g. 0)")
        return norm
    if isinstance(margin, bool):
        raise ValueError(f"planning.stop_margin: expected a number, null or auto, got {margin!r}")
    try:
        value = float(margin)
    except (TypeError, ValueError):
        raise ValueError(f"planning.stop_margin: expected a number, null or auto, got {margin!r}") from None
    if value != value:
        raise ValueError("planning.stop_margin: expected a number, null or auto, got nan")
    return value


def make_policy(cfg: DictConfig, encoder, world_model, env, *, rungs: list[dict] | None = None):
    """The MPC policy for the configured planner, or ``None`` (random actions) for ``planner=random``.

    ``rungs``: the diagnostics rounds of the run (``planning.stop_margin=auto`` reads the last one's one-step
    error, :func:`resolve_stop_margin`; ``planning.objective=auto`` its two heads' rankings,
    :func:`resolve_objective`)."""
    if cfg.planning.stop_check and cfg.planning.stop_margin is None and cfg.planner not in ("random", "sim_oracle"):
        raise ValueError(f"planning.stop_check={str(cfg.planning.stop_check).lower()}: the check is part of the stop "
                         "gate, which planning.stop_margin=null turns off; set planning.stop_margin (e.g. 0) or "
                         "planning.stop_check=false")
    if cfg.planner == "sim_oracle":
        return make_oracle_policy(cfg, env)
    if cfg.planning.objective == "auto" and cfg.planner != "random":
        cfg = OmegaConf.merge(cfg, {"planning": {"objective": resolve_objective(cfg, rungs)}})
    planner = make_planner(cfg, world_model, env.action_spec)
    if planner is None:
        return None
    encoder_module = encoder.as_tensordict_module()
    abstain = resolve_abstain(cfg, rungs)
    # abstaining is the gate at an infinite margin: every evaluation episode stops before its first action (the
    # collection rounds, which do not read the gate, still act)
    margin = float("inf") if abstain and abstain["abstained"] else resolve_stop_margin(cfg, world_model, rungs)
    # auto: the check, until the evaluation chooses (choose_stop_check in evaluation.py); the collection rounds do
    # not read the gate, the diagnostics' closed loop does
    check = cfg.planning.stop_check is not False
    if isinstance(world_model, LatentDynamicsEnsemble):  # NeRF-dy's model: the same gate on its deterministic step
        policy = LatentMPCPolicy(encoder_module, planner, stop_margin=margin, stop_check=check)
    else:
        policy = DeformNetMPCPolicy(encoder_module, world_model, planner, stop_margin=margin,
                                    gain_start="decoded" if cfg.dynamics.decode_initial else "encoder",
                                    stop_check=check)
    policy.abstain = abstain  # what planning.abstain read and decided (None without it), for the results
    return policy


class _ActionSpecOnly:
    """Stands in for the env where only its action spec is read (models and planners in workers)."""

    def __init__(self, action_spec):
        self.action_spec = action_spec


def make_worker_policy(cfg: DictConfig, action_spec, encoder_state: dict, world_model_state: dict, *,
                       stop_margin: float | None = None, objective: str | None = None, worker: int = 0):
    """``policy_factory`` of a collector worker (``collect.workers > 1``): the MPC policy rebuilt in the
    worker from the current weights (the planners hold ``torch.Generator`` objects, which do not pickle).
    ``stop_margin``: the gate's margin as the main process resolved it (``planning.stop_margin=auto`` reads
    the diagnostics, which the workers do not have); ``objective`` likewise (``planning.objective=auto``).
    ``worker``: the worker's index; each worker's planner draws its own samples (seed ``planner_seed + 7919 *
    worker``), so two workers that start from the same state with the same goal still collect different
    trajectories."""
    if stop_margin is not None:
        cfg = OmegaConf.merge(cfg, {"planning": {"stop_margin": float(stop_margin)}})
    if objective is not None:
        cfg = OmegaConf.merge(cfg, {"planning": {"objective": objective}})
    if worker:
        cfg = OmegaConf.merge(cfg, {"planning": {"seed": planner_seed(cfg) + 7919 * worker}})
    env = _ActionSpecOnly(action_spec)
    encoder, _ = make_representation(cfg, env)
    encoder.load_state_dict(encoder_state)
    world_model = make_world_model(cfg, encoder, env)
    world_model.load_state_dict(world_model_state)
    return make_policy(cfg, encoder.eval(), world_model.eval(), env)


def _host_port(address: str) -> tuple[str, int] | None:
    host, _, port = str(address).removeprefix("ray://").rpartition(":")
    return (host, int(port)) if host and port.isdigit() else None


def check_ray_backend(cfg: DictConfig) -> None:
    """``collect.backend=ray``: ray importable and, for ``collect.ray.address=host:port``, something
    listening there, before any work (a cluster that does not answer would otherwise stall ``ray.init``)."""
    if cfg.collect.backend != "ray":
        return
    try:
        import ray  # noqa: F401
    except ImportError as err:
        raise ValueError(f"collect.backend=ray needs ray ({err}): pip install -e '.[ray]' (or pip install ray)") from None
    target = _host_port(cfg.collect.ray.address) if cfg.collect.ray.address not in (None, "auto") else None
    if target is not None:
        try:
            socket.create_connection(target, timeout=5.0).close()
        except OSError as err:
            raise ValueError(f"collect.ray.address={cfg.collect.ray.address!r}: nothing answers there ({err}); start "
                             "the head with `ray start --head` on that machine, or set it to null for a local "
                             "Ray instance") from None


def load_resume_checkpoint(path: Path) -> dict:
    """``resume=true``'s checkpoint at ``path``; a corrupt or unreadable one stops the run with one line
    naming it (the previous checkpoint is kept beside it)."""
    from deformnet_rl.checkpoint import CheckpointError, load_checkpoint

    try:
        return load_checkpoint(path)
    except CheckpointError as err:
        raise SystemExit(f"resume=true: {err}") from err


def make_parallel_collector(cfg: DictConfig, workers: int, create_env_fn, policy_factory, frames_per_batch: int,
                            total_frames: int):
    """The collector of ``collect.workers`` workers: TorchRL's multi-process ``Collector``
    (``collect.backend=local``) or its ``RayCollector`` (``ray``), each worker with its own env built by
    ``create_env_fn`` and its own policy from ``policy_factory`` (``None``: random actions); batches of
    ``frames_per_batch`` frames in all, stacked ``(workers, frames_per_batch // workers)``."""
    common = dict(frames_per_batch=frames_per_batch, total_frames=total_frames, split_trajs=False,
                  reset_at_each_iter=True)
    if cfg.collect.backend == "local":
        return Collector(create_env_fn, policy_factory=policy_factory, num_collectors=workers, sync=True, **common)
    from torchrl.collectors.distributed import RayCollector

    r = cfg.collect.ray
    init = ({"address": r.address} if r.address is not None else
            {"num_cpus": max(1, math.ceil(workers * r.num_cpus)), "include_dashboard": False})
    return RayCollector(
        [create_env_fn] * workers, policy_factory=policy_factory, sync=True, ray_init_config=init,
        remote_configs={"num_cpus": r.num_cpus, "num_gpus": 0, "memory": int(r.memory_gb * 1024 ** 3)},
        collector_kwargs={"reset_at_each_iter": True, "split_trajs": False},
        frames_per_batch=frames_per_batch, total_frames=total_frames)


def make_worker_env(cfg: DictConfig, primer=None):
    """``create_env_fn`` of a collector worker: its own task env (its own simulator scene), with ``primer``
    (the MPC policy's ``make_tensordict_primer()``) when the policy carries a recurrent latent (the RSSM)."""
    env = make_env(cfg, goal_split="train")
    return env if primer is None else TransformedEnv(env, primer, auto_unwrap=False)


# ---------------------------------------------------------------------------------------------- data
def make_replay_buffer(cfg: DictConfig, output_dir: Path, shares: int = 1
                       ) -> tuple[TensorDictReplayBuffer, TensorDictReplayBuffer]:
    """Two views of one on-disk ``LazyMemmapStorage``: sequences for the RSSM, frames for the NeRF.

    The frames live in ``output_dir/buffer/storage`` and survive a crash; ``buffer.dumps(output_dir /
    "buffer")`` then only writes metadata (the data is already there). ``shares``: the number of ranks the
    configured (global) batch sizes divide among; each buffer samples one rank's share.
    """
    scratch = output_dir / "buffer" / "storage"
    storage = LazyMemmapStorage(cfg.collect.buffer_size, scratch_dir=scratch, existsok=True)
    d = cfg.dynamics
    sequences = TensorDictReplayBuffer(
        storage=storage,
        # cache_values: the trajectory boundaries are found once, not re-read from disk at every sample
        # (the sampler clears its cache whenever the buffer is extended)
        sampler=SliceSampler(slice_len=d.sequence_length, traj_key=("collector", "traj_ids"),
                             strict_length=True, cache_values=True),
        batch_size=d.batch_size // shares * d.sequence_length,
    )
    frames = TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(),
                                    batch_size=cfg.representation.batch_size // shares)
    return sequences, frames


@torch.no_grad()
def refresh_embeddings(buffer: TensorDictReplayBuffer, encoder: PointNetEncoder, chunk: int = 256) -> None:
    """Re-encode every stored frame (current, next and goal clouds) with the current encoder, after
    fitting its embedding standardisation to the stored clouds.

    The dynamics model trains on stored embeddings (encoder frozen, paper Sec. III-C); refreshing them on a
    schedule keeps them in step with the newest encoder without encoding every sampled batch. Each cloud is
    encoded once (the current clouds' embeddings come out of the standardisation's fit), ``chunk`` frames are
    read at a time, and only the three embedding entries are written back.
    """
    storage = buffer.storage
    n = len(storage)
    was_training = encoder.training
    encoder.eval()
    current = None
    if n >= 2:
        current = encoder.fit_embedding_normalization(storage[torch.arange(n)]["point_cloud"])
    for start in range(0, n, chunk):
        idx = torch.arange(start, min(n, start + chunk))
        td = storage[idx]
        update = TensorDict(
            {
                "embedding": encoder.embed(td["point_cloud"]) if current is None else current[idx],
                "goal_embedding": encoder.embed(td["goal_point_cloud"]),
                ("next", "embedding"): encoder.embed(td["next", "point_cloud"]),
            },
            batch_size=[len(idx)],
        )
        storage.set(idx, update, set_cursor=False)  # in place: the other entries are left as they are
    encoder.train(was_training)


def with_embedding_slots(batch: TensorDictBase, embedding_dim: int, first_index: int = 0) -> TensorDictBase:
    """Adds zero ``embedding`` entries so the memmap storage has room for them from its first write, and
    ``frame_index`` (the storage position of each frame, which the goal relabeler's cost rows follow)."""
    shape = batch.batch_size
    batch.set("frame_index", torch.arange(first_index, first_index + shape.numel()).reshape(shape))
    zeros = torch.zeros(*shape, embedding_dim)
    batch.set("embedding", zeros)
    batch.set("goal_embedding", zeros.clone())
    batch.set(("next", "embedding"), zeros.clone())
    return batch


# ------------------------------------------------------------------------------------------- logging
def make_logger(cfg: DictConfig, output_dir: Path):
    """A TorchRL logger: ``WandbLogger`` (offline unless ``logger.mode=online``) or ``CSVLogger``."""
    if cfg.logger.backend == "none":
        return None
    if cfg.logger.backend == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name=cfg.run_name, log_dir=str(output_dir / "logs"), video_format="mp4")
    from torchrl.record.loggers import WandbLogger

    return WandbLogger(exp_name=cfg.run_name, offline=cfg.logger.mode == "offline", project=cfg.logger.project,
                       save_dir=str(output_dir), config=OmegaConf.to_container(cfg, resolve=True))


def log_scalars(logger, values: dict, step: int) -> None:
    if logger is None:
        return
    for key, value in values.items():
        if isinstance(value, (int, float)) and math.isfinite(value):
            logger.log_scalar(key, value, step=step)


# ------------------------------------------------------------------------------------------- results
def markdown_table(summary: dict, label: str) -> str:
    """A one-method table (kept for old callers; the recipe writes :func:`deformnet_rl.scoring.results_table`)."""
    names = list(summary)
    head = "| method | " + " | ".join(
        SHORT_NAMES.get(n, n) + (f" (x{summary[n]['scale']:g})" if summary[n]["scale"] != 1 else "") for n in names
    ) + " |"
    sep = "|---|" + "---|" * len(names)
    row = f"| {label} | " + " | ".join(f"{summary[n]['mean']:.3f} ± {summary[n]['std']:.3f}" for n in names) + " |"
    return "\n".join([head, sep, row])


def write_results(output_dir: Path, results: dict, table: str, stages: dict,
                  diagnostics: list | None = None) -> None:
    """``metrics.json`` (per method: summary, episodes and the No-op cost removed; per stage: wall time and
    peak memory; per training round: the learning diagnostics of every rung) and ``metrics.md`` (the table)."""
    output_dir.mkdir(parents=True, exist_ok=True)
    payload = {"methods": results, "stages": stages}
    if diagnostics is not None:
        payload["diagnostics"] = diagnostics
    (output_dir / "metrics.json").write_text(json.dumps(payload, indent=2))
    (output_dir / "metrics.md").write_text(table + "\n")

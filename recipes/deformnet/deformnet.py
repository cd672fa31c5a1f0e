"""DeformNet end to end: collect -> representation -> dynamics -> iCEM MPC rounds -> evaluate on test goals.

Run ``deformnet-rl train task=pinch preset=cpu`` (or ``python recipes/deformnet/deformnet.py ...``); any
config key can be overridden hydra-style, unknown keys are errors. ``resume=true`` continues a run that
was killed, from its last checkpoint.
"""
from __future__ import annotations

import functools
import math
import pickle
import resource
import time
from copy import deepcopy
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from tqdm.auto import tqdm

from deformnet_recipes.deformnet.deformnet_utils import (
    BEST_BY,
    UNSTORED_KEYS,
    check_ray_backend,
    clone_state,
    diagnostics_rng,
    episode_options,
    extend_schedule,
    fall_is_within_noise,
    is_better_representation,
    load_resume_checkpoint,
    log_scalars,
    make_env,
    make_logger,
    make_losses,
    make_parallel_collector,
    make_policy,
    make_replay_buffer,
    make_representation,
    make_representation_loss,
    make_rotation_augmenter,
    make_script_policy,
    make_worker_env,
    make_worker_policy,
    make_world_model,
    method_label,
    planned_objective,
    refresh_embeddings,
    representation_target,
    unwrapped_env,
    validate_config,
    with_embedding_slots,
    write_results,
)
from deformnet_recipes.deformnet.evaluation import (
    compare_methods,
    evaluate_policy,
    noop_episodes,
    save_model_figures,
)
from deformnet_recipes.deformnet.rungs import (
    collect_heldout,
    goal_set,
    heldout_states,
    measure_rungs,
    save_rungs_figure,
    start_costs,
    true_costs,
)
from deformnet_rl.allocator import retain_freed_memory
from deformnet_rl.checkpoint import (
    remove_stale_temporaries,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from deformnet_rl.diagnostics import (
    encoder_rank_difference,
    pairwise_chamfer,
    pairwise_d2cd,
    pairwise_soft_iou,
)
from deformnet_rl.distributed import DistributedContext
from deformnet_rl.metrics import chamfer_distance, d2cd, soft_iou
from deformnet_rl.relabeling import GoalPool, GoalRelabeler
from deformnet_rl.scoring import cost_of

_FRAME_KEYS = ("point_cloud", "rgb", "depth", "intrinsics", "extrinsics")


def nerf_frames(sample: TensorDictBase, use_next: bool, keys: tuple[str, ...] = _FRAME_KEYS) -> TensorDictBase:
    """The frames a NeRF step trains on: each sampled transition's current frame or, with ``use_next``, its
    current or next frame at random (the next frame of a trajectory's last step is stored nowhere else).
    ``keys``: the entries kept (the CD alignment's states take ``("point_cloud", "particles")``)."""
    frames = sample.select(*keys)
    if use_next:
        pick = torch.rand(sample.batch_size) < 0.5
        nxt = sample.get("next").select(*keys)
        frames = TensorDict({k: torch.where(pick.reshape(-1, *[1] * (frames[k].ndim - 1)), nxt[k], frames[k])
                             for k in keys}, sample.batch_size)
    return frames


def representation_losses(cfg: DictConfig, step, frames) -> TensorDictBase:
    """One representation update's losses: the NeRF's on a batch of frames and, with ``representation.cd_alignment``
    on, the alignment's on its own batch of ``cd_alignment.batch_size`` stored states (drawn after the NeRF's, so
    that a run with the alignment off draws what it always did)."""
    r = cfg.representation
    batch = nerf_frames(frames.sample(), r.train_on_next)
    if r.cd_alignment.weight <= 0:
        return step(batch)
    storage = frames.storage  # read directly: the frames buffer's own batch size is the NeRF's
    drawn = storage[torch.randint(len(storage), (r.cd_alignment.batch_size,))]
    states = nerf_frames(drawn, r.train_on_next, keys=("point_cloud", "particles"))
    return step(batch, states)


def dynamics_update(cfg: DictConfig, sequences, relabeler: GoalRelabeler, loss, optim, world_model) -> dict:
    """One dynamics update: a batch of stored sequences (this rank's share), its rewards scaled by
    ``dynamics.reward_scale`` and goals relabeled, a step of ``optim`` on ``loss``'s ``loss_*`` terms (gradient norm
    clipped at 100). Returns ``loss``'s output."""
    batch = sequences.sample().reshape(-1, cfg.dynamics.sequence_length)
    batch.set(("next", "reward"), batch.get(("next", "reward")) * cfg.dynamics.reward_scale)
    losses = loss(relabeler(batch))
    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
    optim.zero_grad()
    total.backward()
    torch.nn.utils.clip_grad_norm_(world_model.parameters(), 100.0)
    optim.step()
    return losses


def relabel_costs(cfg: DictConfig, env):
    """The task cost between stored states for goal relabeling, or None where a goal is not a state.

    Returns ``(pairwise, batched)``: ``pairwise(a (A, P, 3), b (B, P, 3)) -> (A, B)`` numpy costs for the
    goal pool and ``batched(x (n, P, 3), y (n, P, 3)) -> (n,)`` for HER's "future" goals, in the task's
    unit: Chamfer distance in metres, or ``1 - SIoU`` on the env's SIoU grid. D2CD tasks (a goal region,
    not a state) have none, unless ``dynamics.relabel_regions``: then a stored state's particles are the target set
    (D2CD to them, in metres; the task's goal twins are such states, their grains inside the region).
    """
    metric = cfg.task.metrics[0]
    if metric == "chamfer_distance":
        return pairwise_chamfer, chamfer_distance
    if metric == "d2cd" and cfg.dynamics.relabel_regions:
        return pairwise_d2cd, d2cd
    if metric == "soft_iou":
        bounds, resolution = unwrapped_env(env).soft_iou_grid
        return (lambda a, b: 1.0 - pairwise_soft_iou(a, b, bounds, resolution),
                lambda x, y: 1.0 - soft_iou(x, y, bounds, resolution))
    return None


def make_relabeler(cfg: DictConfig, env, *, seed: int, pool_seed: int, verbose: bool = True
                   ) -> tuple[GoalRelabeler, GoalPool | None]:
    """The dynamics batches' goal relabeler (``dynamics.relabel_fraction``, ``dynamics.future_relabel_fraction``)
    and its goal pool, or a relabeler of fraction 0 and ``None`` where the task's goals are not states
    (:func:`relabel_costs`; said once when ``verbose``). ``seed``: the relabeler's draws; ``pool_seed``: the pool's."""
    wants_relabel = cfg.dynamics.relabel_fraction > 0 or cfg.dynamics.future_relabel_fraction > 0
    relabel_cost = relabel_costs(cfg, env) if wants_relabel else None
    relabel = relabel_cost is not None
    if wants_relabel and not relabel and verbose:
        print(f"goal relabeling off: the goals of {cfg.task.name} are regions ({cfg.task.metrics[0]}), not states "
              "(dynamics.relabel_regions=true relabels with stored states' grains as the target set)")
    relabeler = GoalRelabeler(cfg.dynamics.relabel_fraction if relabel else 0.0,
                              reward_scale=cfg.dynamics.reward_scale, seed=seed,
                              future_fraction=cfg.dynamics.future_relabel_fraction if relabel else 0.0,
                              cost_fn=relabel_cost[1] if relabel else None)
    pool = GoalPool(cfg.dynamics.relabel_goals, relabel_cost[0], seed=pool_seed) if relabel else None
    return relabeler, pool


def update_goal_pool(relabeler: GoalRelabeler, storage, pool: GoalPool,
                     ranks: DistributedContext | None = None) -> None:
    """Bring the relabeling ``pool`` up to the storage and hand it to ``relabeler``: the task costs of every stored
    next state against each pool goal, for the rows added since the last call (:class:`GoalPool`, a reservoir),
    computed by rank 0 alone under ``torchrun`` and sent to the others; embeddings read from the storage (call
    after ``refresh_embeddings``, which re-encodes them with the current encoder)."""
    main = ranks is None or ranks.is_main
    pool.update(storage, compute=main, share=None if ranks is None else ranks.broadcast)
    relabeler.set_pool(storage[pool.indices]["next", "embedding"], pool.costs)


class Periodic:
    """``fn`` throttled: calling runs it when ``seconds`` have passed since it last ran; ``force()`` runs it now.

    For checkpoints, a full model + optimizer dump (tens of MB): after every collected trajectory it cost
    more than the trajectory.
    """

    def __init__(self, fn, seconds: float):
        self.fn, self.seconds, self.last = fn, seconds, time.perf_counter()

    def __call__(self) -> None:
        if time.perf_counter() - self.last >= self.seconds:
            self.force()

    def force(self) -> None:
        self.fn()
        self.last = time.perf_counter()


class CollectionError(RuntimeError):
    """A collection worker died; what was stored before it is checkpointed (``resume=true`` goes on)."""


def collect(env, policy, episodes: int, max_steps: int, buffer, embedding_dim: int, progress: dict, desc: str,
            checkpoint: Periodic, augment=None, parallel: tuple | None = None, keep: tuple = ()) -> None:
    """Collect ``episodes`` trajectories with a TorchRL ``Collector`` into ``buffer`` (one per batch),
    checkpointing as often as ``checkpoint`` allows and once at the end. ``augment`` (optional) maps a
    trajectory to extra copies (``collect.rotation_augmentation``), stored after it as trajectories of
    their own. ``keep``: entries of ``UNSTORED_KEYS`` to store all the same (Dreamer-V2 keeps ``goal_rgb``).
    ``parallel = (workers, create_env_fn, policy_factory, seed, cfg)`` collects with ``workers``
    workers (``make_parallel_collector``: TorchRL's multi-process collector or its RayCollector, one
    trajectory per worker per batch, seeds from ``seed``); ``policy_factory`` is ``None`` for random actions."""
    done_before = progress["collected"]
    remaining = episodes - done_before
    if remaining <= 0:
        return
    if parallel is None:
        collector = Collector(env, policy, frames_per_batch=max_steps, total_frames=remaining * max_steps,
                              split_trajs=False, reset_at_each_iter=True)
    else:
        workers, create_env_fn, policy_factory, seed, cfg = parallel
        batches = math.ceil(remaining / workers)
        collector = make_parallel_collector(cfg, workers, create_env_fn, policy_factory, workers * max_steps,
                                            batches * workers * max_steps)
        collector.set_seed(seed)
    try:
        _store_batches(collector, episodes, done_before, desc, buffer, embedding_dim, progress, checkpoint, augment,
                       [key for key in UNSTORED_KEYS if key not in keep])
    except _worker_errors() as err:
        if parallel is None:
            raise
        # a worker died (TorchRL: "At least one process failed ..."): keep what is stored, say how to go on
        checkpoint.force()
        raise CollectionError(f"{desc}: a collection worker failed ({err}). The {progress['collected']} complete "
                           "trajectories stored before it are checkpointed; rerun with resume=true to collect "
                           "the rest") from err
    finally:
        collector.shutdown()
    checkpoint.force()


def _worker_errors() -> tuple[type[BaseException], ...]:
    """What a dead worker raises: TorchRL's multi-process collector a ``RuntimeError``, Ray a ``RayError``."""
    try:
        from ray.exceptions import RayError
    except ImportError:
        return (RuntimeError,)
    return (RuntimeError, RayError)


def buffer_metadata(buffer_dir: Path) -> dict[str, bytes]:
    """Every file of the dumped replay buffer but its frames (``*.memmap``): a few KB of JSON and a pickle
    that the checkpoint keeps a copy of, since a kill during ``dumps`` leaves them cut short."""
    return {str(p.relative_to(buffer_dir)): p.read_bytes() for p in sorted(buffer_dir.rglob("*"))
            if p.is_file() and p.suffix != ".memmap"}


def load_buffer(buffer, buffer_dir: Path, state: dict) -> None:
    """``buffer.loads(buffer_dir)``; if its metadata is unreadable (the run was killed while ``dumps`` rewrote
    it), the checkpoint's copy from the last good dump is written back first. The frames are memmapped in
    place and the caller truncates the buffer to the checkpoint's length, so nothing stored is lost."""
    try:
        buffer.loads(buffer_dir)
        return
    except (ValueError, EOFError, OSError, pickle.UnpicklingError) as err:  # JSONDecodeError is a ValueError
        saved = state.get("buffer_meta")
        if not saved:
            raise SystemExit(f"resume=true: the replay buffer in {buffer_dir} is unreadable ({type(err).__name__}: "
                             f"{err}) and the checkpoint holds no copy of its metadata (written before it kept one)"
                             ) from err
        print(f"resume: the replay buffer's metadata in {buffer_dir} was cut short by the kill "
              f"({type(err).__name__}); restored it from the checkpoint")
    for name, content in saved.items():
        (buffer_dir / name).write_bytes(content)
    buffer.loads(buffer_dir)


def _store_batches(collector, episodes, done_before, desc, buffer, embedding_dim, progress, checkpoint, augment,
                   unstored):
    with tqdm(total=episodes, initial=done_before, desc=desc, unit="traj") as bar:
        for batch in collector:
            batch = batch.exclude(*unstored).cpu()
            # one trajectory per worker: (workers, T) from the multi-process collector, (T,) from one process
            trajectories = batch.unbind(0) if batch.ndim == 2 else [batch]
            for traj in trajectories:
                if progress["collected"] >= episodes:
                    break  # the last batch of a parallel collection may hold more than were asked for
                for copy in [traj, *(augment(traj) if augment is not None else [])]:
                    ids = copy.get(("collector", "traj_ids"))
                    # ids restart in every collector: offset them so that slices never join two trajectories
                    copy.set(("collector", "traj_ids"), ids - ids.min() + progress["next_traj_id"])
                    progress["next_traj_id"] = int(copy.get(("collector", "traj_ids")).max()) + 1
                    buffer.extend(with_embedding_slots(copy, embedding_dim, first_index=len(buffer)))
                progress["collected"] += 1
                bar.update(1)
            checkpoint()


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    retain_freed_memory()  # large temporaries reuse the heap (deformnet_rl.allocator)
    try:
        validate_config(cfg)
        check_ray_backend(cfg)
    except ValueError as err:
        # SystemExit passes through hydra's error report: one line and status 1, like hydra's own errors
        raise SystemExit(f"deformnet-rl train: {err}") from None
    try:
        # torchrun (WORLD_SIZE > 1): DDP over the updates; rank 0 alone collects, checkpoints, logs, evaluates
        ranks = DistributedContext.from_environment(cfg.device, timeout_s=cfg.distributed.timeout_s)
        for key in ("representation.batch_size", "dynamics.batch_size"):
            ranks.local_batch_size(OmegaConf.select(cfg, key), key)
    except (ValueError, RuntimeError) as err:
        raise SystemExit(f"deformnet-rl train: {err}") from None
    if ranks.device != cfg.device:
        cfg.device = ranks.device  # cuda -> cuda:<LOCAL_RANK>
    main_rank = ranks.is_main
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    timings: dict[str, float] = {}  # wall seconds per stage, summed over rounds
    peak_rss_mb: dict[str, float] = {}  # process peak RSS (MiB) when each stage last ended

    def mark(stage: str, t0: float, accumulate: bool = True) -> None:
        timings[stage] = (timings.get(stage, 0.0) if accumulate else 0.0) + time.perf_counter() - t0
        peak_rss_mb[stage] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    env = make_env(cfg, goal_split="train", seed=cfg.seed)
    try:
        augment = make_rotation_augmenter(cfg, env)
    except ValueError as err:
        raise SystemExit(f"deformnet-rl train: {err}") from None
    encoder, renderer = make_representation(cfg, env)
    world_model = make_world_model(cfg, encoder, env)
    nerf_loss, dynamics_loss = make_losses(cfg, encoder, renderer, world_model)
    rep_optim = torch.optim.Adam(nerf_loss.parameters(), lr=cfg.representation.lr)
    dyn_lr = cfg.dynamics.ensemble.lr if cfg.dynamics.model == "ensemble" else cfg.dynamics.lr
    dyn_optim = torch.optim.Adam(world_model.parameters(), lr=dyn_lr)
    # the other ranks train on their own copy of rank 0's buffer (rank_dir/buffer), re-read after each collection
    rank_dir = out if main_rank else out / "ranks" / str(ranks.rank)
    sequences, frames = make_replay_buffer(cfg, rank_dir, shares=ranks.world_size)
    logger = make_logger(cfg, out) if main_rank else None
    progress = {"round": 0, "collected": 0, "next_traj_id": 0, "rep_updates": 0, "dyn_updates": 0,
                # representation.rounds=best: the best round so far, the round it froze at, extra dynamics updates
                "rep_best": None, "rep_frozen_at": None, "rep_discarded": None, "rep_within_noise": [],
                "dyn_refit": 0,
                # each round's updates per stage (<stage>.epochs makes them follow the buffer; resume reads them back)
                "schedule": {"representation": [], "dynamics": []}}
    keep_best = cfg.representation.rounds == "best"
    best_key = BEST_BY[cfg.representation.best_by]  # the diagnostics figure rounds=best compares
    best_state: dict | None = None  # the best round's encoder and NeRF weights (representation.rounds=best)

    buffer_dir = out / "buffer"
    relabeler, goal_pool = make_relabeler(cfg, env, seed=cfg.seed + ranks.rank, pool_seed=cfg.seed,
                                          verbose=main_rank)
    rungs_history: list[dict] = []

    def checkpoint():
        if not main_rank:
            return
        # The frames are already on disk (memmap in buffer/storage); dumping in place writes only the
        # metadata. The checkpoint records the length so that frames written after it are dropped on resume.
        sequences.dumps(buffer_dir)
        save_checkpoint(
            {"progress": dict(progress), "buffer_meta": buffer_metadata(buffer_dir),
             "encoder": encoder.state_dict(), "renderer": renderer.state_dict(),
             "world_model": world_model.state_dict(), "rep_optim": rep_optim.state_dict(),
             "dyn_optim": dyn_optim.state_dict(), "rng": rng_state(), "buffer_len": len(sequences),
             "config": OmegaConf.to_container(cfg, resolve=True), "timings": timings,
             "peak_rss_mb": peak_rss_mb, "diagnostics": rungs_history, "rep_best_state": best_state},
            ckpt_path,
        )

    periodic_checkpoint = Periodic(checkpoint, cfg.checkpoint_every)

    if cfg.resume and main_rank:
        for leftover in remove_stale_temporaries(ckpt_path):
            print(f"resume: removed {leftover.name}, left by a checkpoint write that was killed")
    if cfg.resume and ckpt_path.exists():
        state = load_resume_checkpoint(ckpt_path)
        encoder.load_state_dict(state["encoder"])
        renderer.load_state_dict(state["renderer"])
        world_model.load_state_dict(state["world_model"])
        rep_optim.load_state_dict(state["rep_optim"])
        dyn_optim.load_state_dict(state["dyn_optim"])
        if main_rank:
            load_buffer(sequences, buffer_dir, state)
        if main_rank and len(sequences) != state["buffer_len"]:
            # killed between the buffer's metadata and the checkpoint: forget the frames after it
            sequences.storage._len = state["buffer_len"]
            sequences._writer._cursor = state["buffer_len"] % cfg.collect.buffer_size
        progress.update(state["progress"])
        timings.update(state["timings"])
        peak_rss_mb.update(state["peak_rss_mb"])
        rungs_history[:] = state.get("diagnostics", [])
        best_state = state.get("rep_best_state")
        set_rng_state(state["rng"])
        if main_rank:
            print(f"resumed from {ckpt_path}: {progress}")
    elif cfg.resume and main_rank:
        print(f"resume=true but no checkpoint in {out}: starting fresh")
    if ranks.enabled:
        torch.manual_seed(cfg.seed + 7919 * ranks.rank)  # each rank draws its own batches (rank 0 as alone)
    # DDP: gradients averaged over the ranks; the loss modules when alone
    rep_step = ranks.wrap(make_representation_loss(cfg, nerf_loss))
    dyn_step = ranks.wrap(dynamics_loss)

    def sync_buffer() -> None:
        """Under torchrun, after rank 0 collected (and dumped the buffer with its checkpoint): the other
        ranks wait for it, then read the buffer into their own copy; everyone takes rank 0's progress."""
        nonlocal sequences, frames
        if not ranks.enabled:
            return
        if main_rank:
            sequences.dumps(buffer_dir)  # metadata only (the frames are on disk): what rank 0 holds now
        ranks.barrier()
        if not main_rank:
            # fresh buffers: a new sampler (SliceSampler caches trajectory bounds) over a copy of rank 0's data
            sequences, frames = make_replay_buffer(cfg, rank_dir, shares=ranks.world_size)
            sequences.loads(buffer_dir)
        progress.update(ranks.broadcast(dict(progress)))
        trajectories = progress["next_traj_id"]
        if trajectories < ranks.world_size:
            raise SystemExit(f"deformnet-rl train: {ranks.world_size} ranks but the buffer holds {trajectories} "
                             "trajectories; each rank samples its own share: collect at least one per rank")

    max_steps = cfg.env.max_steps
    emb_dim = encoder.embedding_dim

    def parallel(policy=None):
        """``collect``'s worker setting for ``collect.workers > 1`` or ``collect.backend=ray`` (``None``: this
        process): each worker rebuilds ``policy`` from its current weights (``None``: random actions). Worker
        seeds follow the run's seed and how many trajectories are already stored, so a resumed run draws what
        an uninterrupted one would have drawn next, never a repeat."""
        if cfg.collect.workers == 1 and cfg.collect.backend == "local":
            return None
        factory = primer = None
        if policy is not None:
            weights = [clone_state(m) for m in (encoder, world_model)]
            action_spec = env.action_spec.clone()
            # the objective as this process resolved it (planning.objective=auto reads the diagnostics)
            objective = planned_objective(policy)
            # one factory per worker: each worker's planner draws its own samples
            factory = [functools.partial(make_worker_policy, cfg, action_spec, *weights,
                                         stop_margin=getattr(policy, "stop_margin", None),
                                         objective=objective, worker=i)
                       for i in range(cfg.collect.workers)]
            primer = policy.make_tensordict_primer() if hasattr(policy, "make_tensordict_primer") else None
        env_fn = functools.partial(make_worker_env, cfg, primer)
        return cfg.collect.workers, env_fn, factory, cfg.seed + 1_000_003 * (1 + progress["collected"]), cfg

    # -- stage 1: random trajectories ------------------------------------------------------------------
    t0 = time.perf_counter()
    if progress["round"] == 0 and main_rank:
        try:
            collect(env, None, cfg.collect.random_trajectories, cfg.collect.random_steps or max_steps, sequences,
                    emb_dim, progress, "collect (random)", periodic_checkpoint, augment, parallel())
        except CollectionError as err:
            raise SystemExit(f"deformnet-rl train: {err}") from None
    # -- stage 1b (collect.scripted): trajectories around the train goals' scripts, in this process
    scripted = cfg.collect.scripted.trajectories
    if scripted and progress["round"] == 0 and main_rank:
        first = cfg.collect.random_trajectories
        script_policy = make_script_policy(cfg, env, episodes_before=max(0, progress["collected"] - first))
        collect(env, script_policy, first + scripted, cfg.collect.random_steps or max_steps, sequences, emb_dim,
                progress, "collect (train-goal scripts)", periodic_checkpoint, augment)
    sync_buffer()
    mark("collect_random", t0)

    # -- held-out data for the diagnostics: random trajectories never stored, and the goals of both splits
    heldout = goals = goal_costs = goal_start_costs = test_env = None
    if cfg.diagnostics.enabled and main_rank:
        t0 = time.perf_counter()
        heldout_path = out / "heldout.pt"
        with diagnostics_rng(cfg):
            if heldout_path.exists():
                heldout = torch.load(heldout_path, weights_only=False)
            else:
                heldout = collect_heldout(env, cfg.diagnostics.trajectories, max_steps, seed=cfg.seed + 500)
                torch.save(heldout, heldout_path)
            goals = {split: goal_set(env, split) for split in ("train", "test")}
            goal_costs = {split: true_costs(env, heldout, goals[split]) for split in goals}
            goal_start_costs = {split: start_costs(env, heldout, goals[split]) for split in goals}
        mark("diagnostics", t0)

    def closed_loop(split: str, rung: dict):
        nonlocal test_env
        if split == "test" and test_env is None:
            test_env = make_env(cfg, goal_split=cfg.evaluation.goal_split, seed=cfg.seed + 1000)
        run_env = env if split == "train" else test_env
        policy = make_policy(cfg, encoder.eval(), world_model.eval(), run_env, rungs=[*rungs_history, rung])
        rows, _ = evaluate_policy(run_env, policy, cfg.diagnostics.planner_episodes, max_steps,
                                  seed=cfg.seed + 2000, desc=f"diagnostics ({split} goals)",
                                  options=episode_options(cfg, run_env, "train" if split == "train"
                                                          else cfg.evaluation.goal_split))
        final = float(np.mean([cost_of(r, cfg.task.metrics)[1] for r in rows]))
        start = float(np.mean([cost_of(r, cfg.task.metrics)[1] for r in noop_episodes(rows)]))
        return final, start

    def rho_against_best(round_: int) -> dict[str, float]:
        best_encoder = deepcopy(encoder)
        best_encoder.load_state_dict(best_state["encoder"])
        states, particles = heldout_states(heldout)
        r = encoder_rank_difference(best_encoder, encoder, states, particles, seed=cfg.seed + round_)
        return {"encoder/rho_minus_best": r["difference"], "encoder/rho_minus_best_low": r["low"],
                "encoder/rho_minus_best_high": r["high"]}

    def measure_round(round_: int) -> None:
        """Rank 0, after a round's training: the model figure and (once per round) the diagnostics rungs."""
        save_model_figures(out / f"model_round{round_}.png", encoder, renderer, world_model, sequences.storage,
                           max_steps, logger=logger, step=progress["rep_updates"])
        if cfg.diagnostics.enabled and len(rungs_history) <= round_:
            t0 = time.perf_counter()
            rung = measure_rungs(cfg, encoder, renderer, world_model, heldout, goals, goal_costs,
                                 closed_loop if cfg.diagnostics.planner_episodes > 0 else None,
                                 first_costs=goal_start_costs)
            if keep_best:  # which round's encoder and NeRF this round's model uses
                frozen_at = progress["rep_frozen_at"]
                rung["representation/round"] = float(round_ if frozen_at is None else frozen_at)
                discarded = progress["rep_discarded"]
                if discarded is not None and discarded["round"] == round_:
                    rung[f"{best_key}_discarded"] = discarded["rho"]  # the compared figure of the discarded round
                    rung.update(discarded.get("vs_best", {}))
                elif frozen_at is None and best_state is not None and cfg.representation.best_by == "embedding_cd":
                    # the comparison the decision below makes, with the held-out set's noise: this round's rho
                    # minus the best round's on the same states, and its paired 95% bootstrap interval
                    rung.update(rho_against_best(round_))
            rungs_history.append(rung)
            log_scalars(logger, {f"diagnostics/{k}": v for k, v in rung.items()}, progress["rep_updates"])
            save_rungs_figure(rungs_history, out / "diagnostics.png", logger=logger, step=progress["rep_updates"])
            print(f"diagnostics, round {round_}: " + ", ".join(f"{k} {v:.3g}" for k, v in rung.items()
                                                                if "_k" not in k or k.endswith("_k1")))
            mark("diagnostics", t0)
            encoder.train(), renderer.train(), world_model.train()

    for round_ in range(progress["round"], cfg.collect.rounds + 1):
        target_collected = (cfg.collect.random_trajectories + cfg.collect.scripted.trajectories
                            + round_ * cfg.collect.trajectories_per_round)
        if round_ > 0 and progress["collected"] < target_collected:
            t0 = time.perf_counter()
            if main_rank:
                policy = make_policy(cfg, encoder.eval(), world_model.eval(), env, rungs=rungs_history)
                stateful = hasattr(policy, "make_tensordict_primer")  # the RSSM's latent rides in the env
                mpc_env = TransformedEnv(env, policy.make_tensordict_primer(), auto_unwrap=False) if stateful else env
                try:
                    collect(mpc_env, policy, target_collected, max_steps, sequences, emb_dim, progress,
                            f"collect (round {round_}, {cfg.planner})", periodic_checkpoint, augment,
                            parallel(policy))
                except CollectionError as err:
                    raise SystemExit(f"deformnet-rl train: {err}") from None
            sync_buffer()
            mark("collect_mpc", t0)

        while True:  # once more when representation.rounds=best restored an earlier representation
            # -- stage 2 + 3, in blocks of `train_block` updates (checkpoint checks between blocks).
            # train_order=sequential (paper Sec. III-C): the representation first, then the dynamics on the
            # frozen encoder's embeddings, re-encoded once. interleaved (Sec. IV-D): a block of each in turn,
            # the buffer re-encoded after every representation block.
            # this round's updates of each stage: <stage>.updates, or <stage>.epochs over what the buffer holds now
            this_round = extend_schedule(cfg, progress, round_, len(sequences))
            rep_target = representation_target(cfg, round_, progress)  # representation.rounds: when it freezes
            dyn_target = sum(progress["schedule"]["dynamics"][:round_ + 1]) + progress["dyn_refit"]
            if main_rank and (cfg.representation.epochs is not None or cfg.dynamics.epochs is not None):
                print(f"round {round_}: {len(sequences)} stored transitions; {this_round['representation']} "
                      f"representation and {this_round['dynamics']} dynamics updates this round (epochs: "
                      f"{cfg.representation.epochs}, {cfg.dynamics.epochs})")
            block = cfg.train_block
            encoder.train(), renderer.train(), world_model.train()
            bar = tqdm(total=rep_target + dyn_target, initial=progress["rep_updates"] + progress["dyn_updates"],
                       desc=f"train (round {round_})", unit="update", disable=not main_rank)
            refreshed_for = None  # (encoder updates, buffer length) the stored embeddings were computed at
            while progress["rep_updates"] < rep_target or progress["dyn_updates"] < dyn_target:
                t0 = time.perf_counter()
                n_rep = min(block, rep_target - progress["rep_updates"])
                for _ in range(n_rep):
                    losses = representation_losses(cfg, rep_step, frames)
                    rep_optim.zero_grad()
                    sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
                    rep_optim.step()
                    progress["rep_updates"] += 1
                    bar.update(1)
                    if progress["rep_updates"] % cfg.representation.log_every == 0:
                        scalars = {"representation/loss_rec": float(losses["loss_rec"].detach()),
                                   "representation/psnr": float(losses["psnr"])}
                        postfix = {"psnr": f"{float(losses['psnr']):.1f}"}
                        if "cd_alignment_error" in losses.keys():
                            scalars["representation/cd_alignment_error"] = float(losses["cd_alignment_error"])
                            postfix["cd_align"] = f"{float(losses['cd_alignment_error']):.3f}"
                        log_scalars(logger, scalars, progress["rep_updates"])
                        bar.set_postfix(**postfix)
                mark("representation", t0)
                t0 = time.perf_counter()
                encoder_training = progress["rep_updates"] < rep_target
                n_dyn = min(block, dyn_target - progress["dyn_updates"])
                if cfg.train_order == "sequential" and encoder_training:
                    n_dyn = 0  # its embeddings would be stale at the next refresh
                if n_dyn > 0 and refreshed_for != (progress["rep_updates"], len(sequences)):
                    # only when the encoder or the buffer changed
                    refresh_embeddings(sequences, encoder)
                    if relabeler.fraction > 0:
                        # its own stage: the pool's true-cost matrix is the dynamics stage's largest single
                        # computation (benchmarks/relabel_pool.py), and "dynamics" leaves it out
                        t_pool = time.perf_counter()
                        update_goal_pool(relabeler, sequences.storage, goal_pool, ranks)
                        mark("relabel_pool", t_pool)
                        t0 += time.perf_counter() - t_pool
                    refreshed_for = (progress["rep_updates"], len(sequences))
                for _ in range(n_dyn):
                    losses = dynamics_update(cfg, sequences, relabeler, dyn_step, dyn_optim, world_model)
                    progress["dyn_updates"] += 1
                    bar.update(1)
                    if progress["dyn_updates"] % cfg.dynamics.log_every == 0:
                        log_scalars(logger, {f"dynamics/{k}": float(v.detach()) for k, v in losses.items()},
                                    progress["dyn_updates"])
                        bar.set_postfix(embedding_mse=f"{float(losses['embedding_mse']):.2f}",
                                        reward_mae=f"{float(losses['reward_mae']):.3f}")
                mark("dynamics", t0)
                more = progress["rep_updates"] < rep_target or progress["dyn_updates"] < dyn_target
                if more:
                    periodic_checkpoint()
            periodic_checkpoint.force()  # the end of the round's training, once
            bar.close()
            ranks.check_in_sync(encoder, renderer, world_model, what="models")  # DDP kept them equal
            if main_rank:
                with diagnostics_rng(cfg):
                    measure_round(round_)
            if not keep_best or progress["rep_frozen_at"] is not None:
                break
            # rank 0 alone measured the held-out rho; every rank takes the same decision from it and keeps (or
            # restores) its own copy of the best round's weights, which DDP kept equal on all ranks
            rho = ranks.broadcast(rungs_history[round_][best_key] if main_rank else None)
            best = progress["rep_best"]
            if is_better_representation(rho, best):  # the best so far: remember it, go on training it
                progress["rep_best"] = {"round": round_, "rho": rho, "rep_updates": progress["rep_updates"]}
                best_state = {"encoder": clone_state(encoder), "renderer": clone_state(renderer)}
                break
            high = ranks.broadcast(rungs_history[round_].get("encoder/rho_minus_best_high") if main_rank else None)
            if fall_is_within_noise(cfg, high):  # freeze_on=fall_beyond_noise: a fall inside the noise trains on
                progress["rep_within_noise"] = [*progress.get("rep_within_noise", []), round_]
                if main_rank:
                    print(f"representation.rounds=best: round {round_}'s {best_key} {rho:.3f} < round "
                          f"{best['round']}'s {best['rho']:.3f}, within the held-out noise (interval up to "
                          f"{high:+.3f}): training goes on; round {best['round']} stays the best")
                break
            # worse than an earlier round on the held-out states: back to that round's encoder and NeRF, frozen
            # from now on, and this round's dynamics updates once more on its embeddings (then re-measured)
            encoder.load_state_dict(best_state["encoder"])
            renderer.load_state_dict(best_state["renderer"])
            measured = rungs_history.pop() if main_rank else {}  # this round is measured again below
            progress["rep_discarded"] = {"round": round_, "rho": rho, "rep_updates": progress["rep_updates"],
                                         "vs_best": {k: v for k, v in measured.items() if "rho_minus_best" in k}}
            progress["rep_frozen_at"] = best["round"]
            progress["rep_updates"] = best["rep_updates"]
            progress["dyn_refit"] += this_round["dynamics"]
            if main_rank:
                vs = progress["rep_discarded"]["vs_best"]
                noise = (f" ({vs['encoder/rho_minus_best']:+.3f} [{vs['encoder/rho_minus_best_low']:+.3f}, "
                         f"{vs['encoder/rho_minus_best_high']:+.3f}] on the same held-out states)") if vs else ""
                print(f"representation.rounds=best: round {round_}'s {best_key} {rho:.3f} < round {best['round']}'s "
                      f"{best['rho']:.3f}{noise}: back to round {best['round']}'s encoder and NeRF, frozen from now on; "
                      f"the dynamics re-fit to them ({this_round['dynamics']} updates) and the round is measured "
                      "again")
            periodic_checkpoint.force()
        progress["round"] = round_ + 1
        periodic_checkpoint.force()

    del rep_step, dyn_step  # DDP's reducers go before their process group (freed after it, they could hang)
    if not main_rank:  # rank 0 evaluates and writes the results; this rank waits for it in close()
        ranks.close()
        return {}
    # -- stage 4: closed-loop evaluation on the held-out goals ------------------------------------------
    t0 = time.perf_counter()
    if test_env is None:
        test_env = make_env(cfg, goal_split=cfg.evaluation.goal_split, seed=cfg.seed + 1000)
    encoder.eval(), renderer.eval(), world_model.eval()
    label = method_label(cfg)
    results, table = compare_methods(cfg, test_env, encoder, world_model, label, strips_dir=out, logger=logger,
                                     rungs=rungs_history)
    mark("evaluate", t0, accumulate=False)
    write_results(out, results, table, {"seconds": timings, "peak_rss_mb": peak_rss_mb},
                  diagnostics=rungs_history if cfg.diagnostics.enabled else None)
    print(f"\n{cfg.task.name} ({cfg.preset.name} preset), {cfg.evaluation.episodes} episodes on "
          f"{cfg.evaluation.goal_split} goals:\n{table}\n")
    print("stage wall times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    print(f"results: {out / 'metrics.json'}, {out / 'metrics.md'}")
    if logger is not None and hasattr(logger, "experiment") and hasattr(logger.experiment, "finish"):
        logger.experiment.finish()
    ranks.close()
    return results


if __name__ == "__main__":
    main()

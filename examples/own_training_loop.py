"""DeformNet's parts in a training loop of your own: SyntheticPoke from random data to closed-loop planning.

No recipe and no config: the TorchRL env, collector and replay buffers, and DeformNet's modules and losses, wired in
one file. The steps are the paper's (Sec. III):

1. collect random trajectories with TorchRL's ``Collector`` into one replay-buffer storage;
2. train the PointNet encoder and the conditional NeRF with :class:`~deformnet_rl.objectives.NeRFLoss` on stored
   frames (rays through the object's pixels, integrated inside the workspace box);
3. freeze the encoder, standardise its embedding on the stored clouds and encode every stored frame;
4. train the RSSM with :class:`~deformnet_rl.objectives.DeformNetDynamicsLoss` on ``SliceSampler`` sequences;
5. plan with :class:`~deformnet_rl.planners.ICEMPlanner` on :class:`~deformnet_rl.world_model.DeformNetLatentEnv`
   (the objective: the predicted embedding's distance to the goal's) inside :class:`~deformnet_rl.planners.DeformNetMPCPolicy` (with the stop gate at margin 0), on the test goals;
   score the final Chamfer distance against doing nothing (each episode's start state) and a random policy, episode
   by episode on the same seeds.

The sizes are those of the recipe's SyntheticPoke defaults (``deformnet-rl train task=synthetic_poke``), which does
the same with more: hindsight goal relabeling, the per-round diagnostics, checkpoints, and the clouds' embeddings
refreshed as the encoder trains. Its defaults reached 0.37x and 0.44x the No-op cost in two runs (README, "Does it
learn?"); what this plain loop reaches is printed at its end, and the README gives a measured run.

Usage::

    python examples/own_training_loop.py                 # the recipe's SyntheticPoke sizes (README: its time)
    python examples/own_training_loop.py --trajectories 100 --nerf-updates 20 --rssm-updates 50 --episodes 4
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler, SliceSampler
from torchrl.envs import Compose, GymEnv, InitTracker, TransformedEnv
from tqdm.auto import tqdm

import deformnet_envs  # noqa: F401  (registers DeformNet/<Task>-v0)
from deformnet_rl.allocator import retain_freed_memory
from deformnet_rl.metrics import chamfer_distance
from deformnet_rl.modules import ConditionalNeRF, NeRFRenderer, PointNetEncoder
from deformnet_rl.objectives import DeformNetDynamicsLoss, NeRFLoss
from deformnet_rl.planners import DeformNetMPCPolicy, ICEMPlanner
from deformnet_rl.scoring import cost_reduction
from deformnet_rl.seeding import reseed_episode
from deformnet_rl.transforms import RGBDToPointCloud
from deformnet_rl.world_model import DeformNetLatentEnv, DeformNetWorldModel

BOUNDS = [[-0.06, -0.06, 0.001], [0.06, 0.06, 0.05]]  # the workspace box: the crop of the clouds, the NeRF's rays
STEPS = 3  # pokes per episode
REWARD_SCALE = 100.0  # rewards are minus the CD in metres: x100 gives the reward head centimetres to fit
# the goal's own views only serve its fused cloud (goal_point_cloud); nothing trains on them
UNSTORED = ("goal_rgb", "goal_depth", "goal_particles")


def make_env(split: str, seed: int) -> TransformedEnv:
    env = TransformedEnv(
        GymEnv("DeformNet/SyntheticPoke-v0", goal_split=split, num_views=2, resolution=32, max_steps=STEPS,
               randomize_lighting=True),
        Compose(RGBDToPointCloud(512, bounds=BOUNDS, seed=seed), InitTracker()),
    )
    env.set_seed(seed)
    return env


def collect_random(env, trajectories: int, size: int, embedding_dim: int) -> LazyTensorStorage:
    """``trajectories`` random ones, one per batch of TorchRL's collector, into one in-memory storage."""
    storage = LazyTensorStorage(size)
    buffer = TensorDictReplayBuffer(storage=storage)
    collector = Collector(env, None, frames_per_batch=STEPS, total_frames=trajectories * STEPS,
                          reset_at_each_iter=True)  # policy None: uniform random actions
    for batch in tqdm(collector, total=trajectories, desc="collect (random)", unit="traj"):
        batch = batch.exclude(*UNSTORED, *[("next", k) for k in UNSTORED])
        zeros = torch.zeros(*batch.shape, embedding_dim)  # the embeddings' slots, written once the encoder is trained
        batch.update({"embedding": zeros, "goal_embedding": zeros.clone(), ("next", "embedding"): zeros.clone()})
        buffer.extend(batch)
    collector.shutdown()
    return storage


def train_representation(storage, encoder, renderer, updates: int, batch_size: int) -> None:
    frames = TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=batch_size)
    loss = NeRFLoss(encoder, renderer, num_rays=512, workspace_bounds=BOUNDS, object_ray_fraction=0.5)
    optim = torch.optim.Adam(loss.parameters(), lr=5e-4)
    keys = ("point_cloud", "rgb", "depth", "intrinsics", "extrinsics")
    bar = tqdm(range(updates), desc="encoder + NeRF", unit="update")
    for _ in bar:
        sample = frames.sample()
        # half the frames from the transitions' next step: a trajectory's last frame is stored nowhere else
        pick = torch.rand(sample.shape[0]) < 0.5
        batch = TensorDict({k: torch.where(pick.reshape(-1, *[1] * (sample[k].ndim - 1)), sample["next", k], sample[k])
                            for k in keys}, sample.shape)
        out = loss(batch)
        optim.zero_grad()
        out["loss_rec"].backward()
        optim.step()
        bar.set_postfix(psnr=f"{float(out['psnr']):.1f}")


@torch.no_grad()
def encode_storage(storage, encoder) -> None:
    """The frozen encoder's embeddings of every stored cloud, written in place (the dynamics train on them)."""
    encoder.eval()
    everything = storage[torch.arange(len(storage))]
    current = encoder.fit_embedding_normalization(everything["point_cloud"])  # per-entry mean, one RMS scale
    storage.set(torch.arange(len(storage)), TensorDict({
        "embedding": current,
        "goal_embedding": encoder.embed(everything["goal_point_cloud"]),
        ("next", "embedding"): encoder.embed(everything["next", "point_cloud"]),
    }, [len(storage)]), set_cursor=False)


def train_dynamics(storage, world_model, updates: int, batch_size: int, sequence_length: int = 2) -> None:
    sequences = TensorDictReplayBuffer(
        storage=storage, batch_size=batch_size * sequence_length,
        sampler=SliceSampler(slice_len=sequence_length, traj_key=("collector", "traj_ids"), strict_length=True))
    loss = DeformNetDynamicsLoss(world_model, decode_initial=True)
    optim = torch.optim.Adam(world_model.parameters(), lr=6e-4)
    bar = tqdm(range(updates), desc="RSSM", unit="update")
    for _ in bar:
        batch = sequences.sample().reshape(-1, sequence_length)
        batch.set(("next", "reward"), batch.get(("next", "reward")) * REWARD_SCALE)
        out = loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optim.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(world_model.parameters(), 100.0)
        optim.step()
        bar.set_postfix(embedding_mse=f"{float(out['embedding_mse']):.3f}")


def run_episodes(env, policy, episodes: int, seed: int, goals: list[str]) -> tuple[list[float], list[float]]:
    """``(start CD, final CD)`` per episode (the true particles against the goal's: privileged, for scoring only); episode ``i`` reseeded whole with ``seed + i`` on goal ``i mod G``, and
    ended before a step the policy's stop gate writes ``stop`` for. ``policy=None``: random actions."""
    run_env = env if policy is None else TransformedEnv(env, policy.make_tensordict_primer(), auto_unwrap=False)
    starts, finals = [], []
    for i in range(episodes):
        reseed_episode(run_env, policy, seed + i)
        td = run_env.reset(options={"goal": goals[i % len(goals)]})
        starts.append(float(chamfer_distance(td["particles"], td["goal_particles"])))
        for _ in range(STEPS):
            td = run_env.rand_action(td) if policy is None else td.update(policy(td))
            if "stop" in td.keys() and bool(td["stop"].all()):
                break  # the model expects no gain from this step: keep the state it reached
            td = run_env.step(td)
            done = bool(td["next", "done"].any())
            td = run_env.step_mdp(td)
            if done:
                break
        finals.append(float(chamfer_distance(td["particles"], td["goal_particles"])))
    return starts, finals


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectories", type=int, default=1500, help="random trajectories to train on")
    parser.add_argument("--nerf-updates", type=int, default=300)
    parser.add_argument("--rssm-updates", type=int, default=3000)
    parser.add_argument("--episodes", type=int, default=60, help="test episodes (the goals cycled)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for name in ("trajectories", "nerf_updates", "rssm_updates", "episodes"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}: expected a positive count, got {getattr(args, name)}")
    retain_freed_memory()  # glibc: large temporaries reuse the heap instead of fresh page-faulted mmaps
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()

    env = make_env("train", args.seed)
    lo, hi = np.asarray(BOUNDS)
    center, radius = tuple((lo + hi) / 2), float(np.linalg.norm(hi - lo) / 2)
    # the dynamics and the planner's distance see e_d alone (the recipe's dynamics.embedding_latents): with the paper's
    # [e_d | e_a] the randomised lighting, which e_a encodes, moves the embedding's distance to the goal too
    encoder = PointNetEncoder(position_center=center, position_scale=radius / 2, embedding_latents="deformation")
    storage = collect_random(env, args.trajectories, args.trajectories * STEPS, encoder.embedding_dim)
    renderer = NeRFRenderer(ConditionalNeRF(hidden_dim=128, num_density_layers=3, scene_center=center,
                                            scene_radius=radius), near=0.05, far=0.3, num_samples=32, bounds=BOUNDS)
    train_representation(storage, encoder, renderer, args.nerf_updates, batch_size=2)
    encode_storage(storage, encoder)
    world_model = DeformNetWorldModel(encoder.embedding_dim, env.action_spec.shape[-1], action_frequencies=3,
                                      reward_compare=True)
    train_dynamics(storage, world_model, args.rssm_updates, batch_size=64)
    world_model.eval()

    # planning: the world model as a TorchRL model env, iCEM on it, the MPC policy around both
    test_env = make_env("test", args.seed + 1000)
    # the objective: minus the distance of each predicted embedding to the goal's (the recipe's default; the
    # reward head's sum, the env's default, planned worse wherever both were measured, docs/learning.md)
    latent_env = DeformNetLatentEnv(world_model, test_env.action_spec.clone(), objective="embedding_distance")
    planner = ICEMPlanner(latent_env, planning_horizon=2,
                          optim_steps=20, num_candidates=512, top_k=32, grad_steps=2, init_std=1.0, seed=args.seed)
    policy = DeformNetMPCPolicy(encoder.as_tensordict_module(), world_model, planner, stop_margin=0.0,
                                gain_start="decoded")
    goals = list(test_env.base_env._env.unwrapped.split_goal_names("test"))
    seed = args.seed + 1000
    noop, deformnet = run_episodes(test_env, policy, args.episodes, seed, goals)
    noop_random, random = run_episodes(test_env, None, args.episodes, seed, goals)
    if not np.allclose(noop, noop_random):
        raise RuntimeError("the random policy's episodes started elsewhere than the planner's")

    print(f"\nSyntheticPoke, {args.episodes} test episodes (goals {goals} cycled, seeds {seed}..."
          f"{seed + args.episodes - 1}), {args.trajectories} random trajectories, {time.perf_counter() - t0:.0f} s:\n")
    print("| method | CD x100 | ratio to No-op | removed of No-op cost [95% CI] |\n|---|---|---|---|")
    results = {}
    for name, costs in (("DeformNet (this loop)", deformnet), ("No-op", noop), ("Random", random)):
        r = cost_reduction(costs, noop, seed=args.seed)
        results[name] = {"cd": float(np.mean(costs)), "ratio": float(np.mean(costs) / np.mean(noop)), **r}
        interval = "—" if name == "No-op" else f"{r['mean']:+.2f} [{r['low']:+.2f}, {r['high']:+.2f}]"
        print(f"| {name} | {100 * np.mean(costs):.3f} | {results[name]['ratio']:.2f}x | {interval} |")
    return results


if __name__ == "__main__":
    main()

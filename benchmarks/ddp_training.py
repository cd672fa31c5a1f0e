"""Updates per second of the recipe's representation (NeRF) and dynamics (RSSM) steps on 1 and on N ranks.

Every setting is a fresh group of processes started here (``torch.multiprocessing.spawn``, gloo, the
environment ``torchrun`` would set) that runs the recipe's own models, losses and DDP wrapping
(:class:`deformnet_rl.distributed.DistributedContext`) on the same global batch: with N ranks each takes
1/N of it, so the N-rank figure is the same optimisation step as the 1-rank one. Each rank builds the task's
env and collects the same random trajectories (same seed) into its own replay buffer, then times
``--updates`` steps of each loss after ``--warmup`` untimed ones. Threads: the machine's cores split evenly
over the ranks (``torch.set_num_threads``), so every setting uses the whole CPU.

Prints updates per second per setting and the ratio against 1 rank measured in this run.

Usage::

    python benchmarks/ddp_training.py                          # SyntheticPoke, cpu preset sizes, 1 vs 2 ranks
    python benchmarks/ddp_training.py --ranks 1 2 --rep-batch 4 --dyn-batch 64 --updates 40
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import tempfile
import time
from pathlib import Path

import torch
import torch.multiprocessing as mp
from hydra import compose, initialize_config_module


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank: int, world: int, port: int, args: argparse.Namespace, result: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // world))
    from deformnet_recipes.deformnet.deformnet import Periodic, collect, nerf_frames
    from deformnet_recipes.deformnet.deformnet_utils import (
        make_env,
        make_losses,
        make_replay_buffer,
        make_representation,
        make_world_model,
        refresh_embeddings,
    )
    from deformnet_rl.distributed import DistributedContext

    ranks = DistributedContext.from_environment("cpu", timeout_s=600)
    with tempfile.TemporaryDirectory() as tmp:
        with initialize_config_module(config_module="deformnet_recipes.deformnet", version_base="1.3"):
            cfg = compose(config_name="config", overrides=[
                f"task={args.task}", f"preset={args.preset}", f"output_dir={tmp}",
                f"representation.batch_size={args.rep_batch}", f"dynamics.batch_size={args.dyn_batch}"])
        torch.manual_seed(0)
        env = make_env(cfg, goal_split="train", seed=cfg.seed)
        encoder, renderer = make_representation(cfg, env)
        world_model = make_world_model(cfg, encoder, env)
        nerf_loss, dynamics_loss = make_losses(cfg, encoder, renderer, world_model)
        sequences, frames = make_replay_buffer(cfg, Path(tmp), shares=world)
        progress = {"collected": 0, "next_traj_id": 0}
        collect(env, None, args.trajectories, cfg.env.max_steps, sequences, encoder.embedding_dim, progress,
                f"rank {rank}: collect", Periodic(lambda: None, 1e9))
        refresh_embeddings(sequences, encoder)
        env.close()
        torch.manual_seed(1 + rank)
        steps = {"representation": (ranks.wrap(nerf_loss), nerf_loss,
                                    lambda: nerf_frames(frames.sample(), cfg.representation.train_on_next)),
                 "dynamics": (ranks.wrap(dynamics_loss), dynamics_loss,
                              lambda: sequences.sample().reshape(-1, cfg.dynamics.sequence_length))}
        rates = {}
        for name, (step, module, batch) in steps.items():
            optim = torch.optim.Adam(module.parameters(), lr=1e-4)
            for i in range(args.warmup + args.updates):
                if i == args.warmup:
                    ranks.barrier()
                    t0 = time.perf_counter()
                losses = step(batch())
                optim.zero_grad()
                sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
                optim.step()
            ranks.barrier()
            rates[name] = args.updates / (time.perf_counter() - t0)
        ranks.check_in_sync(encoder, renderer, world_model)
        del steps, step  # DDP's reducers go before their process group
    if ranks.is_main:
        Path(result).write_text(json.dumps({"ranks": world, "threads_per_rank": torch.get_num_threads(), **rates}))
    ranks.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="synthetic_poke")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rep-batch", type=int, default=4, help="global representation batch (observations)")
    parser.add_argument("--dyn-batch", type=int, default=64, help="global dynamics batch (sequences)")
    parser.add_argument("--trajectories", type=int, default=8, help="random trajectories each rank stores")
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for world in args.ranks:
            result = f"{tmp}/ranks{world}.json"
            mp.spawn(_rank, args=(world, _free_port(), args, result), nprocs=world, join=True)
            rows.append(json.loads(Path(result).read_text()))
    base = rows[0]
    print(f"\n{args.task}, preset {args.preset}: global batch {args.rep_batch} observations (representation), "
          f"{args.dyn_batch} sequences (dynamics); {args.updates} timed updates after {args.warmup}; "
          f"{os.cpu_count()} cores")
    print("| ranks | threads per rank | representation updates/s | ratio | dynamics updates/s | ratio |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['ranks']} | {row['threads_per_rank']} | {row['representation']:.2f} | "
              f"{row['representation'] / base['representation']:.2f}x | {row['dynamics']:.2f} | "
              f"{row['dynamics'] / base['dynamics']:.2f}x |")


if __name__ == "__main__":
    main()

"""Random-trajectory collection with 1 and with N environment processes (``collect.workers``), same process.

Each setting collects the same number of random trajectories into a fresh replay buffer through the
recipe's own ``collect`` (TorchRL's ``Collector``; with ``workers > 1`` its multi-process backend, every
worker building its own scene). The time includes starting the workers and building their scenes, which a
long collection pays once. Prints seconds per trajectory and the speed-up against one process.

Usage::

    python benchmarks/collect_workers.py                       # Pinch, cpu preset, 4 trajectories, 1 vs 2
    python benchmarks/collect_workers.py --task synthetic_poke --trajectories 20 --workers 1 2
"""
from __future__ import annotations

import argparse
import functools
import tempfile
import time
from pathlib import Path

from hydra import compose, initialize_config_module

from deformnet_recipes.deformnet.deformnet import Periodic, collect
from deformnet_recipes.deformnet.deformnet_utils import make_env, make_replay_buffer, make_worker_env


def time_collection(task: str, preset: str, trajectories: int, workers: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        with initialize_config_module(config_module="deformnet_recipes.deformnet", version_base="1.3"):
            cfg = compose(config_name="config", overrides=[f"task={task}", f"preset={preset}", f"output_dir={tmp}",
                                                           f"collect.workers={workers}"])
        sequences, _ = make_replay_buffer(cfg, Path(tmp))
        progress = {"collected": 0, "next_traj_id": 0}
        t0 = time.perf_counter()
        env = make_env(cfg, goal_split="train", seed=cfg.seed) if workers == 1 else None
        parallel = None if workers == 1 else (workers, functools.partial(make_worker_env, cfg), None, cfg.seed)
        collect(env, None, trajectories, cfg.env.max_steps, sequences, 64, progress, f"{workers} worker(s)",
                Periodic(lambda: None, 1e9), parallel=parallel)
        seconds = time.perf_counter() - t0
        if env is not None:
            env.close()
        assert progress["collected"] == trajectories and len(sequences) == trajectories * cfg.env.max_steps
        return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="pinch")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--trajectories", type=int, default=4)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    times = {w: time_collection(args.task, args.preset, args.trajectories, w) for w in args.workers}
    base = times[args.workers[0]]
    print(f"\n## {args.task} ({args.preset}): {args.trajectories} random trajectories, including env builds\n")
    print("| workers | wall s | s / trajectory | speed-up |\n|---|---|---|---|")
    for w, t in times.items():
        print(f"| {w} | {t:.1f} | {t / args.trajectories:.2f} | {base / t:.2f}x |")


if __name__ == "__main__":
    main()

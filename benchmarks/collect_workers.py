"""Random-trajectory collection with 1 and with N environment processes (``collect.workers``), same process.

Each setting collects the same number of random trajectories into a fresh replay buffer through the
recipe's own ``collect`` (TorchRL's ``Collector``; with ``workers > 1`` its multi-process backend, every
worker building its own scene; ``--backends ray``: TorchRL's RayCollector on a local Ray instance, its
start included). The time includes starting the workers and building their scenes, which a long collection
pays once. Prints seconds per trajectory and the speed-up against the first setting (one process).

Usage::

    python benchmarks/collect_workers.py                       # Pinch, cpu preset, 4 trajectories, 1 vs 2
    python benchmarks/collect_workers.py --task synthetic_poke --trajectories 20 --workers 1 2
    python benchmarks/collect_workers.py --task synthetic_poke --backends local ray   # needs pip install '.[ray]'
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


def time_collection(task: str, preset: str, trajectories: int, workers: int, backend: str = "local") -> float:
    with tempfile.TemporaryDirectory() as tmp:
        with initialize_config_module(config_module="deformnet_recipes.deformnet", version_base="1.3"):
            cfg = compose(config_name="config", overrides=[f"task={task}", f"preset={preset}", f"output_dir={tmp}",
                                                           f"collect.workers={workers}", f"collect.backend={backend}"])
        sequences, _ = make_replay_buffer(cfg, Path(tmp))
        progress = {"collected": 0, "next_traj_id": 0}
        t0 = time.perf_counter()
        alone = workers == 1 and backend == "local"
        env = make_env(cfg, goal_split="train", seed=cfg.seed) if alone else None
        parallel = None if alone else (workers, functools.partial(make_worker_env, cfg), None, cfg.seed, cfg)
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
    parser.add_argument("--backends", nargs="+", default=["local"], choices=["local", "ray"],
                        help="collect.backend of the settings with more than one worker")
    args = parser.parse_args()
    settings = [(w, b) for w in args.workers for b in (["local"] if w == 1 else args.backends)]
    times = {s: time_collection(args.task, args.preset, args.trajectories, *s) for s in settings}
    base = times[settings[0]]
    print(f"\n## {args.task} ({args.preset}): {args.trajectories} random trajectories, including env builds\n")
    print("| workers | backend | wall s | s / trajectory | speed-up |\n|---|---|---|---|---|")
    for (w, b), t in times.items():
        print(f"| {w} | {b if w > 1 else 'this process'} | {t:.1f} | {t / args.trajectories:.2f} | {base / t:.2f}x |")


if __name__ == "__main__":
    main()

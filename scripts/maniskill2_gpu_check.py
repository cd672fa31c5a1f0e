"""Build ManiSkill2's Pinch-v0 and Write-v0 through our backend, step them, print timings and shapes.

Run inside ``.venv-maniskill2`` (``bash scripts/maniskill2_venv.sh``) on a machine with an NVIDIA GPU,
a Vulkan driver and, for the first run only, CUDA <= 12's nvcc (warp_maniskill compiles itself then):

    .venv-maniskill2/bin/python scripts/maniskill2_gpu_check.py --steps 10

It exits 2, printing what is missing, where the backend cannot run. Timings are wall-clock seconds on
whatever machine runs it; the first build includes compiling warp and ManiSkill2's SDF cache.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10, help="env steps per task (random actions)")
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--tasks", nargs="+", default=["Pinch", "Write"])
    args = parser.parse_args()

    from deformnet_envs.backends import maniskill2 as ms2
    from deformnet_envs.maniskill2_levels import generate_pinch_levels, generate_write_levels

    missing = ms2.missing_requirements()
    if missing:
        print("ManiSkill2 backend cannot run here:")
        for r in missing:
            print(f"  - {r.name}: {r.detail}")
        return 2

    root = Path(tempfile.mkdtemp(prefix="ms2_levels_"))
    makers = {"Pinch": generate_pinch_levels, "Write": generate_write_levels}
    rng = np.random.default_rng(0)
    for task in args.tasks:
        t0 = time.perf_counter()
        makers[task](root / task)
        t_levels = time.perf_counter() - t0
        t0 = time.perf_counter()
        env = ms2.ManiSkill2Env(task, root / task, num_views=args.views, resolution=args.resolution)
        t_build = time.perf_counter() - t0
        t0 = time.perf_counter()
        obs, info = env.reset(seed=0)
        t_reset = time.perf_counter() - t0
        print(f"{task}-v0: levels {t_levels:.2f} s, build {t_build:.2f} s, reset (with goal render) {t_reset:.2f} s")
        for key, value in obs.items():
            print(f"  {key:15s} {tuple(value.shape)} {value.dtype}")
        low, high = env.action_space.low, env.action_space.high
        times = []
        for _ in range(args.steps):
            action = rng.uniform(low, high).astype(np.float32) * 0.3
            t0 = time.perf_counter()
            obs, reward, terminated, truncated, info = env.step(action)
            times.append(time.perf_counter() - t0)
        steps = np.asarray(times)
        print(f"  step: mean {steps.mean() * 1e3:.1f} ms, median {np.median(steps) * 1e3:.1f} ms over {len(steps)}"
              f" steps, {obs['particles'].shape[0]} particles, {args.views} views of {args.resolution}^2")
        shown = {k: info[k] for k in ("success", "progress", "iou", "crashed") if k in info}
        print(f"  last reward {reward:.4f}, {shown}")
        finite = bool(np.isfinite(obs["particles"]).all() and np.isfinite(obs["depth"]).all())
        print(f"  finite particles and depth: {finite}")
        env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

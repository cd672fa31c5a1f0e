"""Time one env step (one primitive + the multi-view RGB-D render) per task and preset, by stage.

Stages: ``primitive`` (the tool motion through all its substeps), ``render`` (every camera, RGB + depth),
``metrics`` (CD, EMD on 1024 particles, SIoU, D2CD against the goal), ``step`` (the whole
``env.step``). Baseline, run in the same process on the same scene: ``bare`` = as many plain Genesis
substeps with no tool driving; ``primitive / bare`` is what driving the tools costs on top of the MPM.

Usage::

    .venv/bin/python benchmarks/envs.py                      # cpu preset, all tasks
    .venv/bin/python benchmarks/envs.py --presets cpu paper --tasks Pinch --repeats 2
    .venv/bin/python benchmarks/envs.py --device cuda             # gs.gpu (never run here: no GPU)

Numbers vary with the machine's load; the script prints the load average next to them.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import gymnasium as gym
import numpy as np

import deformnet_envs  # noqa: F401 - registers the envs

# A fixed, mid-range action per task, so runs compare.
ACTIONS = {
    "Pinch": [0.0, 0.0, -1.0, 0.3, -0.5],
    "Poke": [0.2, -0.1],
    "Write": [-0.5, 0.0, 0.5, 0.0],
    "Push": [-1.0, 0.0, -0.25, 0.0],
    "Pile": [0.875, 0.0, 0.0],
    "Transport": [-0.944, 0.0, 0.0, 0.0],
}


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - t0) * 1e3


def _bare_steps(scene, n: int, sync=None) -> None:
    for _ in range(n):
        scene.step(update_visualizer=False, refresh_visualizer=False)
    if sync is not None:  # on gs.gpu kernels may still be queued: wait for them by reading the state back
        sync()


def bench(task: str, preset: str, repeats: int, device: str = "cpu") -> dict[str, float]:
    t0 = time.perf_counter()
    env = gym.make(f"DeformNet/{task}-v0", preset=preset, device=device).unwrapped
    build_s = time.perf_counter() - t0
    first = env.task.split("train")[0]
    action = np.asarray(ACTIONS[task], dtype=np.float32)
    rows = {k: [] for k in ("primitive", "render", "metrics", "step", "bare")}
    substeps = 0
    for _ in range(repeats):
        env.reset(options={"goal": first})
        substeps, ms = _timed(env.task.execute, env.sim, action)
        rows["primitive"].append(ms)
        _, ms = _timed(env.sim.render)
        rows["render"].append(ms)
        _, ms = _timed(env._metrics, env.sim.particle_positions())
        rows["metrics"].append(ms)
        env.reset(options={"goal": first})
        _, ms = _timed(env.step, action)
        rows["step"].append(ms)
        env.reset(options={"goal": first})
        _, ms = _timed(_bare_steps, env.sim._scene, substeps // env.scene.substeps_per_control,
                       env.sim.particle_positions if device == "cuda" else None)
        rows["bare"].append(ms)
    out = {k: statistics.median(v) for k, v in rows.items()}
    out.update(
        particles=env.sim.num_particles, views=len(env.scene.cameras), res=env.scene.cameras[0].width,
        substeps=substeps, build_s=build_s,
    )
    env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["cpu"])
    parser.add_argument("--tasks", nargs="+", default=list(ACTIONS))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                        help="Genesis backend (gs.cpu or gs.gpu); one backend per process, so run the script "
                             "once per device and compare the two printouts")
    args = parser.parse_args()
    backend = "gs.gpu" if args.device == "cuda" else "gs.cpu"
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (Genesis {backend})")
    header = (
        f"{'task':9} {'preset':6} {'P':>5} {'views':>9} {'substeps':>8} {'primitive':>10} {'ms/sub':>7} "
        f"{'render':>8} {'metrics':>8} {'step':>8} {'bare':>8} {'prim/bare':>9}"
    )
    print(header)
    for preset in args.presets:
        for task in args.tasks:
            r = bench(task, preset, args.repeats, args.device)
            print(
                f"{task:9} {preset:6} {r['particles']:5d} {r['views']:>3}x{r['res']:<3}px {r['substeps']:8d} "
                f"{r['primitive']:8.0f}ms {r['primitive'] / max(r['substeps'], 1):7.1f} {r['render']:6.0f}ms "
                f"{r['metrics']:6.0f}ms {r['step']:6.0f}ms {r['bare']:6.0f}ms {r['primitive'] / r['bare']:9.2f}",
                flush=True,
            )
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()

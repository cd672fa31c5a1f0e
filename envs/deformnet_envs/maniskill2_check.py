"""Step the ManiSkill2 backend for real and measure it (run inside ``.venv-maniskill2``).

For each task it builds :class:`~deformnet_envs.backends.maniskill2.ManiSkill2Env` on generated levels,
resets, takes ``steps`` seeded random actions (uniform over the action space, scaled by ``action_scale``)
and reports:

* ``step_s``: wall-clock seconds of each ``env.step`` (MPM substeps, SAPIEN physics, rendering every view,
  the reward's metric, the observation dict);
* ``reset_s`` and ``build_s`` (the first build compiles warp's CPU kernels, later ones load the cache);
* the fused point cloud against the particles after the last step: every view's depth on the pixels where
  the particles are drawn (found by rendering the same scene with the particles hidden: a pixel is a
  particle pixel where its depth differs by more than 1 mm or was empty without them) is lifted with the
  observation's ``intrinsics`` / ``extrinsics`` by :func:`deformnet_rl.transforms.fuse_rgbd`, and each
  point's distance to the nearest particle centre is taken (mm: mean, median, 95th percentile, max). A
  perfectly calibrated camera puts a surface point about one particle radius (5 mm, the rendered
  sphere's) from its particle's centre, or less.
* the same distance for the goal twins (``goal_depth`` against ``goal_particles``), without a mask: the
  goal views are rendered with the robot in the frame, so they are cropped to the goal particles' box
  (5 mm margin) instead.

Command line (prints one JSON object)::

    .venv-maniskill2/bin/python -m deformnet_envs.maniskill2_check --tasks Pinch Write --steps 5
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from deformnet_envs import maniskill2_levels as levels
from deformnet_envs.backends.maniskill2 import ManiSkill2Env, _default_cameras, position_to_depth

__all__ = ["distance_mm", "fused_particle_points", "main", "measure", "particle_pixel_mask"]


def particle_pixel_mask(env: ManiSkill2Env, threshold: float = 1e-3) -> np.ndarray:
    """``(V, H, W)`` bool: the pixels where the particles are drawn in the current state's views.

    Renders the scene once more with the particles hidden (``set_rendered_point_count(0)``) and compares
    depth with what the last observation drew; the particle count is restored afterwards.
    """
    ms = env.maniskill2_env
    ms.update_render()
    ms.take_picture()
    with_p = np.stack([position_to_depth(ms.get_images()[u]["Position"])[..., 0] for u in env._uids])
    n = ms.mpm_model.struct.n_particles
    body = ms.pcd.visual_body
    body.set_rendered_point_count(0)
    try:
        ms.update_render()
        ms.take_picture()
        without = np.stack([position_to_depth(ms.get_images()[u]["Position"])[..., 0] for u in env._uids])
    finally:
        body.set_rendered_point_count(n)
        ms.update_render()
    return (with_p > 0) & ((without == 0) | (np.abs(with_p - without) > threshold))


def fused_particle_points(obs: dict, mask: np.ndarray | None = None, bounds=None) -> np.ndarray:
    """The observation's views fused to world points (``deformnet_rl.transforms.fuse_rgbd``), ``(M, 3)``."""
    from deformnet_rl.transforms import fuse_rgbd

    depth = obs["depth"].copy()
    if mask is not None:
        depth[~mask] = 0.0
    pts, _ = fuse_rgbd(obs["rgb"], depth, obs["intrinsics"], obs["extrinsics"], bounds=bounds)
    return pts.numpy().astype(np.float64)


def distance_mm(points: np.ndarray, particles: np.ndarray) -> dict[str, float]:
    """Each point's distance to the nearest particle centre, in millimetres (summary statistics)."""
    from scipy.spatial import cKDTree

    d = cKDTree(np.asarray(particles, np.float64)).query(points)[0] * 1e3
    return {"points": int(len(d)), "mean_mm": float(d.mean()), "median_mm": float(np.median(d)),
            "p95_mm": float(np.percentile(d, 95)), "max_mm": float(d.max())}


def measure(task: str, level_dir: str | Path, steps: int = 5, num_views: int = 4, resolution: int = 128,
            seed: int = 0, action_scale: float = 0.5) -> dict:
    """Build, reset and step one task; see the module docstring for what is reported."""
    t0 = time.perf_counter()
    env = ManiSkill2Env(task, level_dir, cameras=_default_cameras(task, num_views, resolution))
    build_s = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        obs, info = env.reset(seed=seed)
        reset_s = time.perf_counter() - t0
        rng = np.random.default_rng(seed)
        lo, hi = env.action_space.low, env.action_space.high
        step_s, rewards = [], []
        for _ in range(steps):
            a = (rng.uniform(lo, hi) * action_scale).astype(env.action_space.dtype)
            t0 = time.perf_counter()
            obs, reward, terminated, truncated, info = env.step(a)
            step_s.append(time.perf_counter() - t0)
            rewards.append(reward)
        mask = particle_pixel_mask(env)
        pts = fused_particle_points(obs, mask)
        margin = 0.005
        g = obs["goal_particles"]
        goal_pts = fused_particle_points({"rgb": obs["goal_rgb"], "depth": obs["goal_depth"],
                                          "intrinsics": obs["intrinsics"], "extrinsics": obs["extrinsics"]},
                                         bounds=(g.min(0) - margin, g.max(0) + margin))
        return {
            "task": task, "particles": int(obs["particles"].shape[0]), "views": num_views,
            "resolution": resolution, "level": info.get("level", None) or env.levels[0],
            "build_s": build_s, "reset_s": reset_s, "step_s": step_s,
            "step_s_mean": float(np.mean(step_s)), "rewards": rewards,
            "finite": bool(all(np.isfinite(v).all() for v in obs.values() if v.dtype.kind == "f")),
            "crashed": bool(info.get("crashed", False)),
            "fused_to_particles": distance_mm(pts, obs["particles"]),
            "goal_fused_to_goal_particles": distance_mm(goal_pts, g),
        }
    finally:
        env.close()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["Pinch", "Write"], choices=["Pinch", "Write"])
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--level-dir", default=None, help="folder with pinch/ and write/ level folders "
                                                          "(default: generated into a temporary folder)")
    args = parser.parse_args(argv)
    # warp and mani-skill2 print progress to stdout: keep stdout for the JSON.
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(sys.stderr):
        root = Path(args.level_dir) if args.level_dir else Path(tmp)
        out = []
        for task in args.tasks:
            folder = root / task.lower()
            if not args.level_dir:
                (levels.generate_pinch_levels if task == "Pinch" else levels.generate_write_levels)(folder)
            out.append(measure(task, folder, args.steps, args.views, args.resolution, args.seed))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

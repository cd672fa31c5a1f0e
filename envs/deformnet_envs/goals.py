"""Goal shapes made in the simulator by scripted primitive sequences, cached on disk under a version key.

A goal is the state the task's scripted actions reach from the initial state, so every goal is reachable
by construction. Each is stored as ``<cache>/<task>-<key>/<goal>.npz`` (``particles (P, 3)``,
``rgb (V, H, W, 3)``, ``depth (V, H, W, 1)``, ``script (K, d)``) where ``key`` hashes everything that
changes a goal: the task config (preset, speeds, scripts, version), the scene, the cameras and the
simulator version. The cache root is ``$DEFORMNET_ENVS_CACHE`` or ``~/.cache/deformnet_envs``.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["Goal", "cache_root", "goal_cache_key"]

GOAL_FORMAT = 1


@dataclass(frozen=True)
class Goal:
    """One target: its particles and its views under the default lighting."""

    name: str
    particles: np.ndarray  # (P, 3) float32, metres
    rgb: np.ndarray  # (V, H, W, 3) uint8
    depth: np.ndarray  # (V, H, W, 1) float32, metres
    script: np.ndarray  # (K, d) float32 normalised actions that reach it


def cache_root() -> Path:
    return Path(os.environ.get("DEFORMNET_ENVS_CACHE", Path.home() / ".cache" / "deformnet_envs"))


def goal_cache_key(task_config: dict, scene_spec, sim_version: str) -> str:
    payload = json.dumps(
        {"format": GOAL_FORMAT, "task": task_config, "scene": asdict(scene_spec), "sim": sim_version},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha1(payload.encode()).hexdigest()[:12]


def load_goal(path: Path, name: str) -> Goal:
    with np.load(path) as data:
        return Goal(name, data["particles"], data["rgb"], data["depth"], data["script"])


def save_goal(path: Path, goal: Goal) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write then rename: several processes may make the same goal at once; readers never see half a file.
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    os.close(fd)
    with open(tmp, "wb") as f:
        np.savez(f, particles=goal.particles, rgb=goal.rgb, depth=goal.depth, script=goal.script)
    os.replace(tmp, path)

"""Transport: a board relocates a heap of grains into a target region of the table.

Action (paper Sec. IV-B) ``{x0, y0, x1, y1}``, normalised to ``[-1, 1]^4``: the board sweeps from
``(0.09 a_0, 0.09 a_1)`` to ``(0.09 a_2, 0.09 a_3)`` m at a fixed height (bottom 1 mm above the table),
its face perpendicular to the motion. The grains start as a 5 x 5 x 1.5 cm heap of MPM sand at
``(-0.045, 0)``. One primitive: the board is placed 5 mm above the grains under the start,
lowered at 0.25 m/s, swept at 0.6 m/s, raised and parked, and the grains are let settle (at most 0.1 s).

Goal: a disc-shaped region of the table (a vertical cylinder, given as a signed distance function).
Cost: D2CD from the grains to the region (mean distance of a grain to the region, 0 inside), metres.
Each goal also comes with a scripted sweep sequence that puts the grains in its region: its particles
and views are the observation's goal twins.
"""
from __future__ import annotations

import numpy as np
import torch

from deformnet_envs.backends.base import SceneSpec, SimBackend
from deformnet_envs.tasks.base import DeformableTask
from deformnet_envs.tasks.grains import (
    GRAIN_MOTION,
    grain_scene,
    sand,
    sweep_board,
    yaw_towards,
)

__all__ = ["DiscRegion", "TransportTask"]

_HEAP = (0.05, 0.05, 0.015)
_HEAP_XY = (-0.045, 0.0)
_REACH = 0.09


class DiscRegion:
    """Signed distance (metres, negative inside) to the vertical cylinder over a disc on the table."""

    def __init__(self, center_xy, radius: float):
        self.center_xy = (float(center_xy[0]), float(center_xy[1]))
        self.radius = float(radius)

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        c = torch.as_tensor(self.center_xy, dtype=points.dtype, device=points.device)
        return torch.linalg.vector_norm(points[..., :2] - c, dim=-1) - self.radius

    def __repr__(self) -> str:
        return f"DiscRegion(center_xy={self.center_xy}, radius={self.radius})"


# name -> (disc centre, radius), metres. The swept grains gather in a crescent whose centroid is about
# 4 cm ahead of the board's centre, with a trail behind (measured); the scripts aim it at each region.
REGIONS = {
    "center": ((0.01, 0.0), 0.045),
    "right": ((0.045, 0.0), 0.045),
    "up": ((-0.045, 0.05), 0.045),
    "down": ((-0.045, -0.05), 0.045),
    "up_right": ((0.03, 0.035), 0.045),
    "down_right": ((0.03, -0.035), 0.045),
}


class TransportTask(DeformableTask):
    """Sweep a heap of grains into a target region; cost = D2CD to the region (metres)."""

    name = "transport"
    action_names = ("x0", "y0", "x1", "y1")
    metric = "d2cd"
    success_threshold = 0.005
    max_steps = 4
    test_goals = ("up_right", "down")
    camera_elevation_deg = 60.0
    camera_radius = 0.5  # the regions reach 9.5 cm from the centre: keep them whole in every view
    default_motion = GRAIN_MOTION

    def scene_spec(self, cameras) -> SceneSpec:
        return grain_scene(self.preset, sand(_HEAP, _HEAP_XY), cameras)

    def goal_region(self, name: str) -> DiscRegion:
        if name not in REGIONS:
            raise ValueError(f"goal: expected one of {sorted(REGIONS)}, got {name!r}")
        center, radius = REGIONS[name]
        return DiscRegion(center, radius)

    def config(self) -> dict:
        return {**super().config(), "regions": REGIONS}

    def to_physical(self, action: np.ndarray) -> dict[str, float]:
        a = _REACH * np.asarray(action, dtype=np.float64)
        return {"x0": a[0], "y0": a[1], "x1": a[2], "y1": a[3]}

    def execute(self, sim: SimBackend, action: np.ndarray) -> int:
        p = self.to_physical(action)
        start, end = (p["x0"], p["y0"]), (p["x1"], p["y1"])
        return sweep_board(sim, start, end, yaw_towards(start, end), self.motion)

    def goal_scripts(self) -> dict[str, list[list[float]]]:
        s = 1.0 / _REACH  # metres -> normalised
        return {
            "center": [[-0.085 * s, 0.0, -0.034 * s, 0.0]],
            "right": [[-0.085 * s, 0.0, 0.008 * s, 0.0]],
            "up": [[-0.045 * s, -0.05 * s, -0.045 * s, 0.006 * s]],
            "down": [[-0.045 * s, 0.05 * s, -0.045 * s, -0.006 * s]],
            "up_right": [[-0.085 * s, -0.0215 * s, -0.003 * s, 0.0185 * s]],
            "down_right": [[-0.085 * s, 0.0215 * s, -0.003 * s, -0.0185 * s]],
        }

"""Pile: a board pushes grains spread on the table into piles of target shapes.

Action (paper Sec. IV-B) ``{x0, y0, delta_d}``, normalised to ``[-1, 1]^3``: the board starts centred at
``(0.08 a_0, 0.08 a_1)`` m, facing the table centre, and moves ``delta_d = 0.03 (a_2 + 1)`` m (0 to 6 cm)
towards it at a fixed height (bottom 1 mm above the table). At the centre itself the board faces +x.
The grains start as an 8 x 8 x 1.2 cm layer of MPM sand centred on the table. One primitive: the board is
placed 5 mm above the grains under it, lowered at 0.25 m/s, swept at 0.6 m/s, raised and parked, and
the grains are let settle (at most 0.1 s, until slower than 5 cm/s).

Cost: Chamfer distance to the goal's particles, metres.
"""
from __future__ import annotations

import math

import numpy as np

from deformnet_envs.backends.base import SceneSpec, SimBackend
from deformnet_envs.tasks.base import DeformableTask, quarter_turned_points
from deformnet_envs.tasks.grains import (
    GRAIN_MOTION,
    along,
    grain_scene,
    sand,
    sweep_board,
    yaw_towards,
)

__all__ = ["PileTask"]

_LAYER = (0.08, 0.08, 0.012)
_REACH = 0.08


class PileTask(DeformableTask):
    """Pile grains into target shapes; cost = Chamfer distance to the goal's particles (metres)."""

    name = "pile"
    action_names = ("x0", "y0", "delta_d")
    metric = "chamfer_distance"
    success_threshold = 0.002
    max_steps = 6
    test_goals = ("diagonal", "three_sides")
    camera_elevation_deg = 60.0
    camera_radius = 0.4
    default_motion = GRAIN_MOTION

    def scene_spec(self, cameras) -> SceneSpec:
        return grain_scene(self.preset, sand(_LAYER), cameras)

    def to_physical(self, action: np.ndarray) -> dict[str, float]:
        a = np.asarray(action, dtype=np.float64)
        return {"x0": _REACH * a[0], "y0": _REACH * a[1], "delta_d": 0.03 * (a[2] + 1.0)}

    def execute(self, sim: SimBackend, action: np.ndarray) -> int:
        p = self.to_physical(action)
        start = (p["x0"], p["y0"])
        yaw = yaw_towards(start, (0.0, 0.0))
        end = np.asarray(start) + p["delta_d"] * along(yaw)
        return sweep_board(sim, start, tuple(end), yaw, self.motion)

    def rotated_action(self, action: np.ndarray, quarter_turns: int) -> np.ndarray:
        # The layer, the domain and the workspace are centred on the z axis and the board faces the centre from
        # wherever it starts, so a quarter turn maps its start (x, y) -> (-y, x) and keeps the sweep's length.
        # (A start exactly at the centre faces +x whatever the turn; random and planned actions never hit it.)
        return quarter_turned_points(action, ((0, 1),), quarter_turns).astype(np.asarray(action).dtype)

    def goal_scripts(self) -> dict[str, list[list[float]]]:
        # Start 7 cm out; from two or more sides move 4 cm in (the faces stop 2 cm from the centre), from
        # one side 6 cm. Deeper converging pushes leave no room for the grains: they spill round the board.
        r, d = 0.875, 1.0 / 3.0
        c = r / math.sqrt(2.0)
        return {
            "from_both_y": [[0.0, r, d], [0.0, -r, d]],
            "from_both_x": [[r, 0.0, d], [-r, 0.0, d]],
            "four_sides": [[r, 0.0, d], [-r, 0.0, d], [0.0, r, d], [0.0, -r, d]],
            "one_side": [[-r, 0.0, 1.0]],
            "diagonal": [[-c, -c, d], [c, c, d]],
            "three_sides": [[0.0, r, d], [-r * math.cos(math.pi / 6), -r / 2, d], [r * math.cos(math.pi / 6), -r / 2, d]],
        }

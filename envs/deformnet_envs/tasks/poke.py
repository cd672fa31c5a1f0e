"""Poke: a stick pokes a plasticine block at a fixed height, leaving dents.

Action (paper Sec. IV-B) ``{x0, y0}``, normalised to ``[-1, 1]^2``: the stick's axis at
``(0.025 a_0, 0.025 a_1)`` m over the 7 x 7 x 3 cm block. One primitive: the 2 x 2 cm stick is placed
5 mm above the material under it, descends at 1 m/s until its tip is at the fixed poke height
(1.2 cm above the table, i.e. a 1.8 cm deep dent in the untouched block), backs off 1 cm and is parked.
"""
from __future__ import annotations

import numpy as np

from deformnet_envs.backends.base import MaterialSpec, SceneSpec, SimBackend, ToolSpec
from deformnet_envs.tasks.base import DeformableTask, top_under_footprint

__all__ = ["PokeTask"]

_BLOCK = (0.07, 0.07, 0.03)
_STICK = (0.02, 0.02, 0.08)
POKE_HEIGHT = 0.012  # stick tip height at the bottom of a poke, metres
_CLEARANCE = 0.005
_RELEASE = 0.01


class PokeTask(DeformableTask):
    """Poke dents into a plasticine block; cost = Chamfer distance to the goal's particles (metres)."""

    name = "poke"
    action_names = ("x0", "y0")
    camera_elevation_deg = 60.0
    metric = "chamfer_distance"
    success_threshold = 0.002
    max_steps = 6
    test_goals = ("diagonal_pair", "line_y")

    def scene_spec(self, cameras) -> SceneSpec:
        return SceneSpec(
            material=MaterialSpec(size=_BLOCK, color=(0.45, 0.7, 0.4, 1.0)),
            tools=(ToolSpec("stick", _STICK, color=(0.3, 0.35, 0.75, 1.0)),),
            cameras=tuple(cameras),
            domain_lower=(-0.1, -0.1, 0.0),
            domain_upper=(0.1, 0.1, 0.1),
            cell_size=self.preset.cell_size,
            particle_size=self.preset.particle_size,
            substep_dt=self.preset.substep_dt,
        )

    def to_physical(self, action: np.ndarray) -> dict[str, float]:
        a = np.asarray(action, dtype=np.float64)
        return {"x0": 0.025 * a[0], "y0": 0.025 * a[1]}

    def execute(self, sim: SimBackend, action: np.ndarray) -> int:
        p = self.to_physical(action)
        xy = (p["x0"], p["y0"])
        top = top_under_footprint(sim.particle_positions(), xy, (_STICK[0] / 2, _STICK[1] / 2), margin=0.002)
        start = max(top, POKE_HEIGHT) + _CLEARANCE
        sim.set_tool_pose("stick", (xy[0], xy[1], start + _STICK[2] / 2), 0.0)
        substeps = sim.move_tools({"stick": (0.0, 0.0, POKE_HEIGHT - start)}, self.motion.work)
        substeps += sim.move_tools({"stick": (0.0, 0.0, _RELEASE)}, self.motion.release)
        sim.park_tools()
        return substeps

    def goal_scripts(self) -> dict[str, list[list[float]]]:
        return {
            "center": [[0.0, 0.0]],
            "pair_x": [[-0.7, 0.0], [0.7, 0.0]],
            "triangle": [[0.0, 0.7], [-0.7, -0.5], [0.7, -0.5]],
            "corners": [[-0.7, -0.7], [0.7, -0.7], [0.7, 0.7], [-0.7, 0.7]],
            "diagonal_pair": [[-0.6, -0.6], [0.6, 0.6]],
            "line_y": [[0.0, -0.8], [0.0, 0.0], [0.0, 0.8]],
        }

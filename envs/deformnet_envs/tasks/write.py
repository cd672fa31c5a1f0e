"""Write: a stick draws strokes at a fixed depth in a clay slab to write characters.

Action (paper Sec. IV-B) ``{x0, y0, x1, y1}``, normalised to ``[-1, 1]^4``: a stroke from
``(0.035 a_0, 0.035 a_1)`` to ``(0.035 a_2, 0.035 a_3)`` m over the 9 x 9 x 2 cm slab. One primitive:
the 2 x 2 cm stick is placed 5 mm above the clay at the start, descends at 1 m/s to the fixed writing
depth (tip 1.2 cm above the table, 8 mm into the untouched slab), moves to the end point at 1 m/s,
rises back above the clay and is parked.

Cost: ``1 - SIoU`` (paper: "the particle distances vary due to different writing orders for the same
character. Thus, we just employ SIoU"), on a 40^3 grid of 3 mm cubic cells over
``x, y in [-0.06, 0.06]``, ``z in [-0.005, 0.115]`` m: about PlasticineLab's cell relative to the domain
(64 cells across it; 0.2 m / 64 = 3.1 mm). The earlier 20^3 grid (6 mm) ranked the untouched slab *above*
the goal itself for three of the six goals (``V``, a test goal: SIoU 0.298 against the goal's own 0.279;
``I``, ``L``), so 1 - SIoU rewarded not writing; at 40^3 every goal scores itself above the start
(``V`` 0.131 against 0.112, ``plus`` 0.234 against 0.177). PlasticineLab's SIoU of a set with itself is below 1
wherever cell counts differ (about 0.13-0.23 here), and the untouched slab already scores most of that
against every goal (an absolute ``>= 0.9 * SIoU(goal, goal)`` was met by the start state on every test
episode), so success is 90% of the way from the start's SIoU ``s0`` to the goal's own:
``SIoU(particles, goal) >= s0 + 0.9 * (SIoU(goal, goal) - s0)``.
"""
from __future__ import annotations

import numpy as np

from deformnet_envs.backends.base import MaterialSpec, SceneSpec, SimBackend, ToolSpec
from deformnet_envs.tasks.base import DeformableTask, top_under_footprint

__all__ = ["WriteTask"]

_SLAB = (0.09, 0.09, 0.02)
_STICK = (0.02, 0.02, 0.08)
WRITE_HEIGHT = 0.012  # stick tip height while writing, metres
_CLEARANCE = 0.005


class WriteTask(DeformableTask):
    """Write characters into a clay slab; cost = 1 - SIoU with the goal's particles."""

    name = "write"
    action_names = ("x0", "y0", "x1", "y1")
    camera_elevation_deg = 60.0
    metric = "soft_iou"
    success_threshold = 0.9  # share of the way from the start's SIoU to the goal's self-SIoU
    max_steps = 4
    test_goals = ("V", "plus")

    def scene_spec(self, cameras) -> SceneSpec:
        return SceneSpec(
            material=MaterialSpec(size=_SLAB, color=(0.8, 0.75, 0.6, 1.0), youngs_modulus=5.0e4),
            tools=(ToolSpec("stick", _STICK, color=(0.3, 0.35, 0.75, 1.0), friction=0.3),),
            cameras=tuple(cameras),
            domain_lower=(-0.1, -0.1, 0.0),
            domain_upper=(0.1, 0.1, 0.1),
            cell_size=self.preset.cell_size,
            particle_size=self.preset.particle_size,
            substep_dt=self.preset.substep_dt,
        )

    def soft_iou_grid(self, spec):
        return ((-0.06, -0.06, -0.005), (0.06, 0.06, 0.115)), 40

    def to_physical(self, action: np.ndarray) -> dict[str, float]:
        a = 0.035 * np.asarray(action, dtype=np.float64)
        return {"x0": a[0], "y0": a[1], "x1": a[2], "y1": a[3]}

    def execute(self, sim: SimBackend, action: np.ndarray) -> int:
        p = self.to_physical(action)
        half = (_STICK[0] / 2, _STICK[1] / 2)
        top = top_under_footprint(sim.particle_positions(), (p["x0"], p["y0"]), half, margin=0.002)
        start = max(top, WRITE_HEIGHT) + _CLEARANCE
        sim.set_tool_pose("stick", (p["x0"], p["y0"], start + _STICK[2] / 2), 0.0)
        substeps = sim.move_tools({"stick": (0.0, 0.0, WRITE_HEIGHT - start)}, self.motion.approach)
        stroke = (p["x1"] - p["x0"], p["y1"] - p["y0"], 0.0)
        substeps += sim.move_tools({"stick": stroke}, self.motion.work)
        top = top_under_footprint(sim.particle_positions(), (p["x1"], p["y1"]), half, margin=0.002)
        substeps += sim.move_tools({"stick": (0.0, 0.0, max(top, WRITE_HEIGHT) + _CLEARANCE - WRITE_HEIGHT)},
                                   self.motion.release)
        sim.park_tools()
        return substeps

    def goal_scripts(self) -> dict[str, list[list[float]]]:
        return {
            "I": [[0.0, -0.7, 0.0, 0.7]],
            "L": [[-0.5, 0.7, -0.5, -0.7], [-0.5, -0.7, 0.6, -0.7]],
            "T": [[-0.7, 0.7, 0.7, 0.7], [0.0, 0.7, 0.0, -0.7]],
            "X": [[-0.6, -0.7, 0.6, 0.7], [-0.6, 0.7, 0.6, -0.7]],
            "V": [[-0.6, 0.7, 0.0, -0.7], [0.0, -0.7, 0.6, 0.7]],
            "plus": [[-0.7, 0.0, 0.7, 0.0], [0.0, -0.7, 0.0, 0.7]],
        }

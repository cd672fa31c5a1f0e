"""Push: a stick pushes a towel lying on the table into target shapes.

Action (paper Sec. IV-B) ``{x0, y0, x1, y1}``, normalised to ``[-1, 1]^4``: a straight push from
``(0.08 a_0, 0.08 a_1)`` to ``(0.08 a_2, 0.08 a_3)`` m over the 12 x 12 cm towel (it spans
``[-0.06, 0.06]^2``), so a push can start beside the towel and drive into its edge. One primitive: the
2 x 2 cm stick is placed 5 mm above whatever lies under the start, lowered to its working height (bottom
0.5 mm above the table), moved to the end at 1 m/s, raised clear of the cloth and parked.

The towel is PBD cloth (see :mod:`deformnet_envs.backends.genesis`): it slides where the stick drives it
and wrinkles and folds where the rest of it holds on to the table. Cost: Chamfer distance to the goal's
particles (the cloth vertices), metres.
"""
from __future__ import annotations

import numpy as np

from deformnet_envs.backends.base import ClothSpec, SceneSpec, SimBackend, ToolSpec
from deformnet_envs.tasks.base import DeformableTask, quarter_turned_points, top_under_footprint

__all__ = ["PushTask"]

TOWEL = 0.12
_STICK = (0.02, 0.02, 0.06)
_REACH = 0.08  # metres per unit of normalised action
WORK_HEIGHT = 0.0005  # stick bottom while pushing, metres
_CLEARANCE = 0.005
# PBD cloth needs the stick to move at most ~1 mm per substep: at 2 mm the cloth slips under it.
_SUBSTEP_DT = 1.0e-3


class PushTask(DeformableTask):
    """Push a 12 cm towel into target shapes; cost = Chamfer distance to the goal's particles (metres)."""

    name = "push"
    action_names = ("x0", "y0", "x1", "y1")
    metric = "chamfer_distance"
    success_threshold = 0.002
    max_steps = 4
    test_goals = ("diagonal_corners", "squeeze_x")
    camera_elevation_deg = 60.0
    camera_radius = 0.45

    def scene_spec(self, cameras) -> SceneSpec:
        return SceneSpec(
            material=ClothSpec(size=TOWEL, resolution=self.preset.cloth_resolution, color=(0.8, 0.3, 0.3, 1.0)),
            tools=(ToolSpec("stick", _STICK, color=(0.3, 0.35, 0.75, 1.0)),),
            cameras=tuple(cameras),
            domain_lower=(-0.15, -0.15, 0.0),
            domain_upper=(0.15, 0.15, 0.08),
            cell_size=self.preset.cell_size,
            particle_size=self.preset.particle_size,
            substep_dt=_SUBSTEP_DT,
        )

    def soft_iou_grid(self, spec):
        # The towel is a few millimetres thick even when folded: thin cells in z, 7.5 mm in x and y.
        return ((-0.12, -0.12, -0.002), (0.12, 0.12, 0.03)), 32

    def to_physical(self, action: np.ndarray) -> dict[str, float]:
        a = _REACH * np.asarray(action, dtype=np.float64)
        return {"x0": a[0], "y0": a[1], "x1": a[2], "y1": a[3]}

    def execute(self, sim: SimBackend, action: np.ndarray) -> int:
        p = self.to_physical(action)
        half = (_STICK[0] / 2, _STICK[1] / 2)
        top = top_under_footprint(sim.particle_positions(), (p["x0"], p["y0"]), half, margin=0.004)
        start = top + _CLEARANCE
        sim.set_tool_pose("stick", (p["x0"], p["y0"], start + _STICK[2] / 2), 0.0)
        substeps = sim.move_tools({"stick": (0.0, 0.0, WORK_HEIGHT - start)}, self.motion.approach)
        substeps += sim.move_tools({"stick": (p["x1"] - p["x0"], p["y1"] - p["y0"], 0.0)}, self.motion.work)
        top = top_under_footprint(sim.particle_positions(), (p["x1"], p["y1"]), half, margin=0.004)
        substeps += sim.move_tools({"stick": (0.0, 0.0, top + _CLEARANCE - WORK_HEIGHT)}, self.motion.release)
        sim.park_tools()
        return substeps

    def rotated_action(self, action: np.ndarray, quarter_turns: int) -> np.ndarray:
        # The towel, the stick's square footprint, the domain and the workspace are centred on the z axis, so a
        # quarter turn maps both ends of the push, (x, y) -> (-y, x); the stick never yaws. On the simulator the
        # turned push gives the turned result to within what the cloth's own sensitivity allows (measured over
        # 8 random pushes: 3.8 mm CD on average with a 2.5 mm floor, against 1.7 mm for the same push moved by
        # 0.01 and 7.6 mm for the unturned result).
        return quarter_turned_points(action, ((0, 1), (2, 3)), quarter_turns).astype(np.asarray(action).dtype)

    def goal_scripts(self) -> dict[str, list[list[float]]]:
        return {
            "shift_x": [[-1.0, 0.0, -0.3, 0.0]],
            "fold_corner": [[-0.95, -0.95, -0.3, -0.3]],
            "bunch_y": [[0.0, -1.0, 0.0, -0.35], [0.0, 1.0, 0.0, 0.35]],
            "two_sides": [[-1.0, 0.35, -0.4, 0.35], [1.0, -0.35, 0.4, -0.35]],
            "diagonal_corners": [[-0.95, -0.95, -0.35, -0.35], [0.95, 0.95, 0.35, 0.35]],
            "squeeze_x": [[-1.0, 0.0, -0.4, 0.0], [1.0, 0.0, 0.4, 0.0]],
        }

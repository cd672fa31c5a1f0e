"""Pinch: a two-finger gripper squeezes a plasticine cube into target shapes.

Action (paper Sec. IV-B) ``{x, y, z, r_z, d_g}``, normalised to ``[-1, 1]^5``:

=====  =============================================  ===============================
entry  meaning                                        physical range
=====  =============================================  ===============================
x, y   gripper centre (between the fingers)           ``a * 0.025`` m around the cube
z      fingertip height above the table               ``[0.005, 0.035]`` m (affine)
r_z    gripper yaw about z (closing direction angle)  ``a * pi / 2`` rad
d_g    minimal gap between the fingers                ``[0.008, 0.040]`` m (affine)
=====  =============================================  ===============================

One primitive: the open fingers are placed just outside the material in their closing slab (so they
never start inside it), close at 1 m/s until the gap is ``d_g``, open by 1 cm and are parked.
"""
from __future__ import annotations

import math

import numpy as np

from deformnet_envs.backends.base import MaterialSpec, SceneSpec, SimBackend, ToolSpec
from deformnet_envs.tasks.base import DeformableTask, frame_xy, quarter_turned_points

__all__ = ["PinchTask"]

_CUBE = 0.05
_FINGER = (0.02, 0.03, 0.08)  # thickness (closing axis), width, height: 4 x 6 x 16 cells of 5 mm
_MARGIN = 0.004  # clearance between a placed finger and the nearest particle, metres
_RELEASE = 0.01  # how far each finger backs off after the squeeze, metres


def _affine(a: float, lo: float, hi: float) -> float:
    return lo + (a + 1.0) * 0.5 * (hi - lo)


class PinchTask(DeformableTask):
    """Pinch a 5 cm plasticine cube; cost = Chamfer distance to the goal's particles (metres)."""

    name = "pinch"
    action_names = ("x", "y", "z", "r_z", "d_g")
    metric = "chamfer_distance"
    success_threshold = 0.003
    max_steps = 5
    test_goals = ("diagonal", "crossed_diagonals")

    def scene_spec(self, cameras) -> SceneSpec:
        return SceneSpec(
            material=MaterialSpec(size=(_CUBE, _CUBE, _CUBE), color=(0.85, 0.5, 0.3, 1.0)),
            tools=(
                ToolSpec("finger_a", _FINGER, color=(0.3, 0.35, 0.75, 1.0)),
                ToolSpec("finger_b", _FINGER, color=(0.3, 0.35, 0.75, 1.0)),
            ),
            cameras=tuple(cameras),
            domain_lower=(-0.1, -0.1, 0.0),
            domain_upper=(0.1, 0.1, 0.12),
            cell_size=self.preset.cell_size,
            particle_size=self.preset.particle_size,
            substep_dt=self.preset.substep_dt,
        )

    def to_physical(self, action: np.ndarray) -> dict[str, float]:
        a = np.asarray(action, dtype=np.float64)
        return {
            "x": 0.025 * a[0],
            "y": 0.025 * a[1],
            "z": _affine(a[2], 0.005, 0.035),
            "r_z": 0.5 * math.pi * a[3],
            "d_g": _affine(a[4], 0.008, 0.040),
        }

    def execute(self, sim: SimBackend, action: np.ndarray) -> int:
        p = self.to_physical(action)
        center = np.array([p["x"], p["y"], 0.0])
        ex, ey = frame_xy(p["r_z"])
        particles = sim.particle_positions().astype(np.float64)
        rel = particles - center
        lx, ly = rel @ ex, rel @ ey
        in_slab = (np.abs(ly) <= _FINGER[1] / 2 + _MARGIN) & (particles[:, 2] >= p["z"] - _MARGIN)
        half_gap = p["d_g"] / 2
        displacements, substeps = {}, 0
        for name, side in (("finger_a", -1.0), ("finger_b", 1.0)):
            ahead = side * lx[in_slab]
            ahead = ahead[ahead > 0]
            # Inner face just outside the outermost particle this finger would sweep, never inside it.
            start = max(half_gap, float(ahead.max()) + _MARGIN if ahead.size else half_gap)
            centre = center + side * (start + _FINGER[0] / 2) * ex
            centre[2] = p["z"] + _FINGER[2] / 2
            sim.set_tool_pose(name, centre, p["r_z"])
            displacements[name] = -side * (start - half_gap) * ex
        substeps += sim.move_tools(displacements, self.motion.work)
        substeps += sim.move_tools(
            {"finger_a": -_RELEASE * ex, "finger_b": _RELEASE * ex}, self.motion.release
        )
        sim.park_tools()
        return substeps

    def rotated_action(self, action: np.ndarray, quarter_turns: int) -> np.ndarray:
        # The cube, the domain and the workspace are centred on the z axis and the two fingers are equal,
        # so a quarter turn maps the gripper centre (x, y) -> (-y, x) and its yaw to yaw + 90 degrees,
        # which is r_z + 1 wrapped into [-1, 1] (a yaw and the yaw + 180 degrees are the same grip).
        a = quarter_turned_points(action, ((0, 1),), quarter_turns)
        for _ in range(int(quarter_turns) % 4):
            a[..., 3] = np.where(a[..., 3] + 1.0 <= 1.0, a[..., 3] + 1.0, a[..., 3] - 1.0)
        return a.astype(np.asarray(action).dtype)

    def goal_scripts(self) -> dict[str, list[list[float]]]:
        # x, y, z, r_z, d_g normalised; z = -1 is a 5 mm fingertip height, d_g = -1 an 8 mm gap.
        return {
            "slab_x": [[0.0, 0.0, -1.0, 0.0, -0.5]],
            "column": [[0.0, 0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.0, 0.0]],
            "top_ridge": [[0.0, 0.0, 0.2, 0.0, -1.0]],
            "side_notch": [[0.6, 0.0, -1.0, 1.0, -0.6]],
            "diagonal": [[0.0, 0.0, -1.0, 0.5, -0.5]],
            "crossed_diagonals": [[0.0, 0.0, -1.0, 0.5, 0.0], [0.0, 0.0, -1.0, -0.5, 0.0]],
        }

"""What Pile and Transport share: MPM sand on the table and a board swept at a fixed height."""
from __future__ import annotations

import math

import numpy as np

from deformnet_envs.backends.base import MaterialSpec, SceneSpec, SimBackend, ToolSpec
from deformnet_envs.tasks.base import Preset, ToolMotion, frame_xy, top_under_footprint

__all__ = ["BOARD", "BOARD_HEIGHT", "FLOOR_FRICTION", "GRAIN_MOTION", "grain_scene", "sand", "sweep_board"]

# Thickness (along the push), width, height: 4 x 16 x 8 cells of 5 mm (thinner tools leak grains).
BOARD = (0.02, 0.08, 0.04)
BOARD_HEIGHT = -0.002  # board bottom while it sweeps, metres: 2 mm into the table (see sweep_board)
_CLEARANCE = 0.005
# Table-grain friction. At 0.3 pushed sand slides on for 10+ cm after the board stops, at 1.0 the layer
# still slides as a whole and flows for 0.1 s; at 2.0 the board bulldozes a mound in front of it and the
# grains stop within a few control steps (measured). The board must then reach into the table
# (BOARD_HEIGHT < 0), or the grid nodes on the table hold the bottom centimetre in place under it.
FLOOR_FRICTION = 2.0
# Lowered at 1 m/s onto grains, the board splashes them across the table (measured: a third of a layer
# ended beyond 6 cm); at 0.25 m/s and a 0.6 m/s sweep the grains stay in front of it.
GRAIN_MOTION = ToolMotion(approach=0.25, work=0.6, release=1.0)
# After the board is parked the grains still flow at up to ~0.6 m/s; the step waits (at most this long)
# until they are slower than SETTLE_SPEED, so an observation shows grains (nearly) at rest.
SETTLE_TIME = 0.1
SETTLE_SPEED = 0.05


def sand(size, center_xy=(0.0, 0.0)) -> MaterialSpec:
    """A box of dry sand: Drucker-Prager MPM, 1500 kg/m^3, 40 degree friction angle.

    E = 5e4 Pa keeps the explicit step stable at the presets' 5e-4 s substep on 5 mm cells.
    """
    return MaterialSpec(
        size=tuple(size), center_xy=tuple(center_xy), kind="sand", youngs_modulus=5.0e4, poisson_ratio=0.3,
        density=1500.0, friction_angle=40.0, color=(0.82, 0.68, 0.42, 1.0),
    )


def grain_scene(preset: Preset, material: MaterialSpec, cameras) -> SceneSpec:
    """The grain tasks' scene: ``material`` on a 20 x 20 cm table (6 cm of headroom) and the board."""
    return SceneSpec(
        material=material,
        tools=(ToolSpec("board", BOARD, color=(0.35, 0.3, 0.6, 1.0), friction=0.5),),
        cameras=tuple(cameras),
        domain_lower=(-0.1, -0.1, 0.0),
        domain_upper=(0.1, 0.1, 0.06),
        cell_size=preset.cell_size,
        particle_size=preset.particle_size,
        substep_dt=preset.substep_dt,
        floor_friction=FLOOR_FRICTION,
    )


def sweep_board(sim: SimBackend, start_xy, end_xy, yaw: float, motion: ToolMotion) -> int:
    """Lower the board at ``start_xy`` (yawed, its face normal along ``yaw``), sweep it to ``end_xy`` with
    its bottom at :data:`BOARD_HEIGHT`, raise it clear of the grains and park it. Returns substeps."""
    half = (BOARD[0] / 2, BOARD[1] / 2)
    top = top_under_footprint(sim.particle_positions(), start_xy, half, yaw, margin=0.002)
    start = max(top, BOARD_HEIGHT) + _CLEARANCE
    sim.set_tool_pose("board", (start_xy[0], start_xy[1], start + BOARD[2] / 2), yaw)
    substeps = sim.move_tools({"board": (0.0, 0.0, BOARD_HEIGHT - start)}, motion.approach)
    d = (end_xy[0] - start_xy[0], end_xy[1] - start_xy[1], 0.0)
    substeps += sim.move_tools({"board": d}, motion.work)
    top = top_under_footprint(sim.particle_positions(), end_xy, half, yaw, margin=0.002)
    substeps += sim.move_tools({"board": (0.0, 0.0, max(top, BOARD_HEIGHT) + _CLEARANCE - BOARD_HEIGHT)},
                               motion.release)
    sim.park_tools()
    return substeps + sim.settle(SETTLE_TIME, SETTLE_SPEED)


def yaw_towards(src, dst, default: float = 0.0) -> float:
    """Yaw (rad) of the direction from ``src`` to ``dst`` in the xy plane (``default`` if they coincide)."""
    dx, dy = dst[0] - src[0], dst[1] - src[1]
    return math.atan2(dy, dx) if math.hypot(dx, dy) > 1e-6 else default


def along(yaw: float) -> np.ndarray:
    return frame_xy(yaw)[0][:2]

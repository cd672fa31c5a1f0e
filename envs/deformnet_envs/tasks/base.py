"""What a deformable task is: a scene, a normalised action space, a primitive, goals and a cost."""
from __future__ import annotations

import abc
import math
from dataclasses import asdict, dataclass

import numpy as np

from deformnet_envs.backends.base import SceneSpec, SimBackend

__all__ = ["DeformableTask", "Preset", "PRESETS", "ToolMotion"]


@dataclass(frozen=True)
class Preset:
    """Size preset shared by the tasks.

    Attributes:
        num_views: cameras on the ring (the paper: 8).
        resolution: square image side, pixels (the paper: 256 for point clouds).
        particle_size: particle spacing, metres (sets the particle count).
        cell_size: MPM grid cell, metres (tools are >= 4 cells thick).
        substep_dt: simulation substep, seconds (stable at 5e-4 s for E = 5e4 Pa on 5 mm cells).
        cloth_resolution: vertices per edge of a towel (its particle count is the square).
    """

    num_views: int
    resolution: int
    particle_size: float
    cell_size: float = 0.005
    substep_dt: float = 5.0e-4
    cloth_resolution: int = 31


PRESETS: dict[str, Preset] = {
    # This machine (2 CPU cores): 4 views of 64x64, a few thousand particles.
    "cpu": Preset(num_views=4, resolution=64, particle_size=0.0035),
    # The paper's observation sizes (Sec. IV-B: 8 views, 256x256 RGB-D) with finer particles; for a GPU.
    "paper": Preset(num_views=8, resolution=256, particle_size=0.0025, cloth_resolution=49),
}


@dataclass(frozen=True)
class ToolMotion:
    """Speeds of a primitive's tool motions (m/s). At 1 m/s a tool moves a fifth of a cell per substep at the
    default 5 mm / 5e-4 s: every scripted goal stays stable (tests/test_envs_genesis.py, slow) and a
    cpu-preset step takes 1.1-1.9 s, against 2.1-3.3 s at 0.5 m/s (benchmarks/envs.py, idle machine)."""

    approach: float = 1.0
    work: float = 1.0
    release: float = 1.0


class DeformableTask(abc.ABC):
    """A task: scene + primitive + goals + cost, independent of the simulator backend.

    Subclasses set the class attributes and implement :meth:`scene_spec`, :meth:`to_physical`,
    :meth:`execute` and :meth:`goal_scripts`.

    Attributes:
        name: task name (``"pinch"``).
        action_names: names of the normalised action's entries, in order.
        metric: ``"chamfer_distance"`` (cost = CD, metres), ``"soft_iou"`` (cost = 1 - SIoU) or ``"d2cd"``
            (cost = D2CD to the goal's target region, metres; see :meth:`goal_region`).
        success_threshold: success when CD (or D2CD) < threshold (metres), or, for SIoU, when
            ``SIoU(particles, goal) >= s0 + threshold * (SIoU(goal, goal) - s0)`` with ``s0`` the untouched
            start's ``SIoU(start, goal)``: that share of the way from the start to the goal's own score (a
            set's SIoU with itself is < 1, and the start overlaps the goal by most of it).
        max_steps: primitives per episode before truncation.
        test_goals: names of the goals held out of training (the rest are training goals).
    """

    name: str
    action_names: tuple[str, ...]
    metric: str
    success_threshold: float
    max_steps: int
    test_goals: tuple[str, ...]
    camera_elevation_deg: float = 40.0  # ring elevation; top-down-ish for surface tasks shows the marks
    camera_radius: float = 0.32
    version: int = 1  # bump when the scene or a script changes meaning; part of the goal cache key
    default_motion: ToolMotion = ToolMotion()

    def __init__(self, preset: Preset, motion: ToolMotion | None = None):
        self.preset = preset
        self.motion = motion or self.default_motion

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @abc.abstractmethod
    def scene_spec(self, cameras) -> SceneSpec:
        """The scene, with the given camera specs."""

    @abc.abstractmethod
    def to_physical(self, action: np.ndarray) -> dict[str, float]:
        """Map a normalised action in ``[-1, 1]^d`` to named metres/radians."""

    @abc.abstractmethod
    def execute(self, sim: SimBackend, action: np.ndarray) -> int:
        """Run one primitive for a normalised action; tools end parked. Returns substeps simulated."""

    @abc.abstractmethod
    def goal_scripts(self) -> dict[str, list[list[float]]]:
        """``{goal name: [normalised action, ...]}`` scripted from the initial state."""

    def rotated_action(self, action: np.ndarray, quarter_turns: int) -> np.ndarray:
        """The normalised action that does to the scene turned by ``quarter_turns * 90`` degrees about the
        world z axis what ``action`` does to the scene itself, for tasks whose scene (material, tools,
        domain, cameras) is symmetric under those turns; ``action (..., d)``. Used to augment collected
        transitions (the recipe's ``collect.rotation_augmentation``). Tasks without the symmetry raise.
        """
        raise NotImplementedError(f"task {self.name!r} declares no rotation symmetry")

    @property
    def rotation_symmetric(self) -> bool:
        """Whether :meth:`rotated_action` is implemented (the scene is symmetric under quarter turns)."""
        return declares_rotation_symmetry(type(self))

    def goal_region(self, name: str):
        """Signed distance function of goal ``name``'s target region (``metric = "d2cd"`` tasks only).

        Returns a callable mapping a float64 tensor ``(..., N, 3)`` to signed distances ``(..., N)``,
        metres, negative inside (:func:`deformnet_rl.metrics.d2cd`'s ``target``).
        """
        raise NotImplementedError(f"task {self.name!r} has no target regions (metric {self.metric!r})")

    def soft_iou_grid(self, spec: SceneSpec) -> tuple[tuple[tuple[float, ...], tuple[float, ...]], int]:
        """``((lo, hi), resolution)`` of the SIoU occupancy grid (default: the whole domain, 32 cells)."""
        return (tuple(spec.domain_lower), tuple(spec.domain_upper)), 32

    def config(self) -> dict:
        """Everything that changes the goals, for the cache key."""
        return {
            "name": self.name,
            "version": self.version,
            "preset": asdict(self.preset),
            "motion": asdict(self.motion),
            "scripts": self.goal_scripts(),
        }

    @property
    def goal_names(self) -> tuple[str, ...]:
        return tuple(self.goal_scripts())

    def split(self, which: str) -> tuple[str, ...]:
        """Goal names of split ``"train"``, ``"test"`` or ``"all"``, or one goal by its name."""
        names = self.goal_names
        if which in names:
            return (which,)
        if which == "all":
            return names
        if which == "test":
            return tuple(n for n in names if n in self.test_goals)
        if which == "train":
            return tuple(n for n in names if n not in self.test_goals)
        raise ValueError(f"goal_split: expected 'train', 'test', 'all' or one of the goals {list(names)}, got {which!r}")


def declares_rotation_symmetry(task_cls: type) -> bool:
    """Whether a task class overrides :meth:`DeformableTask.rotated_action`."""
    return task_cls.rotated_action is not DeformableTask.rotated_action


def quarter_turned_points(action: np.ndarray, xy_pairs, quarter_turns: int) -> np.ndarray:
    """A float64 copy of ``action (..., d)`` whose ``(x, y)`` components at each index pair of ``xy_pairs`` are
    turned by ``quarter_turns * 90`` degrees about the world z axis, ``(x, y) -> (-y, x)`` per turn: the shared part
    of the tasks' :meth:`DeformableTask.rotated_action` (the normalised box ``[-1, 1]^2`` maps onto itself)."""
    a = np.array(action, dtype=np.float64, copy=True)
    for _ in range(int(quarter_turns) % 4):
        for x, y in xy_pairs:
            a[..., x], a[..., y] = -a[..., y].copy(), a[..., x].copy()
    return a


def frame_xy(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit x and y axes ``(3,)`` of a frame turned by ``yaw`` about world z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c, s, 0.0]), np.array([-s, c, 0.0])


def top_under_footprint(
    particles: np.ndarray, center_xy, half_extent: tuple[float, float], yaw: float = 0.0, margin: float = 0.0
) -> float:
    """Highest particle z inside a yawed rectangle footprint (0 when none), metres."""
    ex, ey = frame_xy(yaw)
    rel = particles[:, :2] - np.asarray(center_xy, dtype=np.float64)[None]
    lx = rel @ ex[:2]
    ly = rel @ ey[:2]
    inside = (np.abs(lx) <= half_extent[0] + margin) & (np.abs(ly) <= half_extent[1] + margin)
    return float(particles[inside, 2].max()) if inside.any() else 0.0

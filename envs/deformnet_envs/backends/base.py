"""The simulator interface every deformable task is written against.

A task never calls a simulator directly: it describes its scene with the dataclasses below
(:class:`SceneSpec`: one deformable body, an MPM box of plasticine or sand or a PBD cloth; rigid box
tools; cameras; lights) and runs its primitives through :class:`SimBackend` (teleport a tool while it
is free, move tools in straight lines at a speed, read particles, render views, save and restore the
exact state). A second simulator is added by
implementing :class:`SimBackend`; tasks and ``deformnet_rl`` stay untouched.

Conventions (the same as ``deformnet_rl.cameras``): metres, seconds, radians, world z up, the floor is the
plane ``z = 0``; cameras are OpenCV pinholes (x right, y down, z forward), intrinsics ``(V, 3, 3)`` with
integer pixel centres, extrinsics ``(V, 4, 4)`` camera-to-world, depth is the camera-frame z in metres.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["CameraSpec", "ClothSpec", "LightSpec", "MaterialSpec", "SceneSpec", "SimBackend", "ToolSpec"]

MATERIAL_KINDS = ("elastoplastic", "sand")


@dataclass(frozen=True)
class MaterialSpec:
    """A box of continuum material resting on the floor: elasto-plastic (plasticine, clay) or sand (grains).

    Attributes:
        size: ``(3,)`` edge lengths, metres.
        center_xy: ``(2,)`` centre of the box's footprint, metres (the box sits on ``z = 0``).
        youngs_modulus: E, Pa.
        poisson_ratio: nu.
        density: kg/m^3.
        yield_stress: von Mises yield stress, Pa; beyond ``yield_stress / (2 mu)`` strain the body
            deforms plastically, which is what makes it keep the shape a tool leaves (elasto-plastic only).
        color: RGBA in ``[0, 1]``.
        kind: ``"elastoplastic"`` or ``"sand"`` (Drucker-Prager granular plasticity).
        friction_angle: sand's internal friction angle, degrees (sets its angle of repose; sand only).
    """

    size: tuple[float, float, float]
    center_xy: tuple[float, float] = (0.0, 0.0)
    youngs_modulus: float = 5.0e4
    poisson_ratio: float = 0.2
    density: float = 1000.0
    yield_stress: float = 1.7e3
    color: tuple[float, float, float, float] = (0.85, 0.55, 0.35, 1.0)
    kind: str = "elastoplastic"
    friction_angle: float = 40.0

    def __post_init__(self):
        if self.kind not in MATERIAL_KINDS:
            raise ValueError(f"MaterialSpec.kind: expected one of {MATERIAL_KINDS}, got {self.kind!r}")


@dataclass(frozen=True)
class ClothSpec:
    """A square cloth (towel) lying flat on the floor, simulated as a particle-based (PBD) triangle mesh.

    Its particles are the mesh vertices: a regular ``resolution x resolution`` grid.

    Attributes:
        size: edge length, metres.
        resolution: vertices per edge (``resolution ** 2`` particles).
        center_xy: ``(2,)`` centre on the floor, metres.
        density: kg/m^2.
        stretch_compliance: m/N (0 = inextensible).
        bending_compliance: rad/N (larger folds and wrinkles more easily).
        floor_grip: fraction of their horizontal velocity that cloth particles touching the floor lose
            per control step, in ``[0, 1]`` (1 = they stick unless pulled or pushed). Stands in for table
            friction, which the PBD floor does not have.
        color: RGBA in ``[0, 1]``.
    """

    size: float
    resolution: int = 32
    center_xy: tuple[float, float] = (0.0, 0.0)
    density: float = 0.3
    stretch_compliance: float = 1.0e-7
    bending_compliance: float = 1.0e-4
    floor_grip: float = 1.0
    color: tuple[float, float, float, float] = (0.85, 0.3, 0.3, 1.0)

    @property
    def spacing(self) -> float:
        """Rest distance between neighbouring vertices, metres."""
        return self.size / (self.resolution - 1)

    def __post_init__(self):
        if self.size <= 0 or int(self.resolution) < 2:
            raise ValueError(f"ClothSpec: expected size > 0 and resolution >= 2, got {self.size}, {self.resolution}")
        if not 0.0 <= self.floor_grip <= 1.0:
            raise ValueError(f"ClothSpec.floor_grip: expected a value in [0, 1], got {self.floor_grip}")


@dataclass(frozen=True)
class ToolSpec:
    """A kinematic rigid box tool (a gripper finger, a stick).

    Attributes:
        name: key used by :meth:`SimBackend.set_tool_pose` / :meth:`SimBackend.move_tools`.
        size: ``(3,)`` edge lengths in the tool frame, metres. The tool frame is the world frame turned by
            the tool's yaw about z; the pose position is the box centre.
        color: RGBA in ``[0, 1]``.
        friction: tool-material coupling friction coefficient.
    """

    name: str
    size: tuple[float, float, float]
    color: tuple[float, float, float, float] = (0.35, 0.35, 0.4, 1.0)
    friction: float = 1.0


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera looking at a point.

    Attributes:
        eye: ``(3,)`` camera centre, metres.
        target: ``(3,)`` point on the optical axis, metres.
        fov_y: vertical field of view, degrees.
        width: image width, pixels.
        height: image height, pixels.
    """

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov_y: float
    width: int
    height: int


@dataclass(frozen=True)
class LightSpec:
    """A directional light.

    Attributes:
        direction: ``(3,)`` direction the light travels (need not be unit).
        color: RGB in ``[0, 1]``.
        intensity: dimensionless, as the renderer takes it.
    """

    direction: tuple[float, float, float] = (-1.0, -1.0, -1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    intensity: float = 5.0


@dataclass(frozen=True)
class SceneSpec:
    """Everything a backend needs to build one task's scene.

    Attributes:
        material: the deformable body: a :class:`MaterialSpec` box (MPM) or a :class:`ClothSpec` (PBD).
        tools: the rigid tools, parked out of the workspace after the build.
        cameras: the views, in observation order.
        lights: the default lights (lighting randomisation replaces them per episode).
        domain_lower: ``(3,)`` lower corner of the simulated volume, metres; the floor is at ``z = 0``.
        domain_upper: ``(3,)`` upper corner, metres.
        cell_size: MPM grid cell edge, metres; tools must be at least 4 cells thick or the material
            passes through them.
        particle_size: particle spacing when the body is sampled, metres (sets the particle count).
        substep_dt: simulation substep, seconds.
        substeps_per_control: substeps between two tool-velocity updates.
        gravity: ``(3,)`` m/s^2 on the material (tools are kinematic and feel none).
        floor_friction: table-material coupling friction; high, so that a tool cuts into the body
            instead of sliding it across the table.
    """

    material: MaterialSpec | ClothSpec
    tools: tuple[ToolSpec, ...]
    cameras: tuple[CameraSpec, ...]
    lights: tuple[LightSpec, ...] = (LightSpec(),)
    domain_lower: tuple[float, float, float] = (-0.12, -0.12, 0.0)
    domain_upper: tuple[float, float, float] = (0.12, 0.12, 0.15)
    cell_size: float = 0.005
    particle_size: float = 0.0035
    substep_dt: float = 5.0e-4
    substeps_per_control: int = 4
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    floor_friction: float = 2.0
    extra: dict[str, Any] = field(default_factory=dict)


class SimBackend(abc.ABC):
    """A built simulation of one :class:`SceneSpec`.

    Tools are kinematic: :meth:`set_tool_pose` teleports a tool (only allowed while it touches nothing),
    :meth:`move_tools` drives tools along straight segments at a given speed through many substeps, the
    material responding through the simulator's tool-material coupling.
    """

    spec: SceneSpec

    @property
    @abc.abstractmethod
    def num_particles(self) -> int:
        """Particle count ``P`` (constant for the life of the scene)."""

    @property
    def control_dt(self) -> float:
        """Seconds between two tool-velocity updates."""
        return self.spec.substep_dt * self.spec.substeps_per_control

    @abc.abstractmethod
    def particle_positions(self) -> np.ndarray:
        """``(P, 3)`` float32 particle positions, metres."""

    @abc.abstractmethod
    def particle_velocities(self) -> np.ndarray:
        """``(P, 3)`` float32 particle velocities, m/s."""

    @abc.abstractmethod
    def set_tool_pose(self, name: str, position, yaw: float = 0.0) -> None:
        """Teleport tool ``name`` (box centre ``position (3,)`` m, ``yaw`` rad about z) and stop it."""

    @abc.abstractmethod
    def tool_position(self, name: str) -> np.ndarray:
        """``(3,)`` centre of tool ``name``, metres."""

    @abc.abstractmethod
    def move_tools(self, displacements: dict[str, Any], speed: float) -> int:
        """Move tools by ``{name: (3,) metres}`` in straight lines, simultaneously, in equal time.

        The slowest tool moves at ``speed`` m/s (the others proportionally slower), the duration is
        rounded up to whole control steps, and every tool stops at its exact end point.

        Returns:
            The number of substeps simulated.
        """

    @abc.abstractmethod
    def wait(self, duration: float) -> int:
        """Simulate ``duration`` seconds (rounded up to whole control steps) with the tools held still.

        Returns:
            The number of substeps simulated.
        """

    def settle(self, max_duration: float, speed: float, check_every: float = 0.01) -> int:
        """Wait until every particle is slower than ``speed`` m/s, at most ``max_duration`` seconds.

        Returns:
            The number of substeps simulated.
        """
        substeps, waited = 0, 0.0
        while waited < max_duration and float(np.linalg.norm(self.particle_velocities(), axis=1).max()) >= speed:
            substeps += self.wait(check_every)
            waited += check_every
        return substeps

    @abc.abstractmethod
    def park_tools(self) -> None:
        """Teleport every tool far above the workspace, out of the simulated volume and the views."""

    @abc.abstractmethod
    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Render every camera: ``rgb (V, H, W, 3) uint8``, ``depth (V, H, W, 1) float32`` metres."""

    @abc.abstractmethod
    def intrinsics(self) -> np.ndarray:
        """``(V, 3, 3)`` float32 OpenCV intrinsics (integer pixel centres)."""

    @abc.abstractmethod
    def extrinsics(self) -> np.ndarray:
        """``(V, 4, 4)`` float32 camera-to-world poses (OpenCV axes)."""

    @abc.abstractmethod
    def set_lights(self, lights: tuple[LightSpec, ...]) -> None:
        """Replace the scene's directional lights (same count as ``spec.lights``)."""

    @abc.abstractmethod
    def get_state(self) -> Any:
        """An opaque snapshot of particles and tools; :meth:`set_state` restores it exactly."""

    @abc.abstractmethod
    def set_state(self, state: Any) -> None:
        """Restore a snapshot from :meth:`get_state` (bit-identical reruns afterwards)."""

    @property
    @abc.abstractmethod
    def version(self) -> str:
        """Simulator name and version, part of the goal cache key."""

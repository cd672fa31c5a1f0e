"""Genesis (genesis-world) MPM backend: CPU by default, CUDA by option.

Measured choices (see the project's design notes):

* tools are rigid boxes driven by velocity with ``needs_coup=True`` and no rigid gravity; they are made
  very dense so the material's reaction cannot perturb their prescribed motion (velocity-driven,
  effectively kinematic). ``gs.materials.Tool`` fingers dragged the body with them after opening;
* ``scene.get_state()`` / ``scene.reset(state)`` restore particles and tools exactly, without a rebuild;
* Genesis's MPM domain walls (and so the floor) sit 3 grid cells inside ``lower_bound`` / ``upper_bound``,
  so the bounds are padded by 3 cells to put the floor at ``z = 0``;
* Genesis's camera ``transform`` is camera-to-world with OpenGL axes (y up, z backward) and its
  intrinsics put the principal point at ``W / 2`` in a pixel-edge convention; both are converted here to
  the OpenCV, integer-pixel-centre convention of ``deformnet_rl.cameras``;
* sand is MPM ``Sand`` (Drucker-Prager) sampled with ``"pbs"`` like the plasticine (its default,
  ``"random"``, would draw a different body in each scene built in a process);
* a towel is PBD cloth: a thin elastic MPM sheet barely responds to a stick, PBD cloth slides and folds.
  Genesis's PBD floor and its rigid-PBD contact are both frictionless, so a pushed towel would glide on
  like on ice; :class:`~deformnet_envs.backends.base.ClothSpec` ``floor_grip`` removes the horizontal
  velocity of the cloth particles lying on the floor after every control step (a sticking-friction
  stand-in that Genesis does not offer for PBD).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from deformnet_envs.backends.base import ClothSpec, LightSpec, MaterialSpec, SceneSpec, SimBackend

__all__ = ["GenesisBackend", "genesis_available"]

# Extra cells between Genesis's grid bounds and its effective walls (measured: the floor is 3 cells in).
_WALL_CELLS = 3
_PARK_HEIGHT = 2.0  # metres above the domain: outside the MPM grid and every view
_TOOL_DENSITY = 1.0e6  # kg/m^3; the reaction of the material on such tools is negligible


def genesis_available() -> tuple[bool, str]:
    """``(True, "")`` if ``import genesis`` works, else ``(False, reason)``."""
    try:
        import genesis  # noqa: F401
    except Exception as err:  # noqa: BLE001 - the reason is reported to the caller
        return False, f"import genesis failed: {type(err).__name__}: {err}"
    return True, ""


def _grid_mesh(resolution: int):
    """Path of a unit square ``resolution x resolution`` vertex grid mesh in the xy plane (an .obj file).

    Written once into the goal cache folder; Genesis builds cloth from mesh files only.
    """
    from deformnet_envs.goals import cache_root

    path = cache_root() / "meshes" / f"grid_{int(resolution)}.obj"
    if not path.exists():
        import os
        import tempfile

        n = int(resolution)
        u = np.linspace(-0.5, 0.5, n)
        xs, ys = np.meshgrid(u, u, indexing="ij")
        lines = [f"v {x:.8f} {y:.8f} 0.0" for x, y in zip(xs.ravel(), ys.ravel(), strict=True)]
        for i in range(n - 1):
            for j in range(n - 1):
                a, b, c, d = i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j + 2, i * n + j + 2
                lines += [f"f {a} {b} {c}", f"f {a} {c} {d}"]
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".obj.tmp")
        with os.fdopen(fd, "w") as f:
            f.write("\n".join(lines) + "\n")
        os.replace(tmp, path)
    return path


def _init_genesis(device: str) -> Any:
    import genesis as gs

    wanted = {"cpu": "cpu", "cuda": "gpu", "gpu": "gpu"}.get(device)
    if wanted is None:
        raise ValueError(f"device: expected 'cpu' or 'cuda', got {device!r}")
    if gs._initialized:
        current = "cpu" if gs.backend == gs.cpu else "gpu"
        if current != wanted:
            raise RuntimeError(
                f"device: Genesis is already initialised on {current!r} in this process; it cannot also "
                f"run {device!r} (one Genesis backend per process)"
            )
        return gs
    gs.init(backend=gs.cpu if wanted == "cpu" else gs.gpu, precision="32", logging_level="warning", seed=0)
    return gs


def _yaw_quat(yaw: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation by ``yaw`` about z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _opengl_to_opencv(transform: np.ndarray) -> np.ndarray:
    """Camera-to-world with OpenGL axes (y up, z back) -> OpenCV axes (y down, z forward)."""
    out = np.array(transform, dtype=np.float64, copy=True)
    out[..., :3, 1:3] *= -1.0
    return out


class GenesisBackend(SimBackend):
    """A built Genesis scene for one :class:`~deformnet_envs.backends.base.SceneSpec`.

    Args:
        spec: the scene.
        device: ``"cpu"`` (``gs.cpu``, default) or ``"cuda"`` (``gs.gpu``). Genesis runs one backend per
            process.

    Examples:
        >>> from deformnet_envs.backends.base import CameraSpec, MaterialSpec, SceneSpec, ToolSpec
        >>> spec = SceneSpec(MaterialSpec(size=(0.04, 0.04, 0.03)),
        ...                  tools=(ToolSpec("stick", (0.02, 0.02, 0.08)),),
        ...                  cameras=(CameraSpec((0.3, 0.0, 0.2), (0.0, 0.0, 0.02), 30.0, 32, 32),))
        >>> sim = GenesisBackend(spec)  # doctest: +SKIP
        >>> sim.render()[0].shape  # doctest: +SKIP
        (1, 32, 32, 3)
    """

    def __init__(self, spec: SceneSpec, device: str = "cpu"):
        gs = _init_genesis(device)
        self._gs = gs
        self.spec = spec
        pad = (_WALL_CELLS + 1) * spec.cell_size
        lower = np.asarray(spec.domain_lower, dtype=np.float64) - pad
        upper = np.asarray(spec.domain_upper, dtype=np.float64) + pad
        # The floor must be exactly z = 0: only 3 cells below it (Genesis puts its wall there).
        lower[2] = -_WALL_CELLS * spec.cell_size
        self._lower, self._upper = lower, upper
        cloth = isinstance(spec.material, ClothSpec)
        if not cloth and not isinstance(spec.material, MaterialSpec):
            raise TypeError(f"spec.material: expected a MaterialSpec or a ClothSpec, got {type(spec.material).__name__}")
        self._cloth = spec.material if cloth else None
        solver_options = {}
        if cloth:
            solver_options["pbd_options"] = gs.options.PBDOptions(
                # Tight bounds keep the PBD spatial hash small (its cost grows with the bounded volume).
                lower_bound=tuple(spec.domain_lower),
                upper_bound=tuple(spec.domain_upper),
                particle_size=spec.material.spacing,
            )
        else:
            solver_options["mpm_options"] = gs.options.MPMOptions(
                lower_bound=tuple(lower),
                upper_bound=tuple(upper),
                grid_density=1.0 / spec.cell_size,
                particle_size=spec.particle_size,
            )
        scene = gs.Scene(
            sim_options=gs.options.SimOptions(
                dt=spec.substep_dt * spec.substeps_per_control,
                substeps=spec.substeps_per_control,
                gravity=tuple(spec.gravity),
            ),
            **solver_options,
            # Tools are velocity-driven: no gravity, no rigid-rigid contacts (fingers may pass each other).
            rigid_options=gs.options.RigidOptions(gravity=(0.0, 0.0, 0.0), enable_collision=False),
            vis_options=gs.options.VisOptions(
                show_world_frame=False,
                ambient_light=(0.15, 0.15, 0.15),
                lights=[self._gs_light(light) for light in spec.lights],
            ),
            show_viewer=False,
        )
        # The table: coupled to the material for friction (Genesis's MPM walls are frictionless, a body
        # on them slides away from the tool as a whole).
        scene.add_entity(
            gs.morphs.Plane(),
            material=gs.materials.Rigid(needs_coup=True, coup_friction=spec.floor_friction, coup_softness=5e-4),
            surface=gs.surfaces.Default(color=(0.55, 0.6, 0.65, 1.0)),
        )
        self._body = self._add_body(scene, spec.material)
        self._tools = {}
        for k, tool in enumerate(spec.tools):
            self._tools[tool.name] = scene.add_entity(
                gs.morphs.Box(pos=self._park_position(k), size=tuple(tool.size)),
                material=gs.materials.Rigid(
                    needs_coup=True, coup_friction=tool.friction, coup_softness=5e-4, rho=_TOOL_DENSITY
                ),
                surface=gs.surfaces.Default(color=tuple(tool.color)),
            )
        self._cameras = [
            scene.add_camera(
                res=(c.width, c.height), pos=tuple(c.eye), lookat=tuple(c.target), up=(0.0, 0.0, 1.0),
                fov=c.fov_y, GUI=False,
            )
            for c in spec.cameras
        ]
        scene.build()
        self._scene = scene
        self._num_particles = int(self._body.get_particles_pos().shape[0])
        self._light_nodes = self._find_light_nodes()
        self._intrinsics, self._extrinsics = self._camera_matrices()

    # -- construction helpers -------------------------------------------------------------------------
    def _add_body(self, scene, m):
        gs = self._gs
        if isinstance(m, ClothSpec):
            return scene.add_entity(
                material=gs.materials.PBD.Cloth(
                    rho=m.density, stretch_compliance=m.stretch_compliance, bending_compliance=m.bending_compliance
                ),
                morph=gs.morphs.Mesh(
                    file=str(_grid_mesh(m.resolution)),
                    scale=m.size,
                    # Half a particle above the floor, where PBD's floor would put it anyway.
                    pos=(m.center_xy[0], m.center_xy[1], 0.5 * m.spacing),
                ),
                surface=gs.surfaces.Default(color=tuple(m.color), vis_mode="visual"),
            )
        if m.kind == "sand":
            material = gs.materials.MPM.Sand(
                E=m.youngs_modulus, nu=m.poisson_ratio, rho=m.density, friction_angle=m.friction_angle, sampler="pbs"
            )
        else:
            material = gs.materials.MPM.ElastoPlastic(
                E=m.youngs_modulus, nu=m.poisson_ratio, rho=m.density, von_mises_yield_stress=m.yield_stress
            )
        return scene.add_entity(
            material=material,
            morph=gs.morphs.Box(pos=(m.center_xy[0], m.center_xy[1], m.size[2] / 2), size=tuple(m.size)),
            # Particles drawn as small spheres; the default skins the box's 8-vertex mesh and hides dents.
            surface=gs.surfaces.Default(color=tuple(m.color), vis_mode="particle"),
        )

    def _gs_light(self, light: LightSpec):
        return self._gs.options.vis.DirectionalLight(
            dir=tuple(light.direction), color=tuple(light.color), intensity=float(light.intensity)
        )

    def _park_position(self, k: int) -> tuple[float, float, float]:
        return (0.3 * k, 0.0, float(self.spec.domain_upper[2]) + _PARK_HEIGHT)

    def _find_light_nodes(self) -> list:
        nodes = list(self._scene.visualizer.context._scene.directional_light_nodes)
        if len(nodes) != len(self.spec.lights):
            raise RuntimeError(f"expected {len(self.spec.lights)} directional light(s), found {len(nodes)}")
        # A set has no stable order: sort by the pose the spec gave each light.
        return sorted(nodes, key=lambda n: tuple(np.round(n.matrix[:3, 2], 6)))

    def _camera_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        Ks, Ts = [], []
        for cam, c in zip(self._cameras, self.spec.cameras, strict=True):
            f = 0.5 * c.height / math.tan(math.radians(c.fov_y) / 2)
            # Genesis's principal point (W/2, H/2) is in a pixel-edge frame; pixel centres are integers here.
            Ks.append([[f, 0.0, c.width / 2 - 0.5], [0.0, f, c.height / 2 - 0.5], [0.0, 0.0, 1.0]])
            Ts.append(_opengl_to_opencv(np.asarray(cam.transform, dtype=np.float64)))
        return np.asarray(Ks, dtype=np.float32), np.asarray(Ts, dtype=np.float32)

    # -- SimBackend -----------------------------------------------------------------------------------
    @property
    def num_particles(self) -> int:
        return self._num_particles

    @property
    def version(self) -> str:
        return f"genesis-{self._gs.__version__}"

    def particle_positions(self) -> np.ndarray:
        return np.ascontiguousarray(self._body.get_particles_pos().cpu().numpy(), dtype=np.float32)

    def particle_velocities(self) -> np.ndarray:
        return np.ascontiguousarray(self._body.get_particles_vel().cpu().numpy(), dtype=np.float32)

    def _tool(self, name: str):
        try:
            return self._tools[name]
        except KeyError:
            raise KeyError(f"tool: unknown tool {name!r}; this scene has {sorted(self._tools)}") from None

    def set_tool_pose(self, name: str, position, yaw: float = 0.0) -> None:
        tool = self._tool(name)
        tool.set_pos(np.asarray(position, dtype=np.float64), zero_velocity=True)
        tool.set_quat(_yaw_quat(float(yaw)), zero_velocity=True)

    def tool_position(self, name: str) -> np.ndarray:
        return self._tool(name).get_pos().cpu().numpy().astype(np.float64)

    def move_tools(self, displacements: dict[str, Any], speed: float) -> int:
        if speed <= 0:
            raise ValueError(f"speed: expected > 0 m/s, got {speed}")
        disp = {name: np.asarray(d, dtype=np.float64).reshape(3) for name, d in displacements.items()}
        longest = max((float(np.linalg.norm(d)) for d in disp.values()), default=0.0)
        if longest == 0.0:
            return 0
        dt = self.control_dt
        steps = max(1, math.ceil(longest / (speed * dt) - 1e-9))
        starts = {name: self.tool_position(name) for name in disp}
        velocity = {name: np.concatenate([d / (steps * dt), np.zeros(3)]) for name, d in disp.items()}
        for _ in range(steps):
            self._control_step(velocity)
        for name, d in disp.items():
            # Remove the drift of integrating velocity in float32 so the next segment starts exactly.
            self._tools[name].set_pos(starts[name] + d, zero_velocity=True)
        return steps * self.spec.substeps_per_control

    def wait(self, duration: float) -> int:
        if duration < 0:
            raise ValueError(f"duration: expected >= 0 s, got {duration}")
        steps = math.ceil(duration / self.control_dt - 1e-9)
        held = {name: self.tool_position(name) for name in self._tools}
        still = {name: np.zeros(6) for name in self._tools}
        for _ in range(steps):
            self._control_step(still)
        for name, pos in held.items():
            self._tools[name].set_pos(pos, zero_velocity=True)
        return steps * self.spec.substeps_per_control

    def _control_step(self, velocity: dict[str, np.ndarray]) -> None:
        """One control step: impose the tools' ``(6,)`` velocities, simulate, grip the cloth on the floor."""
        # Re-imposed every control step: the tools follow the prescribed motion whatever the contact.
        for name, v in velocity.items():
            self._tools[name].set_dofs_velocity(v)
        # No visualizer sync per step: render() forces one, and only the final state is viewed.
        self._scene.step(update_visualizer=False, refresh_visualizer=False)
        if self._cloth is not None and self._cloth.floor_grip > 0:
            self._grip_floor()

    def _grip_floor(self) -> None:
        """Take away the horizontal velocity of cloth particles on the floor (``ClothSpec.floor_grip``)."""
        pos = self._body.get_particles_pos()
        vel = self._body.get_particles_vel()
        # A particle lies on the floor within 1.5 rest spacings of it.
        on_floor = pos[:, 2] < 1.5 * self._cloth.spacing
        vel[on_floor, :2] *= 1.0 - self._cloth.floor_grip
        self._body.set_particles_vel(vel)

    def park_tools(self) -> None:
        for k, name in enumerate(self._tools):
            self.set_tool_pose(name, self._park_position(k), 0.0)

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        rgbs, depths = [], []
        for cam in self._cameras:
            # force_render: the views must reflect teleports and state restores made since the last step.
            rgb, depth, _, _ = cam.render(rgb=True, depth=True, force_render=True)
            rgbs.append(np.asarray(rgb, dtype=np.uint8))
            depths.append(np.asarray(depth, dtype=np.float32)[..., None])
        return np.stack(rgbs), np.stack(depths)

    def intrinsics(self) -> np.ndarray:
        return self._intrinsics.copy()

    def extrinsics(self) -> np.ndarray:
        return self._extrinsics.copy()

    def set_lights(self, lights: tuple[LightSpec, ...]) -> None:
        from genesis.utils import geom as gu

        if len(lights) != len(self._light_nodes):
            raise ValueError(f"lights: expected {len(self._light_nodes)} light(s), got {len(lights)}")
        pyrender_scene = self._scene.visualizer.context._scene
        for node, light in zip(self._light_nodes, lights, strict=True):
            pose = np.eye(4, dtype=np.float32)
            # Genesis's convention: a directional light shines along its pose's -z axis.
            gu.z_up_to_R(-np.asarray(light.direction, dtype=np.float32), out=pose[:3, :3])
            node.light.color = np.asarray(light.color, dtype=np.float32)
            node.light.intensity = float(light.intensity)
            pyrender_scene.set_pose(node, pose)

    def get_state(self) -> Any:
        return self._scene.get_state()

    def set_state(self, state: Any) -> None:
        self._scene.reset(state)

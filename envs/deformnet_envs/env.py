"""The gymnasium environment shared by every deformable task.

One ``step`` = one parameterised primitive (paper Sec. IV-B) run over many simulator substeps, then a
multi-view RGB-D render with the tools parked out of view. Observations follow the project's key
contract: ``rgb (V, H, W, 3) uint8``, ``depth (V, H, W, 1)`` metres, ``intrinsics (V, 3, 3)``,
``extrinsics (V, 4, 4)`` camera-to-world (OpenCV), ``particles (P, 3)`` (privileged, for metrics), and
the goal's twins ``goal_rgb``, ``goal_depth``, ``goal_particles``.

Reward = -cost: the Chamfer distance in metres (Pinch, Poke, Push, Pile), ``1 - SIoU`` (Write) or the
D2CD to the goal's target region in metres (Transport), from ``deformnet_rl.metrics``; ``info`` carries
every metric. An unstable step (NaN or exploding particles) is undone and ends the episode with
``truncated=True`` and ``info["unstable"] = True``.
"""
from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from deformnet_envs.backends.base import SimBackend
from deformnet_envs.goals import Goal, cache_root, goal_cache_key, load_goal, save_goal
from deformnet_envs.rig import camera_ring, random_lights
from deformnet_envs.tasks.base import PRESETS, DeformableTask, Preset
from deformnet_rl.metrics import chamfer_distance, d2cd, earth_movers_distance, soft_iou

__all__ = ["DeformableEnv", "SimulatorStepModel"]

# Exact EMD is O(P^2) memory and time; it is reported on a fixed subsample of this many particles.
_EMD_POINTS = 1024
# A particle faster than this (m/s) means the explicit MPM step has blown up; tools move at 1 m/s.
_MAX_PARTICLE_SPEED = 20.0


def _make_backend(name: str, spec, device: str) -> SimBackend:
    if name == "genesis":
        from deformnet_envs.backends.genesis import GenesisBackend

        return GenesisBackend(spec, device=device)
    raise ValueError(f"backend: expected 'genesis', got {name!r}")


class DeformableEnv(gym.Env):
    """Goal-conditioned deformable manipulation with a normalised Box action space.

    Args:
        task: a :class:`~deformnet_envs.tasks.base.DeformableTask` class (instantiated with the preset).
        preset: ``"cpu"`` (4 views of 64x64, a few thousand particles) or ``"paper"`` (8 views of
            256x256), or a :class:`~deformnet_envs.tasks.base.Preset`.
        num_views: overrides the preset's camera count.
        resolution: overrides the preset's square image side.
        randomize_lighting: draw the light's direction, color and intensity at every reset (goals are
            rendered under the default light).
        goal_split: ``"train"``, ``"test"`` (held-out goals) or ``"all"``.
        max_steps: primitives before truncation (default: the task's).
        device: ``"cpu"`` or ``"cuda"`` for the simulator.
        backend: simulator backend name (``"genesis"``).
        render_mode: ``None`` or ``"rgb_array"`` (the views side by side).

    Examples:
        >>> import gymnasium as gym, deformnet_envs  # doctest: +SKIP
        >>> env = gym.make("DeformNet/Pinch-v0")  # doctest: +SKIP
        >>> obs, info = env.reset(seed=0)  # doctest: +SKIP
        >>> obs["rgb"].shape, obs["particles"].shape  # doctest: +SKIP
        ((4, 64, 64, 3), (2744, 3))
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())  # doctest: +SKIP
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        task: type[DeformableTask],
        preset: str | Preset = "cpu",
        num_views: int | None = None,
        resolution: int | None = None,
        randomize_lighting: bool = False,
        goal_split: str = "train",
        max_steps: int | None = None,
        device: str = "cpu",
        backend: str = "genesis",
        render_mode: str | None = None,
    ):
        if isinstance(preset, str):
            if preset not in PRESETS:
                raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
            preset = PRESETS[preset]
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        self.task = task(preset)
        self.render_mode = render_mode
        self.randomize_lighting = bool(randomize_lighting)
        self.max_steps = int(max_steps if max_steps is not None else self.task.max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps: expected >= 1, got {max_steps}")
        self._goal_names = self.task.split(goal_split)
        views = int(num_views if num_views is not None else preset.num_views)
        res = int(resolution if resolution is not None else preset.resolution)
        cameras = camera_ring(
            views, res, target=(0.0, 0.0, 0.02), radius=self.task.camera_radius,
            elevation_deg=self.task.camera_elevation_deg,
        )
        self.scene = self.task.scene_spec(cameras)
        self.sim = _make_backend(backend, self.scene, device)
        self.sim.park_tools()
        self._initial_state = self.sim.get_state()
        self._initial_particles = np.asarray(self.sim.particle_positions(), dtype=np.float32).copy()
        self._intrinsics = self.sim.intrinsics()
        self._extrinsics = self.sim.extrinsics()
        self._siou_bounds, self._siou_resolution = self.task.soft_iou_grid(self.scene)
        P = self.sim.num_particles
        self._emd_index = np.sort(np.random.default_rng(0).permutation(P)[: min(P, _EMD_POINTS)])
        self.cache_dir = cache_root() / (
            f"{self.task.name}-{goal_cache_key(self.task.config(), self.scene, self.sim.version)}"
        )
        self._goals: dict[str, Goal] = {}  # loaded or made on first use
        self._goal_self_iou: dict[str, float] = {}
        self._start_iou: dict[str, float] = {}

        box = lambda lo, hi, shape, dtype=np.float32: spaces.Box(lo, hi, shape, dtype)  # noqa: E731
        self.action_space = box(-1.0, 1.0, (self.task.action_dim,))
        image = (views, res, res)
        self.observation_space = spaces.Dict(
            {
                "rgb": box(0, 255, (*image, 3), np.uint8),
                "depth": box(0.0, np.inf, (*image, 1)),
                "intrinsics": box(-np.inf, np.inf, (views, 3, 3)),
                "extrinsics": box(-np.inf, np.inf, (views, 4, 4)),
                "particles": box(-np.inf, np.inf, (P, 3)),
                "goal_rgb": box(0, 255, (*image, 3), np.uint8),
                "goal_depth": box(0.0, np.inf, (*image, 1)),
                "goal_particles": box(-np.inf, np.inf, (P, 3)),
            }
        )
        self.goal: Goal | None = None
        self._steps = 0
        self._last_views: tuple[np.ndarray, np.ndarray] | None = None

    # -- goals ----------------------------------------------------------------------------------------
    @property
    def goals(self) -> dict[str, Goal]:
        """Every goal of the task (train and test), loaded from the cache or made now."""
        return {name: self.get_goal(name) for name in self.task.goal_names}

    def get_goal(self, name: str) -> Goal:
        """Goal ``name`` from memory, the disk cache, or made in the simulator (then cached).

        Making a goal moves the simulator: call it between episodes (``reset`` does).
        """
        if name not in self._goals:
            scripts = self.task.goal_scripts()
            if name not in scripts:
                raise ValueError(f"goal: expected one of {sorted(scripts)}, got {name!r}")
            path = self.cache_dir / f"{name}.npz"
            if path.exists():
                goal = load_goal(path, name)
            else:
                goal = self.make_goal(name, scripts[name])
                save_goal(path, goal)
                self.sim.set_state(self._initial_state)
            if goal.particles.shape != (self.sim.num_particles, 3):
                raise RuntimeError(f"goal cache {path}: particles {goal.particles.shape} do not fit this scene")
            self._goals[name] = goal
            # PlasticineLab's SIoU of a set with itself is < 1, and the untouched start already overlaps the goal
            # by most of that: success for SIoU tasks is relative to both (see _metrics).
            self._goal_self_iou[name] = float(
                soft_iou(goal.particles, goal.particles, self._siou_bounds, self._siou_resolution)
            )
            self._start_iou[name] = float(
                soft_iou(self._initial_particles, goal.particles, self._siou_bounds,
                         self._siou_resolution)
            )
        return self._goals[name]

    def goal_scripts(self) -> dict[str, list[list[float]]]:
        """Every goal's script: the normalised actions that make it from the start state (the task's)."""
        return self.task.goal_scripts()

    def split_goal_names(self, split: str) -> tuple[str, ...]:
        """Goal names of split ``"train"``, ``"test"`` or ``"all"``."""
        if split not in ("train", "test", "all"):
            raise ValueError(f"split: expected 'train', 'test' or 'all', got {split!r}")
        return self.task.split(split)

    def goal_views(self, name: str) -> dict[str, np.ndarray]:
        """The goal's ``rgb``, ``depth``, ``particles`` and the cameras' ``intrinsics``/``extrinsics``
        (for diagnostics and planners that need goals other than the episode's). Call between episodes."""
        goal = self.get_goal(name)
        return {"rgb": goal.rgb.copy(), "depth": goal.depth.copy(), "particles": goal.particles.copy(),
                "intrinsics": np.asarray(self._intrinsics).copy(), "extrinsics": np.asarray(self._extrinsics).copy()}

    @property
    def soft_iou_grid(self) -> tuple[np.ndarray, int]:
        """``(bounds (2, 3) metres, resolution)`` of the grid the ``soft_iou`` metric counts particles on."""
        return np.asarray(self._siou_bounds).copy(), int(self._siou_resolution)

    def goal_cost(self, particles, name: str) -> float:
        """The task's cost (the negative reward) of ``particles (P, 3)`` against goal ``name``."""
        saved, self.goal = self.goal, self.get_goal(name)
        try:
            return self._cost(particles)
        finally:
            self.goal = saved

    def make_goal(self, name: str, script) -> Goal:
        """Run ``script`` (normalised actions) from the initial state and record the result.

        Leaves the simulator in the goal state and the default lighting.
        """
        self.sim.set_state(self._initial_state)
        self.sim.set_lights(self.scene.lights)
        script = np.asarray(script, dtype=np.float32).reshape(-1, self.task.action_dim)
        for action in script:
            self.task.execute(self.sim, action)
            particles = self.sim.particle_positions()
            if not self._is_stable(particles, self.sim.particle_velocities()):
                raise RuntimeError(f"goal {name!r} of task {self.task.name!r}: the scripted sequence is unstable")
        rgb, depth = self.sim.render()
        return Goal(name, particles.copy(), rgb, depth, script)

    # -- gym API --------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        goal_name = options.pop("goal", None)
        if options:
            raise ValueError(f"options: unknown key(s) {sorted(options)}; expected only 'goal'")
        if goal_name is None:
            goal_name = self._goal_names[int(self.np_random.integers(len(self._goal_names)))]
        elif goal_name not in self.task.goal_names:
            raise ValueError(f"options['goal']: expected one of {sorted(self.task.goal_names)}, got {goal_name!r}")
        self.goal = self.get_goal(goal_name)
        self.sim.set_state(self._initial_state)
        lights = random_lights(self.np_random, len(self.scene.lights)) if self.randomize_lighting else self.scene.lights
        self.sim.set_lights(lights)
        self._steps = 0
        obs = self._observe()
        info = self._metrics(obs["particles"])
        info.update(goal=goal_name, unstable=False, substeps=0, lights=[tuple(light.direction) for light in lights])
        return obs, info

    def step(self, action):
        if self.goal is None:
            raise RuntimeError("step() called before reset()")
        action = self._check_action(action)
        before = self.sim.get_state()
        t0 = time.perf_counter()
        substeps = self.task.execute(self.sim, action)
        sim_seconds = time.perf_counter() - t0
        unstable = not self._is_stable(self.sim.particle_positions(), self.sim.particle_velocities())
        if unstable:
            # Undo the step so the env stays usable; the episode ends (truncated, flagged in info).
            self.sim.set_state(before)
            self.sim.park_tools()
        self._steps += 1
        obs = self._observe()
        info = self._metrics(obs["particles"])
        reward = -info["cost"]
        terminated = bool(info["success"]) and not unstable
        truncated = unstable or self._steps >= self.max_steps
        info.update(goal=self.goal.name, unstable=unstable, substeps=substeps, sim_seconds=sim_seconds)
        return obs, float(reward), terminated, bool(truncated), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        rgb = self._last_views[0] if self._last_views is not None else self.sim.render()[0]
        return np.concatenate(list(rgb), axis=1)

    def one_step_model(self) -> SimulatorStepModel:
        """The true simulator as a one-step model for planners: see :class:`SimulatorStepModel`."""
        return SimulatorStepModel(self)

    def current_cost(self) -> float:
        """The task's cost (the negative reward) of the simulator's current state against the episode's goal."""
        if self.goal is None:
            raise RuntimeError("current_cost: the env has no episode (call reset() first)")
        return self._cost(self.sim.particle_positions())

    # -- internals ------------------------------------------------------------------------------------
    def _check_action(self, action) -> np.ndarray:
        if isinstance(action, torch.Tensor):
            action = action.detach().cpu().numpy()
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise TypeError(f"action: expected a numeric array, got {type(action).__name__}") from err
        if a.shape != (self.task.action_dim,):
            raise ValueError(
                f"action: expected shape ({self.task.action_dim},) {self.task.action_names}, got {a.shape}"
            )
        if not np.isfinite(a).all():
            raise ValueError(f"action: non-finite entries (NaN/inf) in {a.tolist()}")
        bad = np.abs(a) > 1.0 + 1e-6
        if bad.any():
            names = [n for n, b in zip(self.task.action_names, bad, strict=True) if b]
            raise ValueError(f"action: entries {names} outside the normalised range [-1, 1]: {a.tolist()}")
        return np.clip(a, -1.0, 1.0)

    def _is_stable(self, positions: np.ndarray, velocities: np.ndarray) -> bool:
        # NaN velocities come first when a stiff step explodes, while positions still look finite.
        if not (np.isfinite(positions).all() and np.isfinite(velocities).all()):
            return False
        lo = np.asarray(self.scene.domain_lower) - 2 * self.scene.cell_size
        hi = np.asarray(self.scene.domain_upper) + 2 * self.scene.cell_size
        inside = ((positions >= lo) & (positions <= hi)).all()
        return bool(inside) and float(np.linalg.norm(velocities, axis=1).max()) < _MAX_PARTICLE_SPEED

    def _observe(self) -> dict[str, np.ndarray]:
        rgb, depth = self.sim.render()
        self._last_views = (rgb, depth)
        return {
            "rgb": rgb,
            "depth": depth,
            "intrinsics": self._intrinsics.copy(),
            "extrinsics": self._extrinsics.copy(),
            "particles": self.sim.particle_positions(),
            "goal_rgb": self.goal.rgb.copy(),
            "goal_depth": self.goal.depth.copy(),
            "goal_particles": self.goal.particles.copy(),
        }

    def _cost(self, particles: np.ndarray) -> float:
        """``_metrics(particles)["cost"]`` alone, without the other metrics (the EMD is the slow one): for
        callers that score many states against the current goal (``goal_cost``, ``SimulatorStepModel``)."""
        x = torch.from_numpy(np.asarray(particles, dtype=np.float32))
        if self.task.metric == "chamfer_distance":
            return float(chamfer_distance(x, torch.from_numpy(self.goal.particles)))
        if self.task.metric == "d2cd":
            return float(d2cd(x, self.task.goal_region(self.goal.name)))
        return 1.0 - float(soft_iou(x, torch.from_numpy(self.goal.particles), self._siou_bounds,
                                    self._siou_resolution))

    def _metrics(self, particles: np.ndarray) -> dict[str, Any]:
        x = torch.from_numpy(np.asarray(particles, dtype=np.float32))
        y = torch.from_numpy(self.goal.particles)
        m = {
            "chamfer_distance": float(chamfer_distance(x, y)),
            "earth_movers_distance": float(earth_movers_distance(x[self._emd_index], y[self._emd_index])),
            "soft_iou": float(soft_iou(x, y, self._siou_bounds, self._siou_resolution)),
            # Region tasks: D2CD to the goal's target region; otherwise to the goal's particles.
            "d2cd": float(d2cd(x, self.task.goal_region(self.goal.name) if self.task.metric == "d2cd" else y)),
        }
        if self.task.metric in ("chamfer_distance", "d2cd"):
            m["cost"] = m[self.task.metric]
            m["success"] = m[self.task.metric] < self.task.success_threshold
        else:
            m["cost"] = 1.0 - m["soft_iou"]
            m["soft_iou_goal_self"] = self._goal_self_iou[self.goal.name]
            m["soft_iou_start"] = start = self._start_iou[self.goal.name]
            # the share of the way from the start's SIoU to the goal's own: the start itself scores 0
            m["success"] = m["soft_iou"] >= start + self.task.success_threshold * (m["soft_iou_goal_self"] - start)
        return m


class SimulatorStepModel(torch.nn.Module):
    """The env's simulator as a planning model of horizon 1 (the ``sim_oracle`` bound on Genesis tasks).

    ``forward(observation (N, n), action (N, m)) -> (observation, reward (N, 1))`` runs each of the ``N``
    actions from the simulator's **current** state (the env's, at the time of the call), one after the
    other, restoring that state before each and after the last; the reward is ``-cost`` of the result
    against the episode's goal, as :meth:`DeformableEnv.step` would score it (an unstable step is undone
    there, so it scores the current cost). The observation is passed through unread: the state lives in
    the simulator; only the task's cost is computed (not the other metrics). Genesis on ``gs.cpu`` runs one scene at a time, so a call costs ``N`` primitives (about
    1-2 s each at the cpu preset), and a horizon beyond 1 would need a scene per candidate:
    ``max_horizon = 1``, which :class:`~deformnet_rl.planners.oracle.SimOraclePolicy` checks.

    Examples:
        >>> env = DeformableEnv(Pinch)  # doctest: +SKIP
        >>> obs, info = env.reset(options={"goal": "diagonal"})  # doctest: +SKIP
        >>> _, reward = env.one_step_model()(torch.zeros(2, 1), torch.zeros(2, 6))  # doctest: +SKIP
        >>> reward.shape  # doctest: +SKIP
        torch.Size([2, 1])
    """

    max_horizon = 1

    def __init__(self, env: DeformableEnv):
        super().__init__()
        self._env = env
        self.calls = 0  # primitives simulated so far (the oracle's cost, for benchmarks)

    @torch.no_grad()
    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        env = self._env
        if env.goal is None:
            raise RuntimeError("SimulatorStepModel: the env has no episode (call reset() first)")
        dim = env.task.action_dim
        if action.ndim < 1 or action.shape[-1] != dim:
            raise ValueError(f"SimulatorStepModel: action: expected (..., {dim}), got {tuple(action.shape)}")
        flat = action.detach().reshape(-1, dim).cpu().double().numpy()
        if not np.isfinite(flat).all():
            raise ValueError("SimulatorStepModel: action: non-finite entries (NaN/inf)")
        base = env.sim.get_state()
        current = env._cost(env.sim.particle_positions())
        costs = np.empty(len(flat))
        try:
            for i, a in enumerate(np.clip(flat, -1.0, 1.0)):
                env.sim.set_state(base)
                env.task.execute(env.sim, a)
                self.calls += 1
                particles = env.sim.particle_positions()
                stable = env._is_stable(particles, env.sim.particle_velocities())
                costs[i] = env._cost(particles) if stable else current
        finally:
            env.sim.set_state(base)  # tools included: they were parked there
        reward = -torch.as_tensor(costs, dtype=torch.float32).reshape(*action.shape[:-1], 1)
        return observation, reward.to(action.device)

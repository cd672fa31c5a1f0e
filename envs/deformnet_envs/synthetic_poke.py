"""``DeformNet/SyntheticPoke-v0``: an analytic, simulator-free poke task with the suite's observation contract.

A slab of clay is a block of particles; a poke at ``(x, y)`` pushes the particles under a round stick
tip down and outward, plastically (a kinematic rule, no physics engine). Views are rendered by exact ray
casting of one sphere per particle (:mod:`deformnet_rl.synthetic`), so a step costs milliseconds.

It exists so that the whole DeformNet pipeline (fusion, representation, dynamics, planning, the recipe,
checkpoint and resume) can be exercised in seconds, in tests and on machines without a simulator. It is
**not** one of the paper's tasks: use ``DeformNet/Poke-v0`` (Genesis MPM) for results.

Observation, action, reward, goals, splits and ``info`` follow :class:`deformnet_envs.env.DeformableEnv`:
``rgb (V, H, W, 3) uint8``, ``depth (V, H, W, 1)`` metres, ``intrinsics (V, 3, 3)``, ``extrinsics (V, 4, 4)``
camera-to-world (OpenCV), ``particles (P, 3)`` and the goal twins; action ``(x, y)`` in ``[-1, 1]^2`` mapped
to ``0.03 * a`` metres; reward ``-CD`` (metres).
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from deformnet_rl.metrics import chamfer_distance, d2cd, earth_movers_distance, soft_iou
from deformnet_rl.synthetic import Light, Sphere, render_rgbd, ring_cameras

__all__ = ["SyntheticPokeEnv", "SyntheticPokeDynamics", "poke"]

_SPACING = 0.008  # particle spacing, metres
_BLOCK = (8, 8, 3)  # particles per axis: a 6.4 x 6.4 x 2.4 cm slab
_TIP_RADIUS = 0.012  # stick tip radius, metres
_DENT = 0.008  # how far a poke pushes the particles under the tip down, metres
_REACH = 0.03  # action 1.0 = 3 cm from the slab centre
_COLOR = (0.8, 0.45, 0.3)
_BOUNDS = ((-0.06, -0.06, -0.01), (0.06, 0.06, 0.05))
_GOALS = {
    "center": [[0.0, 0.0]],
    "left": [[-0.6, 0.0]],
    "pair": [[-0.5, 0.0], [0.5, 0.0]],
    "corner": [[0.6, 0.6]],
    "line": [[-0.5, -0.5], [0.5, 0.5]],
    "front": [[0.0, -0.6]],
}
_TEST_GOALS = ("line", "front")


def poke(particles: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The poke rule on ``particles (..., P, 3)`` for actions ``(..., 2)`` in [-1, 1]: the particles under
    the round tip sink by the dent depth (less towards the rim) and a ring around it is pushed outward."""
    p = particles.clone()
    centre = action[..., None, :].to(p.dtype) * _REACH
    rel = p[..., :2] - centre
    r = rel.norm(dim=-1)
    falloff = (1.0 - r / _TIP_RADIUS).clamp(0.0, 1.0)
    z = (p[..., 2] - _DENT * falloff).clamp_min(_SPACING / 2)
    outward = rel / r.clamp_min(1e-9)[..., None]
    ring = torch.exp(-((r - _TIP_RADIUS) / (0.5 * _TIP_RADIUS)) ** 2)
    xy = p[..., :2] + (0.3 * _DENT * ring)[..., None] * outward
    return torch.cat([xy, z[..., None]], dim=-1)


class SyntheticPokeDynamics(nn.Module):
    """The true SyntheticPoke step as a model for planners (the ``sim_oracle`` upper bound).

    ``forward(observation (*B, 2 * P * 3), action (*B, 2)) -> (next_observation, reward (*B, 1))`` where the
    observation is the particles and the goal particles, flattened and concatenated, and the reward is the
    negative Chamfer distance (metres) to the goal, exactly the env's reward.
    """

    def __init__(self, num_particles: int):
        super().__init__()
        self.num_particles = int(num_particles)

    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        P = self.num_particles
        batch = observation.shape[:-1]
        particles = observation[..., : P * 3].reshape(*batch, P, 3)
        goal = observation[..., P * 3:].reshape(*batch, P, 3)
        nxt = poke(particles, action.clamp(-1.0, 1.0))
        d = torch.cdist(nxt, goal)
        cd = d.amin(-1).mean(-1) + d.amin(-2).mean(-1)
        return torch.cat([nxt.reshape(*batch, P * 3), observation[..., P * 3:]], dim=-1), -cd[..., None]


class _CurrentStateModel(nn.Module):
    """:meth:`SyntheticPokeEnv.one_step_model`: each poke run from the env's state at the call, scored as the env's
    step scores it (the same float64 poke and metric, so it agrees with ``step`` to float32 precision; the batched
    :class:`SyntheticPokeDynamics` differs from it by about 2e-6 m)."""

    max_horizon = 1

    def __init__(self, env: SyntheticPokeEnv):
        super().__init__()
        self._env = env
        self.calls = 0

    @torch.no_grad()
    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        env = self._env
        if action.ndim < 1 or action.shape[-1] != 2:
            raise ValueError(f"one_step_model: action: expected (..., 2), got {tuple(action.shape)}")
        if not torch.isfinite(action).all():
            raise ValueError("one_step_model: action: non-finite entries (NaN/inf)")
        flat = action.detach().reshape(-1, 2).cpu().double().numpy().clip(-1.0, 1.0)
        costs = [env.goal_cost(env._poke(env._particles, a), env._goal_name) for a in flat]
        self.calls += len(flat)
        return observation, -torch.tensor(costs, dtype=torch.float32).reshape(*action.shape[:-1], 1).to(action.device)


class SyntheticPokeEnv(gym.Env):
    """Analytic poke on a particle slab (see the module docstring).

    Args:
        num_views: cameras on a ring around the slab.
        resolution: square image side, pixels.
        randomize_lighting: draw the light direction, color and intensity at every reset.
        goal_split: ``"train"``, ``"test"``, ``"all"`` or one goal by its name.
        max_steps: pokes before truncation.
        success_threshold: success when CD < this (metres).
        preset, device: accepted for interface parity with the simulated tasks; ``device`` must be cpu.

    Examples:
        >>> import gymnasium as gym, deformnet_envs
        >>> env = gym.make("DeformNet/SyntheticPoke-v0", num_views=2, resolution=24)
        >>> obs, info = env.reset(seed=0)
        >>> obs["rgb"].shape, obs["particles"].shape
        ((2, 24, 24, 3), (192, 3))
        >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> reward < 0
        True
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, num_views: int = 2, resolution: int = 32, randomize_lighting: bool = False,
                 goal_split: str = "train", max_steps: int = 3, success_threshold: float = 0.0005,
                 preset: str = "cpu", device: str = "cpu", render_mode: str | None = None):
        if device != "cpu":
            raise ValueError(f"device: the synthetic task runs on the cpu only, got {device!r}")
        if num_views < 1 or resolution < 4 or max_steps < 1:
            raise ValueError(f"expected num_views >= 1, resolution >= 4, max_steps >= 1; got {num_views}, "
                             f"{resolution}, {max_steps}")
        splits = {"all": tuple(_GOALS), "test": _TEST_GOALS,
                  "train": tuple(g for g in _GOALS if g not in _TEST_GOALS), **{g: (g,) for g in _GOALS}}
        if goal_split not in splits:
            raise ValueError(f"goal_split: expected 'train', 'test', 'all' or one of the goals {list(_GOALS)}, "
                             f"got {goal_split!r}")
        self._splits = splits
        self._goal_names = splits[goal_split]
        self.randomize_lighting = bool(randomize_lighting)
        self.max_steps = int(max_steps)
        self.success_threshold = float(success_threshold)
        self.render_mode = render_mode
        self.resolution = int(resolution)
        K, T = ring_cameras(num_views, radius=0.11, height=0.09, target=(0.0, 0.0, 0.0),
                            image_width=resolution, image_height=resolution, fov_y=0.7)
        self._K, self._T = K.float(), T.float()
        nx, ny, nz = _BLOCK
        grid = np.stack(np.meshgrid(*[np.arange(n) for n in (nx, ny, nz)], indexing="ij"), -1).reshape(-1, 3)
        self._initial = ((grid - (np.array([nx, ny, 0]) - 1) / 2) * _SPACING + [0, 0, _SPACING / 2]).astype(np.float32)
        self._default_light = Light()
        self.goals = {name: self._make_goal(script) for name, script in _GOALS.items()}
        P, V, R = len(self._initial), num_views, resolution
        box = lambda lo, hi, shape, dtype=np.float32: spaces.Box(lo, hi, shape, dtype)  # noqa: E731
        self.action_space = box(-1.0, 1.0, (2,))
        self.observation_space = spaces.Dict({
            "rgb": box(0, 255, (V, R, R, 3), np.uint8), "depth": box(0.0, np.inf, (V, R, R, 1)),
            "intrinsics": box(-np.inf, np.inf, (V, 3, 3)), "extrinsics": box(-np.inf, np.inf, (V, 4, 4)),
            "particles": box(-np.inf, np.inf, (P, 3)),
            "goal_rgb": box(0, 255, (V, R, R, 3), np.uint8), "goal_depth": box(0.0, np.inf, (V, R, R, 1)),
            "goal_particles": box(-np.inf, np.inf, (P, 3)),
        })
        self._particles = self._initial.copy()
        self._light = self._default_light
        self._goal = None
        self._steps = 0

    # -- the "physics" ------------------------------------------------------------------------------------
    @staticmethod
    def _poke(particles: np.ndarray, action: np.ndarray) -> np.ndarray:
        out = poke(torch.from_numpy(np.asarray(particles, dtype=np.float64)),
                   torch.from_numpy(np.asarray(action, dtype=np.float64)))
        return out.numpy().astype(np.float32)

    def oracle_dynamics(self) -> nn.Module:
        """The true task as a batched, differentiable model for planners: see :class:`SyntheticPokeDynamics`."""
        return SyntheticPokeDynamics(len(self._initial))

    def one_step_model(self) -> nn.Module:
        """The true poke from the **current** state, with the interface of
        :meth:`deformnet_envs.env.DeformableEnv.one_step_model`: ``forward(observation (N, n), action (N, 2)) ->
        (observation, reward (N, 1))``, the reward ``-cost`` after each poke against the episode's goal; the
        observation is passed through unread (the state is the env's) and the env is left as it was."""
        if self._goal is None:
            raise RuntimeError("one_step_model: the env has no episode (call reset() first)")
        return _CurrentStateModel(self)

    def current_cost(self) -> float:
        """The task's cost (Chamfer distance, metres) of the current state against the episode's goal."""
        if self._goal is None:
            raise RuntimeError("current_cost: the env has no episode (call reset() first)")
        return self.goal_cost(self._particles, self._goal_name)

    def _make_goal(self, script):
        particles = self._initial.copy()
        for action in script:
            particles = self._poke(particles, np.asarray(action))
        rgb, depth = self._render(particles, self._default_light)
        return {"particles": particles, "rgb": rgb, "depth": depth}

    def _render(self, particles: np.ndarray, light: Light):
        shapes = [Sphere(tuple(map(float, c)), 0.6 * _SPACING, _COLOR) for c in particles]
        out = render_rgbd(shapes, self._K, self._T, self.resolution, self.resolution, light=light,
                          background=(0.35, 0.38, 0.4))
        return out["rgb"].numpy(), out["depth"].numpy().astype(np.float32)

    def goal_scripts(self) -> dict[str, list[list[float]]]:
        """Every goal's script: the normalised pokes that make it from the start state."""
        return {name: [list(a) for a in script] for name, script in _GOALS.items()}

    def split_goal_names(self, split: str) -> tuple[str, ...]:
        """Goal names of split ``"train"``, ``"test"`` or ``"all"``."""
        if split not in self._splits:
            raise ValueError(f"split: expected 'train', 'test' or 'all', got {split!r}")
        return self._splits[split]

    def goal_views(self, name: str) -> dict[str, np.ndarray]:
        """The goal's ``rgb``, ``depth``, ``particles`` and the cameras' ``intrinsics``/``extrinsics``."""
        if name not in self.goals:
            raise ValueError(f"goal: expected one of {sorted(self.goals)}, got {name!r}")
        g = self.goals[name]
        return {"rgb": g["rgb"].copy(), "depth": g["depth"].copy(), "particles": g["particles"].copy(),
                "intrinsics": self._K.numpy().copy(), "extrinsics": self._T.numpy().copy()}

    def goal_cost(self, particles, name: str) -> float:
        """The task's cost (Chamfer distance, metres) of ``particles (P, 3)`` against goal ``name``."""
        if name not in self.goals:
            raise ValueError(f"goal: expected one of {sorted(self.goals)}, got {name!r}")
        x = torch.as_tensor(np.asarray(particles, dtype=np.float32))
        return float(chamfer_distance(x, torch.from_numpy(self.goals[name]["particles"])))

    # -- gym API ------------------------------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = dict(options or {})
        name = options.pop("goal", None)
        if options:
            raise ValueError(f"options: unknown key(s) {sorted(options)}; expected only 'goal'")
        if name is None:
            name = self._goal_names[int(self.np_random.integers(len(self._goal_names)))]
        elif name not in self.goals:
            raise ValueError(f"options['goal']: expected one of {sorted(self.goals)}, got {name!r}")
        self._goal_name, self._goal = name, self.goals[name]
        self._particles = self._initial.copy()
        self._steps = 0
        if self.randomize_lighting:
            rng = self.np_random
            theta, phi = rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 1.2)
            self._light = Light(direction=(math.cos(theta) * math.cos(phi), math.sin(theta) * math.cos(phi),
                                           math.sin(phi)),
                                color=tuple(rng.uniform(0.7, 1.0, 3)), intensity=float(rng.uniform(0.6, 1.2)))
        else:
            self._light = self._default_light
        obs = self._observe()
        info = self._metrics()
        info.update(goal=name, unstable=False)
        return obs, info

    def step(self, action):
        if self._goal is None:
            raise RuntimeError("step() called before reset()")
        a = np.asarray(action.detach().cpu() if isinstance(action, torch.Tensor) else action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action: expected shape (2,) (x, y), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action: non-finite entries (NaN/inf) in {a.tolist()}")
        if (np.abs(a) > 1.0 + 1e-6).any():
            raise ValueError(f"action: entries outside the normalised range [-1, 1]: {a.tolist()}")
        self._particles = self._poke(self._particles, np.clip(a, -1, 1))
        self._steps += 1
        obs = self._observe()
        info = self._metrics()
        info.update(goal=self._goal_name, unstable=False)
        terminated = bool(info["success"])
        truncated = self._steps >= self.max_steps
        return obs, -float(info["chamfer_distance"]), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return np.concatenate(list(self._render(self._particles, self._light)[0]), axis=1)

    def _observe(self):
        rgb, depth = self._render(self._particles, self._light)
        g = self._goal
        return {"rgb": rgb, "depth": depth, "intrinsics": self._K.numpy().copy(),
                "extrinsics": self._T.numpy().copy(), "particles": self._particles.copy(),
                "goal_rgb": g["rgb"].copy(), "goal_depth": g["depth"].copy(),
                "goal_particles": g["particles"].copy()}

    def _metrics(self):
        x, y = torch.from_numpy(self._particles), torch.from_numpy(self._goal["particles"])
        m = {"chamfer_distance": float(chamfer_distance(x, y)), "earth_movers_distance": float(earth_movers_distance(x, y)),
             "soft_iou": float(soft_iou(x, y, _BOUNDS, 16)), "d2cd": float(d2cd(x, y))}
        m["cost"] = m["chamfer_distance"]
        m["success"] = m["chamfer_distance"] < self.success_threshold
        return m

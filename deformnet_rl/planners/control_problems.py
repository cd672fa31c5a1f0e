"""Analytic control problems as TorchRL model-based envs, for testing and benchmarking planners.

Each problem is a :class:`~torchrl.envs.model_based.ModelBasedEnvBase` with an empty batch size and a
bounded action spec, so every TorchRL MPC planner (``CEMPlanner``, ``MPPIPlanner``, :class:`ICEMPlanner`)
plans on it unchanged. The "world model" is the exact, differentiable dynamics and reward written in torch,
so planners that back-propagate through the model (the gradient step of :class:`ICEMPlanner`) can be
checked too. The model's tensors are ``nn.Parameter`` s on purpose: a planner must not leave gradients on
them.

Problems:

- :class:`LinearQuadraticEnv`: ``x' = A x + B u``, reward ``-(x'^T Q x' + u^T R u)``. Its box-constrained
  finite-horizon optimum is a bounded linear least-squares problem, solved exactly by
  :meth:`LinearQuadraticEnv.optimal_plan` (``scipy.optimize.lsq_linear``), so a planner's gap to the
  optimum is measurable.
- :class:`PointMassEnv`: a 2-D double integrator driven to the origin, a :class:`LinearQuadraticEnv`.
- :class:`PendulumSwingUpEnv`: the classic torque-limited swing-up (dynamics and cost of Gymnasium's
  ``Pendulum-v1``), nonlinear and needing to pump energy, so smooth (coloured) action sequences pay off.

All states live under the ``"observation"`` key, shape ``(*batch, state_dim)``; actions under
``"action"``, shape ``(*batch, action_dim)``; rewards under ``("next", "reward")``, shape ``(*batch, 1)``.
``reset()`` starts from the problem's initial state; ``reset(TensorDict(observation=x0, batch_size=...))``
starts from given (batched) states.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy.optimize import lsq_linear
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from deformnet_rl._validation import as_float_tensor, check_finite, check_last_dim

__all__ = ["AnalyticControlEnv", "LinearQuadraticEnv", "PointMassEnv", "PendulumSwingUpEnv"]


class AnalyticControlEnv(ModelBasedEnvBase):
    """A model-based env whose world model is a known ``(observation, action) -> (observation, reward)`` map.

    Args:
        dynamics (nn.Module): ``forward(observation (*B, n), action (*B, m)) -> (next_observation (*B, n),
            reward (*B, 1))``.
        initial_observation (Tensor): ``(n,)`` state that :meth:`reset` starts from.
        action_low (Tensor or float): ``(m,)`` lower action bound (broadcast from a scalar).
        action_high (Tensor or float): ``(m,)`` upper action bound, ``> action_low`` element-wise.
        action_dim (int): ``m``.
        device (str or torch.device, optional): defaults to ``"cpu"``.
    """

    def __init__(
        self,
        dynamics: nn.Module,
        initial_observation: torch.Tensor,
        action_low,
        action_high,
        action_dim: int,
        device="cpu",
    ):
        initial_observation = as_float_tensor(initial_observation, "initial_observation", torch.float32)
        if initial_observation.ndim != 1 or initial_observation.numel() == 0:
            raise ValueError(
                f"initial_observation: expected shape (state_dim,), got {tuple(initial_observation.shape)}"
            )
        check_finite(initial_observation, "initial_observation")
        low = as_float_tensor(action_low, "action_low", torch.float32).expand(action_dim).clone()
        high = as_float_tensor(action_high, "action_high", torch.float32).expand(action_dim).clone()
        check_finite(low, "action_low")
        check_finite(high, "action_high")
        if not bool((high > low).all()):
            raise ValueError(
                f"action_high must exceed action_low element-wise, got low={low.tolist()} high={high.tolist()}"
            )
        world_model = TensorDictModule(
            dynamics, in_keys=["observation", "action"], out_keys=["observation", "reward"]
        )
        super().__init__(world_model, device=device)
        n = initial_observation.shape[0]
        self.observation_spec = Composite(observation=Unbounded((n,), device=device))
        self.state_spec = Composite(observation=Unbounded((n,), device=device))
        self.action_spec = Bounded(low=low, high=high, shape=(action_dim,), device=device)
        self.reward_spec = Unbounded((1,), device=device)
        self.register_buffer("initial_observation", initial_observation.to(device))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch_size = tensordict.batch_size if tensordict is not None else self.batch_size
        if tensordict is not None and "observation" in tensordict.keys():
            obs = tensordict.get("observation")
            check_last_dim(obs, self.initial_observation.shape[0], "observation", "state_dim")
            obs = obs.clone()
        else:
            obs = self.initial_observation.expand(*batch_size, -1).clone()
        return TensorDict({"observation": obs}, batch_size=batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        # Deterministic dynamics: there is nothing to seed.
        return None


class _LinearQuadraticDynamics(nn.Module):
    def __init__(self, A: torch.Tensor, B: torch.Tensor, Q: torch.Tensor, R: torch.Tensor):
        super().__init__()
        # Parameters, not buffers: planners must leave their .grad untouched, and tests check that.
        self.A = nn.Parameter(A.clone())
        self.B = nn.Parameter(B.clone())
        self.Q = nn.Parameter(Q.clone())
        self.R = nn.Parameter(R.clone())

    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        nxt = observation @ self.A.T + action @ self.B.T
        cost = ((nxt @ self.Q) * nxt).sum(-1, keepdim=True) + ((action @ self.R) * action).sum(-1, keepdim=True)
        return nxt, -cost


def _square_matrix(x, name: str, n: int | None = None) -> torch.Tensor:
    t = as_float_tensor(x, name, torch.float32)
    if t.ndim != 2 or t.shape[0] != t.shape[1] or (n is not None and t.shape[0] != n):
        want = f"({n}, {n})" if n is not None else "(n, n)"
        raise ValueError(f"{name}: expected a square matrix of shape {want}, got {tuple(t.shape)}")
    check_finite(t, name)
    return t


class LinearQuadraticEnv(AnalyticControlEnv):
    """Linear system with quadratic cost and box-bounded actions; its optimum is known exactly.

    ``x_{t+1} = A x_t + B u_t``, reward ``r_t = -(x_{t+1}^T Q x_{t+1} + u_t^T R u_t)``,
    ``action_low <= u_t <= action_high``.

    Args:
        A (Tensor): ``(n, n)`` state matrix.
        B (Tensor): ``(n, m)`` input matrix.
        Q (Tensor): ``(n, n)`` symmetric positive semi-definite state cost.
        R (Tensor): ``(m, m)`` symmetric positive definite action cost.
        initial_observation (Tensor): ``(n,)`` start state.
        action_low, action_high (Tensor or float): ``(m,)`` bounds (asymmetric allowed).
        device: defaults to ``"cpu"``.

    Examples:
        >>> import torch
        >>> env = LinearQuadraticEnv(
        ...     A=torch.eye(2), B=torch.eye(2), Q=torch.eye(2), R=0.1 * torch.eye(2),
        ...     initial_observation=torch.tensor([1.0, -1.0]), action_low=-0.5, action_high=0.5)
        >>> actions, ret = env.optimal_plan(env.initial_observation, horizon=5)
        >>> actions.shape, round(float(ret), 3)
        (torch.Size([5, 2]), -0.596)
    """

    def __init__(self, A, B, Q, R, initial_observation, action_low, action_high, device="cpu"):
        A = _square_matrix(A, "A")
        n = A.shape[0]
        B = as_float_tensor(B, "B", torch.float32)
        if B.ndim != 2 or B.shape[0] != n:
            raise ValueError(f"B: expected shape ({n}, action_dim), got {tuple(B.shape)}")
        check_finite(B, "B")
        m = B.shape[1]
        Q = _square_matrix(Q, "Q", n)
        R = _square_matrix(R, "R", m)
        if not torch.allclose(Q, Q.T) or float(torch.linalg.eigvalsh(Q).min()) < -1e-8:
            raise ValueError("Q: expected a symmetric positive semi-definite matrix")
        if not torch.allclose(R, R.T) or float(torch.linalg.eigvalsh(R).min()) <= 0:
            raise ValueError("R: expected a symmetric positive definite matrix")
        super().__init__(
            _LinearQuadraticDynamics(A, B, Q, R), initial_observation, action_low, action_high, m, device
        )

    def optimal_plan(self, observation: torch.Tensor, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact box-constrained optimum over ``horizon`` steps from one state.

        The return is ``-||M u - c||^2`` for a stacked action vector ``u`` (states are linear in ``u``), so
        the optimum is a bounded linear least-squares problem; ``scipy.optimize.lsq_linear`` solves it to
        machine precision (float64), which a hand-written QP solver would only approximate.

        Args:
            observation (Tensor): ``(n,)`` start state.
            horizon (int): number of steps, ``>= 1``.

        Returns:
            ``(actions (horizon, m), return ())``: the optimal sequence and its (maximal) return.
        """
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: expected a positive int, got {horizon!r}")
        dyn = self.world_model.module
        A = dyn.A.detach().double().cpu().numpy()
        B = dyn.B.detach().double().cpu().numpy()
        Q = dyn.Q.detach().double().cpu().numpy()
        R = dyn.R.detach().double().cpu().numpy()
        x0 = as_float_tensor(observation, "observation").detach().double().cpu().numpy()
        n, m = B.shape
        if x0.shape != (n,):
            raise ValueError(f"observation: expected shape ({n},), got {x0.shape}")
        # Square-root factors: x^T Q x = ||Lq x||^2 (eigen-decomposition also handles semi-definite Q).
        w, V = np.linalg.eigh(Q)
        Lq = (V * np.sqrt(np.clip(w, 0, None))).T
        Lr = np.linalg.cholesky(R).T
        rows_x = np.zeros((horizon * n, horizon * m))
        c_x = np.zeros(horizon * n)
        powers = [np.eye(n)]
        for _ in range(horizon):
            powers.append(A @ powers[-1])
        for t in range(horizon):
            # x_{t+1} = A^{t+1} x0 + sum_{s<=t} A^{t-s} B u_s
            c_x[t * n : (t + 1) * n] = -(Lq @ powers[t + 1] @ x0)
            for s in range(t + 1):
                rows_x[t * n : (t + 1) * n, s * m : (s + 1) * m] = Lq @ powers[t - s] @ B
        rows_u = np.kron(np.eye(horizon), Lr)
        M = np.vstack([rows_x, rows_u])
        c = np.concatenate([c_x, np.zeros(horizon * m)])
        low = np.tile(self.action_spec.space.low.double().cpu().numpy(), horizon)
        high = np.tile(self.action_spec.space.high.double().cpu().numpy(), horizon)
        sol = lsq_linear(M, c, bounds=(low, high), method="bvls", tol=1e-12)
        u = sol.x
        ret = -float(np.sum((M @ u - c) ** 2))
        return torch.as_tensor(u.reshape(horizon, m), dtype=torch.float32), torch.tensor(ret)


class PointMassEnv(LinearQuadraticEnv):
    """2-D point mass (double integrator) pushed to the origin; state ``[px, py, vx, vy]``, action a force.

    Discretised with step ``dt`` (semi-implicit: ``v' = v + dt u``, ``p' = p + dt v'``, mass 1), reward
    ``-(|p'|^2 + velocity_cost |v'|^2 + action_cost |u|^2)``. A :class:`LinearQuadraticEnv`, so
    :meth:`optimal_plan` gives the exact optimum.

    Args:
        initial_observation (Tensor, optional): ``(4,)``, defaults to ``[1, -0.5, 0, 0]``.
        action_low, action_high (Tensor or float): ``(2,)`` force bounds; defaults ``-1`` and ``1``.
        dt (float): time step in seconds, defaults to ``0.1``.
        velocity_cost (float): defaults to ``0.1``.
        action_cost (float): defaults to ``0.01``.
        device: defaults to ``"cpu"``.

    Examples:
        >>> env = PointMassEnv(action_low=[-1.0, -0.2], action_high=[0.5, 1.0])
        >>> td = env.rollout(3)
        >>> td["next", "reward"].shape
        torch.Size([3, 1])
    """

    def __init__(
        self,
        initial_observation=None,
        action_low=-1.0,
        action_high=1.0,
        dt: float = 0.1,
        velocity_cost: float = 0.1,
        action_cost: float = 0.01,
        device="cpu",
    ):
        if not dt > 0:
            raise ValueError(f"dt: expected a positive time step, got {dt!r}")
        eye = torch.eye(2)
        zero = torch.zeros(2, 2)
        A = torch.cat([torch.cat([eye, dt * eye], 1), torch.cat([zero, eye], 1)], 0)
        B = torch.cat([dt * dt * eye, dt * eye], 0)
        Q = torch.block_diag(eye, velocity_cost * eye)
        R = action_cost * eye
        if initial_observation is None:
            initial_observation = torch.tensor([1.0, -0.5, 0.0, 0.0])
        super().__init__(A, B, Q, R, initial_observation, action_low, action_high, device)


class _PendulumDynamics(nn.Module):
    def __init__(self, max_speed: float, dt: float, g: float, m: float, length: float):
        super().__init__()
        # Parameters so that a planner leaking gradients into the model is caught by the tests.
        self.g = nn.Parameter(torch.tensor(g))
        self.m = nn.Parameter(torch.tensor(m))
        self.length = nn.Parameter(torch.tensor(length))
        self.max_speed = max_speed
        self.dt = dt

    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        th, thdot = observation[..., 0:1], observation[..., 1:2]
        # Gymnasium Pendulum-v1: cost on the current state and the applied torque.
        th_norm = torch.remainder(th + math.pi, 2 * math.pi) - math.pi
        cost = th_norm**2 + 0.1 * thdot**2 + 0.001 * action**2
        newthdot = thdot + (
            3 * self.g / (2 * self.length) * torch.sin(th) + 3.0 / (self.m * self.length**2) * action
        ) * self.dt
        newthdot = newthdot.clamp(-self.max_speed, self.max_speed)
        newth = th + newthdot * self.dt
        return torch.cat([newth, newthdot], -1), -cost


class PendulumSwingUpEnv(AnalyticControlEnv):
    """Torque-limited pendulum swing-up, the dynamics and cost of Gymnasium's ``Pendulum-v1``.

    State ``[theta, theta_dot]`` (``theta = 0`` upright), action a torque in ``[-max_torque, max_torque]``
    (or the asymmetric ``[action_low, action_high]``), reward ``-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)``
    with ``theta`` wrapped to ``[-pi, pi)``. From the default start (hanging down, at rest) the torque is too
    weak to lift the pendulum directly: a planner has to swing it.

    Args:
        initial_observation (Tensor, optional): ``(2,)``, defaults to ``[pi, 0]`` (hanging down).
        action_low (float, optional): defaults to ``-max_torque``.
        action_high (float, optional): defaults to ``max_torque``.
        max_torque (float): defaults to ``2.0`` (Gymnasium).
        dt (float): defaults to ``0.05`` (Gymnasium).
        device: defaults to ``"cpu"``.

    Examples:
        >>> env = PendulumSwingUpEnv()
        >>> env.rollout(4)["next", "observation"].shape
        torch.Size([4, 2])
    """

    def __init__(
        self,
        initial_observation=None,
        action_low: float | None = None,
        action_high: float | None = None,
        max_torque: float = 2.0,
        dt: float = 0.05,
        device="cpu",
    ):
        if not max_torque > 0:
            raise ValueError(f"max_torque: expected a positive torque, got {max_torque!r}")
        if initial_observation is None:
            initial_observation = torch.tensor([math.pi, 0.0])
        low = -max_torque if action_low is None else action_low
        high = max_torque if action_high is None else action_high
        dynamics = _PendulumDynamics(max_speed=8.0, dt=dt, g=10.0, m=1.0, length=1.0)
        super().__init__(dynamics, initial_observation, low, high, 1, device)

"""An MPC policy that plans on the true simulator instead of a learned model (the ``sim_oracle`` bound).

With the same planner as DeformNet but the true dynamics, its score separates what the learned model
loses from what the primitives and the planner can reach at all.
"""
from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from deformnet_rl.planners.control_problems import AnalyticControlEnv
from deformnet_rl.planners.icem import ICEMPlanner

__all__ = ["SimOraclePolicy"]


class SimOraclePolicy(TensorDictModuleBase):
    """iCEM on a known batched model of the task, fed with the privileged simulator state.

    Args:
        dynamics: ``forward(observation (*B, n), action (*B, m)) -> (next_observation, reward (*B, 1))``
            whose observation is ``cat(particles.flatten(), goal_particles.flatten())`` (e.g.
            ``deformnet_envs.synthetic_poke.SyntheticPokeDynamics``, or a Genesis task's
            ``DeformableEnv.one_step_model()``, which plans from the simulator's state, horizon 1 only:
            a model with ``max_horizon`` is checked against ``planning_horizon``).
        action_spec: the real env's bounded action spec ``(m,)``.
        planner_kwargs: :class:`~deformnet_rl.planners.ICEMPlanner` arguments (``planning_horizon``,
            ``optim_steps``, ``num_candidates``, ``top_k``, ...).
        particles_key, goal_particles_key: where the state and the goal are read.

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> class Reach(torch.nn.Module):  # particles move by the action; reward -distance to the goal
        ...     def forward(self, obs, action):
        ...         p, g = obs[..., :3] + torch.cat([action, torch.zeros_like(action[..., :1])], -1), obs[..., 3:]
        ...         return torch.cat([p, g], -1), -(p - g).norm(dim=-1, keepdim=True)
        >>> policy = SimOraclePolicy(Reach(), Bounded(-1.0, 1.0, shape=(2,)), planning_horizon=1, optim_steps=3,
        ...                          num_candidates=32, top_k=4, seed=0)
        >>> td = TensorDict(particles=torch.zeros(1, 3), goal_particles=torch.tensor([[0.5, -0.5, 0.0]]))
        >>> [round(a, 1) for a in policy(td)["action"].tolist()]
        [0.5, -0.5]
    """

    def __init__(self, dynamics: nn.Module, action_spec, *, particles_key: NestedKey = "particles",
                 goal_particles_key: NestedKey = "goal_particles", action_key: NestedKey = "action",
                 **planner_kwargs):
        super().__init__()
        horizon = planner_kwargs.get("planning_horizon")
        max_horizon = getattr(dynamics, "max_horizon", None)
        if max_horizon is not None and (horizon is None or horizon > max_horizon):
            raise ValueError(f"SimOraclePolicy: {type(dynamics).__name__} plans at most {max_horizon} step(s) ahead; "
                             f"got planning_horizon={horizon}")
        low, high = action_spec.space.low, action_spec.space.high
        self.dynamics = dynamics
        self._low, self._high = low, high
        self.planner_kwargs = planner_kwargs
        self.particles_key, self.goal_particles_key, self.action_key = particles_key, goal_particles_key, action_key
        self.in_keys = [particles_key, goal_particles_key]
        self.out_keys = [action_key]
        self._planner = None

    def _plan_env(self, n: int) -> ICEMPlanner:
        if self._planner is None or self._planner.env.initial_observation.shape[0] != n:
            env = AnalyticControlEnv(self.dynamics, torch.zeros(n), self._low, self._high, self._low.shape[-1])
            self._planner = ICEMPlanner(env, **self.planner_kwargs)
        return self._planner

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        particles = tensordict.get(self.particles_key, None)
        goal = tensordict.get(self.goal_particles_key, None)
        if particles is None or goal is None:
            raise ValueError(f"SimOraclePolicy: needs {self.particles_key!r} and {self.goal_particles_key!r} "
                             "(the privileged simulator state) in the tensordict")
        if tensordict.batch_dims:
            raise ValueError(f"SimOraclePolicy: plans one env at a time, got batch size {tuple(tensordict.batch_size)}")
        observation = torch.cat([particles.reshape(-1), goal.reshape(-1)]).float()
        planner = self._plan_env(observation.numel())
        action = planner(TensorDict({"observation": observation}, [])).get("action")
        tensordict.set(self.action_key, action.detach())
        return tensordict

"""Planning on several DeformNet world models at once: the return of a plan is the worst (or the mean) model's.

One RSSM trained on a few hundred transitions is confidently wrong where its data say little (docs/history.md,
"Does it learn?": on Push and Pile both of its heads expect first pushes to gain that raise the true cost). Models of the
same config trained on the same data from other seeds disagree there. :class:`DeformNetEnsembleLatentEnv` is a
``ModelBasedEnvBase`` over ``K`` such models, so any TorchRL planner (``CEMPlanner``, ``MPPIPlanner``,
:class:`~deformnet_rl.planners.ICEMPlanner`) ranks a candidate by the return every model predicts for it, reduced
by ``"min"`` (pessimistic: a plan counts only as much as its worst model says) or ``"mean"``.
:class:`DeformNetEnsembleMPCPolicy` runs it in a real environment: each model filters the observations with its
own posterior, and the stop gate asks every model.

The models are plain :class:`~deformnet_rl.world_model.DeformNetWorldModel` s; their latents travel concatenated
(``state`` ``(K * state_dim,)``, ``belief`` ``(K * belief_dim,)``), model ``k`` owning the ``k``-th slice.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import LazyStackedTensorDict, NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules.planners import MPCPlannerBase

from deformnet_rl._validation import check_finite
from deformnet_rl.planners.mpc import DeformNetMPCPolicy, predicted_gain
from deformnet_rl.world_model import DeformNetLatentEnv, DeformNetWorldModel, needs_generic_rollout

__all__ = ["DeformNetEnsembleLatentEnv", "DeformNetEnsembleMPCPolicy"]

_REDUCTIONS = ("min", "mean")
_LATENT_KEYS = ("state", "belief", "goal_embedding", "member_return")


def _check_models(world_models) -> list[DeformNetWorldModel]:
    models = list(world_models) if isinstance(world_models, (list, tuple, nn.ModuleList)) else None
    if not models:
        raise ValueError(f"world_models: expected a non-empty sequence of DeformNetWorldModel, got {world_models!r}")
    for k, model in enumerate(models):
        if not isinstance(model, DeformNetWorldModel):
            raise TypeError(f"world_models[{k}]: expected a DeformNetWorldModel, got {type(model).__name__}")
    sizes = {(m.state_dim, m.belief_dim, m.embedding_dim, m.goal_embedding_dim, m.action_dim) for m in models}
    if len(sizes) > 1:
        raise ValueError("world_models: every model must have the same sizes (state, belief, embedding, goal "
                         f"embedding, action), got {sorted(sizes)}")
    return models


def _reduce(returns: torch.Tensor, how: str) -> torch.Tensor:
    """``(K, *batch, 1)`` per-model returns -> ``(*batch, 1)``."""
    return returns.min(0).values if how == "min" else returns.mean(0)


class DeformNetEnsembleLatentEnv(ModelBasedEnvBase):
    """A ``ModelBasedEnvBase`` that steps ``K`` world models side by side and rewards their reduced return.

    Each model is stepped as :class:`~deformnet_rl.world_model.DeformNetLatentEnv` steps it, with its own reward
    under ``objective``. The env carries each model's return so far in ``member_return`` ``(K,)`` (zeros at the
    start of a plan: an input without it starts from zeros), and the reward of a step is the change of the
    reduced return: ``reduce_k R_k(t) - reduce_k R_k(t - 1)``. Rewards summed along a plan, as every TorchRL
    planner sums them, telescope to ``reduce_k R_k``: with ``"min"`` the worst model's summed reward, not the sum
    of each step's worst.

    Stateless and batch-unlocked like :class:`DeformNetLatentEnv`; rollouts are differentiable with respect to
    the actions (for the iCEM gradient step) and run on tensors.

    Args:
        world_models (sequence of DeformNetWorldModel): ``K >= 1`` models of the same sizes.
        action_spec (TensorSpec): the real environment's action spec, shape ``(A,)``.
        objective (str, optional): each model's reward, as for :class:`DeformNetLatentEnv`. Defaults to
            ``"embedding_distance"``.
        reduce (str, optional): ``"min"`` (default) or ``"mean"`` over the models' returns.
        device (torch.device, optional): defaults to ``"cpu"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import CEMPlanner
        >>> models = [DeformNetWorldModel(embedding_dim=6, action_dim=2, belief_dim=8, hidden_dim=16,
        ...                               num_categoricals=4, num_classes=4) for _ in range(3)]
        >>> env = DeformNetEnsembleLatentEnv(models, Bounded(-1.0, 1.0, shape=(2,)))
        >>> latent = TensorDict({"state": torch.zeros(3 * 16), "belief": torch.zeros(3 * 8),
        ...                      "goal_embedding": torch.zeros(6)}, [])
        >>> planner = CEMPlanner(env, planning_horizon=2, optim_steps=2, num_candidates=8, top_k=3)
        >>> planner(env.reset(latent))["action"].shape
        torch.Size([2])
    """

    def __init__(self, world_models: Sequence[DeformNetWorldModel], action_spec: TensorSpec, *,
                 objective: str = "embedding_distance", reduce: str = "min", device: torch.device | str = "cpu"):
        models = _check_models(world_models)
        if reduce not in _REDUCTIONS:
            raise ValueError(f"reduce: expected one of {_REDUCTIONS}, got {reduce!r}")
        # one latent env per model: its validation of the objective and the action spec, and its step
        self.members = [DeformNetLatentEnv(m, action_spec, objective=objective, device=device) for m in models]
        super().__init__(nn.ModuleList(models), device=device, batch_size=torch.Size([]))
        self.objective = objective
        self.reduce = reduce
        first = models[0]
        k = len(models)
        self.state_dim, self.belief_dim = first.state_dim, first.belief_dim
        latent = Composite(
            state=Unbounded((k * first.state_dim,), device=self.device),
            belief=Unbounded((k * first.belief_dim,), device=self.device),
            goal_embedding=Unbounded((first.goal_embedding_dim,), device=self.device),
            member_return=Unbounded((k,), device=self.device),
            device=self.device,
        )
        self.observation_spec = latent
        self.state_spec = latent.clone()
        self.action_spec = action_spec.clone().to(self.device)
        self.reward_spec = Unbounded((1,), device=self.device)

    @property
    def models(self) -> list[DeformNetWorldModel]:
        return [member.world_model for member in self.members]

    def _latent(self, tensordict: TensorDictBase | None, where: str):
        if tensordict is None:
            raise ValueError(f"{where}: needs a tensordict with the latent to plan from ('state', 'belief', "
                             "'goal_embedding'), got None")
        shape = tensordict.batch_size
        k = len(self.members)
        first = self.members[0].world_model
        returns = tensordict.get("member_return", None)
        if returns is None:
            returns = torch.zeros(*shape, k, device=self.device)
        values = []
        for key, value, size in (("state", tensordict.get("state", None), k * first.state_dim),
                                 ("belief", tensordict.get("belief", None), k * first.belief_dim),
                                 ("goal_embedding", tensordict.get("goal_embedding", None), first.goal_embedding_dim),
                                 ("member_return", returns, k)):
            if value is None:
                raise ValueError(f"{where}: the tensordict has no {key!r} entry; present keys are "
                                 f"{sorted(map(str, tensordict.keys(True, True)))}")
            if value.shape != (*shape, size):
                raise ValueError(f"{where}: {key}: expected shape {(*shape, size)} ({k} models), got "
                                 f"{tuple(value.shape)}")
            check_finite(value, f"{where}: {key}")
            values.append(value)
        return values

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        state, belief, goal, returns = self._latent(tensordict, "DeformNetEnsembleLatentEnv.reset")
        shape = tensordict.batch_size
        done = torch.zeros(*shape, 1, dtype=torch.bool, device=state.device)
        return TensorDict._new_unsafe({"state": state, "belief": belief, "goal_embedding": goal,
                                       "member_return": returns, "done": done, "terminated": done.clone()},
                                      batch_size=shape, device=self.device)

    def _imagine_step(self, state, belief, goal, returns, action):
        """Every model's step; the reduced return's change as the reward."""
        states, beliefs, rewards = [], [], []
        for member, s, b in zip(self.members, state.split(self.state_dim, -1), belief.split(self.belief_dim, -1),
                                strict=True):
            s, b, r = member._imagine_step(s, b, action, goal)
            states.append(s)
            beliefs.append(b)
            rewards.append(r)
        new_returns = returns + torch.cat(rewards, -1)
        reward = (_reduce(new_returns.movedim(-1, 0).unsqueeze(-1), self.reduce)
                  - _reduce(returns.movedim(-1, 0).unsqueeze(-1), self.reduce))
        return torch.cat(states, -1), torch.cat(beliefs, -1), new_returns, reward

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        action = self.members[0]._checked_action(tensordict.get("action", None), shape)
        state, belief, goal, returns = self._latent(tensordict, "DeformNetEnsembleLatentEnv.step")
        state, belief, returns, reward = self._imagine_step(state, belief, goal, returns, action)
        done = torch.zeros(*shape, 1, dtype=torch.bool, device=reward.device)
        return TensorDict._new_unsafe({"state": state, "belief": belief, "goal_embedding": goal,
                                       "member_return": returns, "reward": reward, "done": done,
                                       "terminated": done.clone()}, batch_size=shape, device=self.device)

    def _set_seed(self, seed: int | None) -> None:  # the models draw from torch's generator, as DeformNetLatentEnv
        return None

    def rollout(self, max_steps: int, policy=None, callback=None, *, auto_reset: bool = True,
                tensordict: TensorDictBase | None = None, break_when_any_done: bool | None = None,
                break_when_all_done: bool | None = None, **kwargs) -> TensorDictBase:
        """As :meth:`DeformNetLatentEnv.rollout`: a loop on tensors when given a policy and a starting tensordict
        and no other option, TorchRL's generic rollout otherwise."""
        if needs_generic_rollout(policy, tensordict, callback, kwargs):
            return super().rollout(max_steps, policy, callback, auto_reset=auto_reset, tensordict=tensordict,
                                   break_when_any_done=break_when_any_done,
                                   break_when_all_done=break_when_all_done, **kwargs)
        if max_steps < 1:
            raise ValueError(f"DeformNetEnsembleLatentEnv.rollout: max_steps must be >= 1, got {max_steps}")
        state, belief, goal, returns = self._latent(tensordict, "DeformNetEnsembleLatentEnv.rollout")
        shape = tensordict.batch_size
        new = TensorDict._new_unsafe
        steps = []
        for _ in range(max_steps):
            root = {"state": state, "belief": belief, "goal_embedding": goal, "member_return": returns}
            step_td = policy(new(dict(root), batch_size=shape, device=self.device))
            action = self.members[0]._checked_action(step_td.get("action", None), shape)
            state, belief, returns, reward = self._imagine_step(state, belief, goal, returns, action)
            flags = torch.zeros(4, *shape, 1, dtype=torch.bool, device=state.device)
            next_td = new({"state": state, "belief": belief, "goal_embedding": goal, "member_return": returns,
                           "reward": reward, "done": flags[0], "terminated": flags[1]}, batch_size=shape,
                          device=self.device)
            steps.append(new({**root, "action": action, "done": flags[2], "terminated": flags[3], "next": next_td},
                             batch_size=shape, device=self.device))
        out = LazyStackedTensorDict.lazy_stack(steps, len(shape), stack_dim_name="time")
        if kwargs.get("return_contiguous"):
            out = out.contiguous()
            out.refine_names(..., "time")
        return out


class DeformNetEnsembleMPCPolicy(DeformNetMPCPolicy):
    """:class:`~deformnet_rl.planners.DeformNetMPCPolicy` on a :class:`DeformNetEnsembleLatentEnv`.

    It acts as the one-model policy does (same keys, same stop gate, usable in a TorchRL collector), except that

    - each model filters the observations with its own posterior; ``state`` and ``belief`` carry the models'
      latents concatenated, and the planner also gets ``member_return`` (zeros);
    - ``predicted_gain`` (and ``predicted_gain_check`` with ``stop_check``) is every model's gain of the chosen
      action reduced as the env reduces returns (``"min"``: the gate acts only when every model expects
      progress under both heads); ``member_gains`` ``(*batch, K, 2)`` holds each model's two gains (the
      objective's, then the other head's; the second is NaN without ``stop_check``).

    Args:
        encoder (TensorDictModuleBase): as for ``DeformNetMPCPolicy``; shared by the models.
        planner (MPCPlannerBase): a planner over a :class:`DeformNetEnsembleLatentEnv`, whose models the policy
            filters with.
        **kwargs: ``DeformNetMPCPolicy``'s keyword arguments.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import CEMPlanner
        >>> models = [DeformNetWorldModel(embedding_dim=6, action_dim=2, belief_dim=8, hidden_dim=16,
        ...                               num_categoricals=4, num_classes=4) for _ in range(2)]
        >>> env = DeformNetEnsembleLatentEnv(models, Bounded(-1.0, 1.0, shape=(2,)))
        >>> planner = CEMPlanner(env, planning_horizon=2, optim_steps=2, num_candidates=8, top_k=3)
        >>> encoder = TensorDictModule(lambda pc: pc.mean(-2), in_keys=["point_cloud"], out_keys=["embedding"])
        >>> policy = DeformNetEnsembleMPCPolicy(encoder, planner, stop_margin=0.0, stop_check=True)
        >>> obs = TensorDict({"point_cloud": torch.rand(100, 6), "goal_point_cloud": torch.rand(100, 6)}, [])
        >>> out = policy(obs)
        >>> out["state"].shape, out["member_gains"].shape
        (torch.Size([32]), torch.Size([2, 2]))
    """

    def __init__(self, encoder: TensorDictModuleBase, planner: MPCPlannerBase, *,
                 goal_keys: dict | None = None, embedding_key: NestedKey = "embedding",
                 goal_embedding_key: NestedKey = "goal_embedding", action_key: NestedKey = "action", **kwargs):
        env = getattr(planner, "env", None)
        if not isinstance(env, DeformNetEnsembleLatentEnv):
            raise TypeError(f"planner: expected a planner over a DeformNetEnsembleLatentEnv, got one over "
                            f"{type(env).__name__}")
        models = env.models
        super().__init__(encoder, models[0], planner, goal_keys=goal_keys, embedding_key=embedding_key,
                         goal_embedding_key=goal_embedding_key, action_key=action_key, **kwargs)
        self.state_estimators = [m.state_estimator() for m in models]
        self._last_gains: dict[str, torch.Tensor] = {}
        if self.stop_margin is not None:
            self.out_keys += ["member_gains"]

    @property
    def models(self) -> list[DeformNetWorldModel]:
        """The planner's env's models, in the order of the latent's slices."""
        return self.planner.env.models

    def _latent_sizes(self) -> tuple[int, int]:
        k = len(self.models)
        return k * self.world_model.state_dim, k * self.world_model.belief_dim

    def _estimate(self, latent: dict, embedding: torch.Tensor, is_init: torch.Tensor, shape: torch.Size):
        states, beliefs = [], []
        s_dim, b_dim = self.world_model.state_dim, self.world_model.belief_dim
        for key, size in zip(("state", "belief"), self._latent_sizes(), strict=True):
            if latent[key].shape[-1] != size:
                raise ValueError(f"DeformNetEnsembleMPCPolicy: the carried {key!r} has {latent[key].shape[-1]} "
                                 f"entries, {len(self.models)} models carry {size}; build the env's primer with this "
                                 "policy's make_tensordict_primer()")
        for k, estimator in enumerate(self.state_estimators):
            own = {"state": latent["state"][..., k * s_dim:(k + 1) * s_dim],
                   "belief": latent["belief"][..., k * b_dim:(k + 1) * b_dim],
                   "previous_action": latent["previous_action"]}
            estimate = estimator(TensorDict({**own, "embedding": embedding, "is_init": is_init}, shape,
                                            device=embedding.device))
            states.append(estimate.get("state"))
            beliefs.append(estimate.get("belief"))
        return torch.cat(states, -1), torch.cat(beliefs, -1)

    def _planning_extras(self, shape: torch.Size, embedding: torch.Tensor) -> dict:
        return {"member_return": embedding.new_zeros(*shape, len(self.models))}

    def member_gains(self, state, belief, goal, action, embedding, is_init, objective: str) -> torch.Tensor:
        """``(*batch, K)``: each model's gain of ``action`` under ``objective``."""
        gains = [predicted_gain(m, s, b, goal, action, embedding, is_init, objective=objective,
                                particles=self.gain_particles, gain_start=self.gain_start)
                 for m, s, b in zip(self.models, state.split(self.world_model.state_dim, -1),
                                    belief.split(self.world_model.belief_dim, -1), strict=True)]
        return torch.cat(gains, -1)

    @torch.no_grad()
    def predicted_gain(self, state, belief, goal, action, embedding, is_init, *, objective: str | None = None):
        """The models' gains reduced as the planner's env reduces their returns, ``(*batch, 1)``."""
        objective = self.planner.env.objective if objective is None else objective
        gains = self.member_gains(state, belief, goal, action, embedding, is_init, objective)
        self._last_gains[objective] = gains  # forward writes them as member_gains
        return _reduce(gains.movedim(-1, 0).unsqueeze(-1), self.planner.env.reduce)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._last_gains = {}
        tensordict = super().forward(tensordict)
        if self.stop_margin is not None:
            own = self._last_gains[self.planner.env.objective]
            other = self._last_gains.get(self.check_objective, torch.full_like(own, float("nan")))
            tensordict.set("member_gains", torch.stack([own, other], -1))
        return tensordict

"""Deterministic latent dynamics: an ensemble of MLPs from ``(e_t, a_t)`` to ``e_{t+1}`` (NeRF-dy's model).

NeRF-dy (Li et al. 2021, the paper's baseline) learns a deterministic MLP forward model in the latent of
a NeRF-supervised encoder. This module is that model, with two choices of this project, both measured
on SyntheticPoke (README, "Does it learn?"): the action enters through NeRF's positional encoding (the
poke position matters at a finer scale than a raw coordinate gives an MLP) and ``members`` MLPs of
different initialisations are averaged (an ensemble of 5 predicted the next embedding with 10% less
error than one member). ``members=1`` is NeRF-dy's single model. The MLP predicts the change
``e_{t+1} - e_t`` (``residual=True``).

It plugs into the same places as :class:`~deformnet_rl.world_model.DeformNetWorldModel`:
:class:`LatentDynamicsLoss` trains it (open-loop over the sampled slice, as NeRF-dy trains its model over
several steps), :class:`LatentDynamicsEnv` is the ``ModelBasedEnvBase`` every TorchRL planner plans on, and
:class:`LatentMPCPolicy` acts with it in a real environment.
"""
from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules.planners import MPCPlannerBase
from torchrl.objectives import LossModule

from deformnet_rl._validation import check_finite
from deformnet_rl.modules.nerf import PositionalEncoding
from deformnet_rl.planners.mpc import _goal_key, check_gate_arguments, encode_observation_and_goal, other_head
from deformnet_rl.world_model import check_action_spec

__all__ = ["EnsembleLinear", "LatentDynamicsEnsemble", "LatentDynamicsEnv", "LatentDynamicsLoss", "LatentMPCPolicy"]

_OBJECTIVES = ("embedding_distance", "sum", "terminal")


class EnsembleLinear(nn.Module):
    """``K`` independent linear maps applied in one batched matmul: ``(K, N, in) -> (K, N, out)``.

    Written here because neither torch nor TorchRL ships an ensemble layer (mbrl-lib's
    ``EnsembleLinearLayer`` is the same idea); one ``baddbmm`` is several times faster than ``K``
    ``nn.Linear`` calls for the small widths of a latent model. Each member is initialised like
    ``nn.Linear`` (uniform in ``±1/sqrt(in)``).
    """

    def __init__(self, members: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class LatentDynamicsEnsemble(nn.Module):
    """``e^_{t+1} = e_t + mean_k f_k([e_t, gamma(a_t)])`` and a goal-conditioned reward head ``r^(e, e_g)``.

    Args:
        embedding_dim (int): size of ``e_t`` (the encoder's embedding the dynamics models).
        action_dim (int): size of the flat action.
        goal_embedding_dim (int, optional): size of ``e_g``; defaults to ``embedding_dim``.
        members (int, optional): MLPs in the ensemble. Defaults to 5 (1: NeRF-dy's single model).
        hidden_dim (int, optional): width of each MLP. Defaults to 512.
        depth (int, optional): hidden layers of each MLP. Defaults to 3.
        action_frequencies (int, optional): octaves of the action's positional encoding (0: raw).
            Defaults to 3.
        residual (bool, optional): predict the change of the embedding. Defaults to True.
        reward_hidden_dim (int, optional): width of the reward head (2 hidden layers). Defaults to 200.

    The reward head reads ``[e, e_g, e - e_g, (e - e_g)^2]`` (as DeformNet's head with ``reward_compare``)
    and predicts the negative task cost of the state ``e`` against the goal ``e_g``.

    Examples:
        >>> import torch
        >>> model = LatentDynamicsEnsemble(embedding_dim=6, action_dim=2, members=3, hidden_dim=16, depth=2)
        >>> e, a = torch.randn(4, 6), torch.rand(4, 2)
        >>> model(e, a).shape, model.member_predictions(e, a).shape
        (torch.Size([4, 6]), torch.Size([3, 4, 6]))
        >>> model.open_loop(e, torch.rand(4, 5, 2)).shape
        torch.Size([4, 5, 6])
        >>> model.reward(e, torch.randn(4, 6)).shape
        torch.Size([4, 1])
    """

    def __init__(self, embedding_dim: int, action_dim: int, *, goal_embedding_dim: int | None = None,
                 members: int = 5, hidden_dim: int = 512, depth: int = 3, action_frequencies: int = 3,
                 residual: bool = True, reward_hidden_dim: int = 200):
        super().__init__()
        for name, value in (("embedding_dim", embedding_dim), ("action_dim", action_dim), ("members", members),
                            ("hidden_dim", hidden_dim), ("depth", depth), ("reward_hidden_dim", reward_hidden_dim)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        self.embedding_dim, self.action_dim, self.members = embedding_dim, action_dim, members
        self.goal_embedding_dim = embedding_dim if goal_embedding_dim is None else int(goal_embedding_dim)
        if self.goal_embedding_dim != embedding_dim:
            raise ValueError(f"goal_embedding_dim: the reward head compares e with e_g, so they must have one size; "
                             f"got {self.goal_embedding_dim} and {embedding_dim}")
        self.residual = bool(residual)
        self.action_encoding = PositionalEncoding(action_frequencies)
        layers: list[nn.Module] = []
        width = embedding_dim + self.action_encoding.output_dim(action_dim)
        for _ in range(depth):
            layers += [EnsembleLinear(members, width, hidden_dim), nn.SiLU()]
            width = hidden_dim
        layers.append(EnsembleLinear(members, width, embedding_dim))
        self.net = nn.Sequential(*layers)
        self.reward_predictor = nn.Sequential(
            nn.Linear(4 * embedding_dim, reward_hidden_dim), nn.SiLU(),
            nn.Linear(reward_hidden_dim, reward_hidden_dim), nn.SiLU(),
            nn.Linear(reward_hidden_dim, 1),
        )

    def member_predictions(self, embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Every member's next embedding: ``(..., E), (..., A) -> (K, ..., E)``."""
        batch = embedding.shape[:-1]
        flat = embedding.reshape(1, -1, self.embedding_dim).expand(self.members, -1, -1)
        out = self.step_members(flat, action.reshape(-1, action.shape[-1]))
        return out.reshape(self.members, *batch, self.embedding_dim)

    def step_members(self, embeddings: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Member ``k``'s next embedding from its own ``embeddings[k]``: ``(K, N, E), (N, A) -> (K, N, E)``
        (each member rolling out its own predictions, as :class:`LatentDynamicsLoss` trains them)."""
        encoded = self.action_encoding(action.to(embeddings.dtype)).expand(self.members, -1, -1)
        out = self.net(torch.cat([embeddings, encoded], dim=-1))
        return out + embeddings if self.residual else out

    def forward(self, embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The ensemble's next embedding (the members' mean): ``(..., E), (..., A) -> (..., E)``."""
        return self.member_predictions(embedding, action).mean(0)

    def predict(self, embedding: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, disagreement)``: the members' mean next embedding ``(..., E)`` and their spread ``(..., 1)``,
        the root of their summed per-dimension variance (population variance over the members; 0 for one
        member): the length of a typical member's deviation from the mean, in embedding units."""
        members = self.member_predictions(embedding, action)
        spread = members.var(0, unbiased=False).sum(-1, keepdim=True).sqrt()
        return members.mean(0), spread

    def open_loop(self, embedding: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Predicted embeddings after each of ``actions (B, H, A)`` from ``embedding (B, E)``: ``(B, H, E)``,
        the ensemble mean fed back at every step (as :class:`LatentDynamicsEnv` plans)."""
        out = []
        for t in range(actions.shape[-2]):
            embedding = self(embedding, actions[..., t, :])
            out.append(embedding)
        return torch.stack(out, dim=-2)

    def reward(self, embedding: torch.Tensor, goal_embedding: torch.Tensor) -> torch.Tensor:
        """Predicted reward (negative cost) of the state ``embedding`` against ``goal_embedding``: ``(..., 1)``."""
        diff = embedding - goal_embedding
        return self.reward_predictor(torch.cat([embedding, goal_embedding, diff, diff * diff], dim=-1))


class LatentDynamicsLoss(LossModule):
    """Trains :class:`LatentDynamicsEnsemble` on ``(batch, time)`` slices of embedded transitions.

    ``loss_embedding`` is the squared error of the next embedding summed over its entries, averaged over
    members, steps and the batch, half from one-step predictions (from each observed ``e_t``) and half
    from each member's open-loop rollout over the slice (from the slice's first embedding under its
    actions, restarted where ``is_init`` is set): the multi-step error is what a planner with a horizon
    above 1 meets. ``loss_reward`` is ``0.5 (r^ - r)^2`` of the reward head on the observed next embedding
    against the batch's ``goal_embedding`` (the goals the recipe relabels). ``embedding_mse`` (one-step,
    per sequence) and ``reward_mae`` are reported.

    Input keys: ``embedding``, ``action``, ``("next", "embedding")``, ``goal_embedding``,
    ``("next", "reward")``, optional ``is_init``; a flat ``(B * T,)`` batch is reshaped with ``slice_len``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = LatentDynamicsEnsemble(embedding_dim=6, action_dim=2, members=2, hidden_dim=16, depth=1)
        >>> batch = TensorDict({"embedding": torch.randn(3, 4, 6), "action": torch.rand(3, 4, 2),
        ...                     "goal_embedding": torch.randn(3, 4, 6),
        ...                     "next": {"embedding": torch.randn(3, 4, 6), "reward": -torch.rand(3, 4, 1)}}, [3, 4])
        >>> sorted(LatentDynamicsLoss(model)(batch).keys())
        ['embedding_mse', 'loss_embedding', 'loss_reward', 'reward_mae']
    """

    def __init__(self, model: LatentDynamicsEnsemble, *, lambda_embedding: float = 1.0, lambda_reward: float = 1.0,
                 slice_len: int | None = None):
        super().__init__()
        if not isinstance(model, LatentDynamicsEnsemble):
            raise TypeError(f"model: expected a LatentDynamicsEnsemble, got {type(model).__name__}")
        for name, value in (("lambda_embedding", lambda_embedding), ("lambda_reward", lambda_reward)):
            if value < 0:
                raise ValueError(f"{name}: expected a value >= 0, got {value}")
        self.model = model
        self.lambda_embedding, self.lambda_reward = float(lambda_embedding), float(lambda_reward)
        self.slice_len = slice_len

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim == 1 and self.slice_len is not None:
            tensordict = tensordict.reshape(-1, self.slice_len)
        if tensordict.ndim != 2:
            raise ValueError(f"LatentDynamicsLoss: expected a (batch, time) tensordict, got batch size "
                             f"{tuple(tensordict.batch_size)} (pass slice_len for a flat SliceSampler batch)")
        values = {}
        for key in ("embedding", "action", ("next", "embedding"), "goal_embedding", ("next", "reward")):
            value = tensordict.get(key, None)
            if value is None:
                raise ValueError(f"LatentDynamicsLoss: the batch has no {key!r} entry")
            check_finite(value, f"LatentDynamicsLoss: {key!r}")
            values[key] = value.float()
        embedding, action, target = values["embedding"], values["action"], values[("next", "embedding")]
        model = self.model
        one_step = model.member_predictions(embedding, action)  # (K, B, T, E)
        one_step_error = (one_step - target).pow(2).sum(-1)  # (K, B, T)
        is_init = tensordict.get("is_init", None)
        T = embedding.shape[1]
        current = embedding[:, 0].expand(model.members, -1, -1)  # (K, B, E)
        open_loop_errors = []
        for t in range(T):
            if t > 0 and is_init is not None:
                restart = is_init[:, t].reshape(1, -1, 1).to(torch.bool)
                current = torch.where(restart, embedding[:, t], current)
            # member k rolls its own predictions: the members stay independent models
            current = model.step_members(current, action[:, t])
            open_loop_errors.append((current - target[:, t]).pow(2).sum(-1))
        open_loop_error = torch.stack(open_loop_errors, dim=-1)  # (K, B, T)
        reward_error = model.reward(target, values["goal_embedding"]) - values[("next", "reward")]
        return TensorDict({
            "loss_embedding": self.lambda_embedding * 0.5 * (one_step_error.mean() + open_loop_error.mean()),
            "loss_reward": self.lambda_reward * 0.5 * reward_error.pow(2).mean(),
            "embedding_mse": one_step_error.detach().mean(),
            "reward_mae": reward_error.detach().abs().mean(),
        }, [])


class LatentDynamicsEnv(ModelBasedEnvBase):
    """A ``ModelBasedEnvBase`` whose state is the embedding, stepped by :class:`LatentDynamicsEnsemble`.

    Stateless and batch-unlocked, like :class:`~deformnet_rl.world_model.DeformNetLatentEnv`: the
    observation and state are ``embedding (E,)`` and ``goal_embedding (E,)`` (carried unchanged); the
    action spec is the real env's; the model never signals ``done``; reset returns the input's latent.

    Args:
        model (LatentDynamicsEnsemble): the trained model.
        action_spec (TensorSpec): the real environment's action spec ``(A,)``.
        objective (str, optional): the reward of a step: ``"embedding_distance"`` (default; minus the
            distance of the predicted embedding to the goal's), ``"sum"`` (the reward head on the
            predicted embedding) or ``"terminal"`` (the change of the reward head's prediction, so the
            summed rewards are the final state's predicted reward minus a constant: eq. (1)).
        disagreement_penalty (float, optional): ``lambda >= 0``; each step's reward is lowered by ``lambda``
            times the members' disagreement on that step (:meth:`LatentDynamicsEnsemble.predict`), so the planner
            prefers actions whose outcome the members agree on: MOPO's uncertainty penalty (Yu et al. 2020) in
            the objective's unit. Needs ``members >= 2``. Defaults to 0 (off: the members' mean alone).
        device: defaults to ``"cpu"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import CEMPlanner
        >>> model = LatentDynamicsEnsemble(embedding_dim=6, action_dim=2, members=2, hidden_dim=16, depth=1)
        >>> env = LatentDynamicsEnv(model, Bounded(-1.0, 1.0, shape=(2,)))
        >>> planner = CEMPlanner(env, planning_horizon=2, optim_steps=2, num_candidates=8, top_k=3)
        >>> planner(TensorDict(embedding=torch.zeros(6), goal_embedding=torch.ones(6)))["action"].shape
        torch.Size([2])
    """

    def __init__(self, model: LatentDynamicsEnsemble, action_spec: TensorSpec, *, objective: str = "embedding_distance",
                 disagreement_penalty: float = 0.0, device: torch.device | str = "cpu"):
        if not isinstance(model, LatentDynamicsEnsemble):
            raise TypeError(f"model: expected a LatentDynamicsEnsemble, got {type(model).__name__}")
        if objective not in _OBJECTIVES:
            raise ValueError(f"objective: expected one of {_OBJECTIVES}, got {objective!r}")
        if isinstance(disagreement_penalty, bool) or not isinstance(disagreement_penalty, (int, float)) or not (
                math.isfinite(disagreement_penalty) and disagreement_penalty >= 0):
            raise ValueError(f"disagreement_penalty: expected a finite number >= 0, got {disagreement_penalty!r}")
        if disagreement_penalty > 0 and model.members < 2:
            raise ValueError(f"disagreement_penalty={disagreement_penalty}: the penalty is the members' disagreement, "
                             "and a 1-member model has none; use members >= 2 or a penalty of 0")
        check_action_spec(action_spec, model.action_dim)
        super().__init__(model, device=device, batch_size=torch.Size([]))
        self.objective = objective
        self.disagreement_penalty = float(disagreement_penalty)
        latent = Composite(embedding=Unbounded((model.embedding_dim,), device=self.device),
                           goal_embedding=Unbounded((model.goal_embedding_dim,), device=self.device),
                           device=self.device)
        self.observation_spec = latent
        self.state_spec = latent.clone()
        self.action_spec = action_spec.clone().to(self.device)
        self.reward_spec = Unbounded((1,), device=self.device)

    def _latent(self, tensordict: TensorDictBase | None, where: str) -> tuple[torch.Tensor, torch.Tensor]:
        if tensordict is None:
            raise ValueError(f"{where}: needs a tensordict with 'embedding' and 'goal_embedding', got None")
        out = []
        for key, size in (("embedding", self.world_model.embedding_dim),
                          ("goal_embedding", self.world_model.goal_embedding_dim)):
            value = tensordict.get(key, None)
            if value is None:
                raise ValueError(f"{where}: the tensordict has no {key!r} entry")
            if value.shape != (*tensordict.batch_size, size):
                raise ValueError(f"{where}: {key}: expected shape {(*tensordict.batch_size, size)}, "
                                 f"got {tuple(value.shape)}")
            check_finite(value, f"{where}: {key}")
            out.append(value)
        return out[0], out[1]

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        embedding, goal = self._latent(tensordict, "LatentDynamicsEnv.reset")
        done = torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool, device=embedding.device)
        return TensorDict({"embedding": embedding, "goal_embedding": goal, "done": done, "terminated": done.clone()},
                          tensordict.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        embedding, goal = self._latent(tensordict, "LatentDynamicsEnv.step")
        action = tensordict.get("action", None)
        if action is None:
            raise ValueError("LatentDynamicsEnv.step: the tensordict has no 'action' entry")
        check_finite(action, "LatentDynamicsEnv.step: action")
        nxt, reward = self.predict_step(embedding, goal, action)
        done = torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool, device=nxt.device)
        return TensorDict({"embedding": nxt, "goal_embedding": goal, "reward": reward, "done": done,
                           "terminated": done.clone()}, tensordict.batch_size, device=self.device)

    def predict_step(self, embedding: torch.Tensor, goal: torch.Tensor, action: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(next embedding, reward)`` of one step under the objective, with the disagreement penalty."""
        model = self.world_model
        if self.disagreement_penalty > 0:
            nxt, spread = model.predict(embedding, action)
        else:
            nxt, spread = model(embedding, action), None
        if self.objective == "embedding_distance":
            reward = -(nxt - goal).norm(dim=-1, keepdim=True)
        else:
            reward = model.reward(nxt, goal)
            if self.objective == "terminal":
                reward = reward - model.reward(embedding, goal)
        if spread is not None:
            reward = reward - self.disagreement_penalty * spread
        return nxt, reward

    def _set_seed(self, seed: int | None) -> None:  # deterministic model: nothing to seed
        return None


class LatentMPCPolicy(TensorDictModuleBase):
    """MPC with a latent model whose state is the embedding itself (no filter): encode, plan, act.

    At every real step it encodes the observation and the goal observation (``goal_`` + each encoder
    in-key, or a ``goal_embedding`` entry when there is no goal observation) and hands ``embedding``,
    ``goal_embedding`` and ``is_init`` (for warm-started planners) to ``planner``, any TorchRL
    ``MPCPlannerBase`` over a :class:`LatentDynamicsEnv`. Writes ``embedding``, ``goal_embedding`` and
    ``action``.

    The stop gate is :class:`~deformnet_rl.planners.DeformNetMPCPolicy`'s, on this model: with ``stop_margin`` it
    writes ``predicted_gain`` ``(*batch, 1)``, the chosen action's predicted gain under the planner env's objective
    (embedding distance: ``|e_t - g| - |f(e_t, a) - g|`` with ``f`` the ensemble's mean next embedding; ``"sum"``
    and ``"terminal"``: ``r(f(e_t, a), g) - r(e_t, g)`` of the reward head; minus the env's disagreement penalty
    on that step, the gain the planner maximised), and ``stop = predicted_gain <=
    stop_margin`` (``-inf`` logs the gain and never stops); with ``stop_check`` also ``predicted_gain_check``, the
    other head's gain, and ``stop`` when either is ``<=`` its margin (0 for the check). The model is deterministic,
    so the gain is one evaluation, with no prior samples to average.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import CEMPlanner
        >>> model = LatentDynamicsEnsemble(embedding_dim=6, action_dim=2, members=2, hidden_dim=16, depth=1)
        >>> planner = CEMPlanner(LatentDynamicsEnv(model, Bounded(-1.0, 1.0, shape=(2,))), planning_horizon=2,
        ...                      optim_steps=2, num_candidates=8, top_k=3)
        >>> encoder = TensorDictModule(lambda pc: pc.mean(-2), in_keys=["point_cloud"], out_keys=["embedding"])
        >>> policy = LatentMPCPolicy(encoder, planner)
        >>> obs = TensorDict({"point_cloud": torch.rand(100, 6), "goal_point_cloud": torch.rand(100, 6)}, [])
        >>> policy(obs)["action"].shape
        torch.Size([2])
    """

    def __init__(self, encoder: TensorDictModuleBase, planner: MPCPlannerBase, *,
                 embedding_key: NestedKey = "embedding", goal_embedding_key: NestedKey = "goal_embedding",
                 action_key: NestedKey = "action", stop_margin: float | None = None, stop_check: bool = False):
        super().__init__()
        if not isinstance(encoder, TensorDictModuleBase):
            raise TypeError(f"encoder: expected a TensorDictModuleBase, got {type(encoder).__name__}")
        if not isinstance(planner, MPCPlannerBase) or not isinstance(planner.env, LatentDynamicsEnv):
            raise TypeError("planner: expected a torchrl MPCPlannerBase over a LatentDynamicsEnv, got "
                            f"{type(planner).__name__} over {type(getattr(planner, 'env', None)).__name__}")
        check_gate_arguments(stop_margin, stop_check)
        self.encoder, self.planner = encoder, planner
        self.stop_margin = None if stop_margin is None else float(stop_margin)
        self.stop_check = stop_check
        self.embedding_key, self.goal_embedding_key, self.action_key = embedding_key, goal_embedding_key, action_key
        keys = list(encoder.in_keys)
        self.goal_keys = {key: _goal_key(key) for key in keys}
        self.in_keys = [*keys, *self.goal_keys.values(), "is_init"]
        self.out_keys = [embedding_key, goal_embedding_key, action_key]
        if self.stop_margin is not None:
            self.out_keys += ["predicted_gain", "stop"]
        if stop_check:
            self.out_keys += ["predicted_gain_check"]

    @torch.no_grad()
    def predicted_gain(self, embedding: torch.Tensor, goal: torch.Tensor, action: torch.Tensor, *,
                       objective: str | None = None) -> torch.Tensor:
        """``(*batch, 1)``: how much closer to ``goal`` the model predicts ``action`` brings ``embedding``, under
        ``objective`` (default: the planner env's, less its disagreement penalty; another objective, the check's,
        is not penalised: the penalty is in the planner's unit; see the class docstring)."""
        env = self.planner.env
        model = env.world_model
        if objective is None or objective == env.objective:
            # the planner's own step reward (penalised as it planned), turned into a gain over staying
            _, reward = env.predict_step(embedding, goal, action)
            if env.objective == "embedding_distance":
                return reward + (embedding - goal).norm(dim=-1, keepdim=True)
            return reward if env.objective == "terminal" else reward - model.reward(embedding, goal)
        after = model(embedding, action)
        if objective == "embedding_distance":
            return (embedding - goal).norm(dim=-1, keepdim=True) - (after - goal).norm(dim=-1, keepdim=True)
        return model.reward(after, goal) - model.reward(embedding, goal)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            embedding, goal = encode_observation_and_goal(self.encoder, tensordict, self.goal_keys, self.embedding_key,
                                                          self.goal_embedding_key, "LatentMPCPolicy")
        shape = tensordict.batch_size
        plan_from = TensorDict({"embedding": embedding, "goal_embedding": goal}, shape, device=embedding.device)
        is_init = tensordict.get("is_init", None)
        if is_init is not None:
            plan_from.set("is_init", is_init)
        action = self.planner(plan_from).get(self.planner.out_keys[0]).detach()
        tensordict.set(self.embedding_key, embedding)
        tensordict.set(self.goal_embedding_key, goal)
        tensordict.set(self.action_key, action)
        if self.stop_margin is not None:
            gain = self.predicted_gain(embedding, goal, action)
            tensordict.set("predicted_gain", gain)
            stop = gain <= self.stop_margin
            if self.stop_check:
                check = self.predicted_gain(embedding, goal, action, objective=other_head(self.planner.env.objective))
                tensordict.set("predicted_gain_check", check)
                if self.stop_margin != float("-inf"):  # -inf: both gains logged, never stops
                    stop = stop | (check <= 0)
            tensordict.set("stop", stop)
        return tensordict

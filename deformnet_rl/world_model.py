"""DeformNet's RSSM world model and the latent environment planners run on.

:class:`DeformNetWorldModel` groups the RSSM parts of eq. (3) and runs them
over sequences: :meth:`~DeformNetWorldModel.observe` filters a ``(batch, time)``
slice with the representation model (training, state estimation) and
:meth:`~DeformNetWorldModel.imagine` rolls the transition predictor open loop.

:class:`DeformNetLatentEnv` exposes one prior transition plus the
goal-conditioned reward head as a TorchRL
:class:`~torchrl.envs.model_based.ModelBasedEnvBase`, so that TorchRL's
``CEMPlanner`` / ``MPPIPlanner`` and DeformNet's ``ICEMPlanner`` plan on it
unchanged.

Sequence layout (the TorchRL convention, one row per transition): row ``t``
holds the embedding ``e_t`` under ``"embedding"``, the action ``a_t`` taken
after it under ``"action"``, and ``e_{t+1}`` / ``r_{t+1}`` under
``("next", "embedding")`` / ``("next", "reward")``. The latent of row ``t``
(``"state"`` ``z_t``, ``"belief"`` ``h_t``) is the posterior given ``e_t``;
``("next", ...)`` holds the latent of ``e_{t+1}`` and the prior that predicted it.
"""
from __future__ import annotations

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import RSSMStateEstimatorV3

from deformnet_rl._validation import check_finite
from deformnet_rl.modules.rssm import (
    CategoricalRSSMPrior,
    EmbeddingPredictor,
    GoalConditionedRewardPredictor,
    RSSMPosteriorV3,
)

__all__ = ["DeformNetWorldModel", "DeformNetLatentEnv"]


def _require(tensordict: TensorDictBase, key, where: str) -> torch.Tensor:
    value = tensordict.get(key, None)
    if value is None:
        raise ValueError(
            f"{where}: the tensordict has no {key!r} entry; present keys are "
            f"{sorted(map(str, tensordict.keys(True, True)))}"
        )
    if not isinstance(value, torch.Tensor) or not value.is_floating_point():
        raise TypeError(f"{where}: {key!r} must be a floating point tensor, got {getattr(value, 'dtype', type(value))}")
    return value


def _check_shape(value: torch.Tensor, batch_shape: torch.Size, size: int, name: str) -> None:
    if value.shape != (*batch_shape, size):
        raise ValueError(f"{name}: expected shape {(*batch_shape, size)}, got {tuple(value.shape)}")


class DeformNetWorldModel(nn.Module):
    """Categorical RSSM in DeformNet's latent space (eq. (3)), with goal-conditioned reward.

    Args:
        embedding_dim (int): size of the encoder embedding ``e_t = [e_d | e_a]``.
        action_dim (int): size of the flat action ``a_t``.
        goal_embedding_dim (int, optional): size of ``e_g``. Defaults to ``embedding_dim``
            (the goal is encoded by the same encoder).
        belief_dim (int, optional): size of ``h_t``. Defaults to 200.
        hidden_dim (int, optional): width of every MLP. Defaults to 200.
        num_categoricals (int, optional): categoricals in ``z_t``. Defaults to 32.
        num_classes (int, optional): classes per categorical. Defaults to 32.
        unimix (float, optional): uniform mix of the categoricals. Defaults to 0.01.
        predictor_depth (int, optional): hidden layers of the embedding and reward
            predictors. Defaults to 2.
        action_frequencies (int, optional): positional encoding of the action in the
            recurrent model (see :class:`CategoricalRSSMPrior`). Defaults to 0 (raw).
        imagine_mode (str, optional): how open-loop steps draw ``z^_t`` from the prior:
            ``"sample"`` (straight-through sample, as in training) or ``"mode"`` (the
            most likely class of each categorical, straight-through on the
            probabilities). With ``"mode"`` two candidate actions are compared
            without sampling noise in their predicted rewards. Defaults to ``"sample"``.
        reward_compare (bool, optional): the reward head also reads ``e^_t - e_g`` and its square
            (see :class:`GoalConditionedRewardPredictor`); needs the goal embedding to have the
            embedding's size. Defaults to False.

    Attributes:
        prior (CategoricalRSSMPrior): recurrent model + transition predictor.
        posterior (RSSMPosteriorV3): representation model ``q(z_t | h_t, e_t)``.
        embedding_predictor (EmbeddingPredictor): ``p(e^_t | h_t, z_t)``.
        reward_predictor (GoalConditionedRewardPredictor): ``p(r^_t | h_t, z_t, e_g)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> wm = DeformNetWorldModel(embedding_dim=6, action_dim=2, belief_dim=8, hidden_dim=16,
        ...                          num_categoricals=4, num_classes=4)
        >>> data = TensorDict({
        ...     "embedding": torch.randn(3, 5, 6), "action": torch.randn(3, 5, 2),
        ...     "goal_embedding": torch.randn(3, 5, 6),
        ...     "next": {"embedding": torch.randn(3, 5, 6)},
        ... }, [3, 5])
        >>> out = wm.observe(data)
        >>> out["next", "posterior_logits"].shape, out["belief"].shape
        (torch.Size([3, 5, 4, 4]), torch.Size([3, 5, 8]))
        >>> imagined = wm.imagine(out[:, -1], torch.randn(3, 10, 2))
        >>> imagined["next", "reward"].shape, imagined["next", "embedding_prediction"].shape
        (torch.Size([3, 10, 1]), torch.Size([3, 10, 6]))
    """

    def __init__(
        self,
        embedding_dim: int,
        action_dim: int,
        *,
        goal_embedding_dim: int | None = None,
        belief_dim: int = 200,
        hidden_dim: int = 200,
        num_categoricals: int = 32,
        num_classes: int = 32,
        unimix: float = 0.01,
        predictor_depth: int = 2,
        action_frequencies: int = 0,
        imagine_mode: str = "sample",
        reward_compare: bool = False,
    ):
        super().__init__()
        if imagine_mode not in ("sample", "mode"):
            raise ValueError(f"imagine_mode: expected 'sample' or 'mode', got {imagine_mode!r}")
        self.imagine_mode = imagine_mode
        for name, value in (("embedding_dim", embedding_dim), ("action_dim", action_dim)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        self.embedding_dim = embedding_dim
        self.action_dim = action_dim
        self.goal_embedding_dim = embedding_dim if goal_embedding_dim is None else goal_embedding_dim
        self.belief_dim = belief_dim
        self.num_categoricals = num_categoricals
        self.num_classes = num_classes
        self.state_dim = num_categoricals * num_classes
        self.unimix = unimix
        self.prior = CategoricalRSSMPrior(
            action_dim=action_dim,
            hidden_dim=hidden_dim,
            belief_dim=belief_dim,
            num_categoricals=num_categoricals,
            num_classes=num_classes,
            unimix=unimix,
            action_frequencies=action_frequencies,
        )
        self.posterior = RSSMPosteriorV3(
            hidden_dim=hidden_dim,
            num_categoricals=num_categoricals,
            num_classes=num_classes,
            rnn_hidden_dim=belief_dim,
            obs_embed_dim=embedding_dim,
            unimix=unimix,
        )
        self.embedding_predictor = EmbeddingPredictor(
            belief_dim, self.state_dim, embedding_dim, hidden_dim=hidden_dim, depth=predictor_depth
        )
        self.reward_predictor = GoalConditionedRewardPredictor(
            belief_dim, self.state_dim, self.goal_embedding_dim, hidden_dim=hidden_dim, depth=predictor_depth,
            embedding_predictor=self.embedding_predictor if reward_compare else None,
        )

    # ------------------------------------------------------------------ TensorDict views
    def tensordict_modules(self) -> dict[str, TensorDictModule]:
        """The RSSM parts as :class:`~tensordict.nn.TensorDictModule` s sharing this model's parameters.

        Returns:
            dict with ``"prior"`` (``state, belief, action`` -> ``("next", "prior_logits")``,
            ``("next", "state")``, ``("next", "belief")``), ``"posterior"``
            (``("next", "belief"), ("next", "embedding")`` -> ``("next", "posterior_logits")``,
            ``("next", "state")``), ``"embedding"`` (``("next", "belief"), ("next", "state")`` ->
            ``("next", "embedding_prediction")``) and ``"reward"`` (``("next", "belief")``,
            ``("next", "state")``, ``goal_embedding`` -> ``("next", "reward")``). They are built
            on demand rather than registered, so the state dict names each parameter once.
        """
        return {
            "prior": TensorDictModule(
                self.prior,
                in_keys=["state", "belief", "action"],
                out_keys=[("next", "prior_logits"), ("next", "state"), ("next", "belief")],
            ),
            "posterior": TensorDictModule(
                self.posterior,
                in_keys=[("next", "belief"), ("next", "embedding")],
                out_keys=[("next", "posterior_logits"), ("next", "state")],
            ),
            "embedding": TensorDictModule(
                self.embedding_predictor,
                in_keys=[("next", "belief"), ("next", "state")],
                out_keys=[("next", "embedding_prediction")],
            ),
            "reward": TensorDictModule(
                self.reward_predictor,
                in_keys=[("next", "belief"), ("next", "state"), "goal_embedding"],
                out_keys=[("next", "reward")],
            ),
        }

    def state_estimator(self) -> RSSMStateEstimatorV3:
        """TorchRL's acting-time filter on this model: ``(z_{t-1}, h_{t-1}, a_{t-1}, e_t)`` -> ``(z_t, h_t)``.

        Reads ``state``, ``belief``, ``previous_action``, ``embedding``, ``is_init``
        and overwrites ``state`` and ``belief``; on ``is_init`` the previous latent
        and action are zeroed, exactly as :meth:`observe` starts a sequence.
        """
        return RSSMStateEstimatorV3(
            self.prior,
            self.posterior,
            in_keys=["state", "belief", "previous_action", "embedding", "is_init"],
            out_keys=["state", "belief"],
        )

    # ------------------------------------------------------------------ tensor-level steps
    def initial_posterior(self, embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Latent of the first observation of an episode: ``h_0 = f(0, 0, 0)``, ``z_0 ~ q(z | h_0, e_0)``.

        Args:
            embedding: ``(..., embedding_dim)`` first embedding ``e_0``.

        Returns:
            posterior_logits ``(..., num_categoricals, num_classes)``, state ``(..., state_dim)``,
            belief ``(..., belief_dim)``.
        """
        batch = embedding.shape[:-1]
        zeros = embedding.new_zeros
        _, _, belief = self.prior(zeros(*batch, self.state_dim), zeros(*batch, self.belief_dim),
                                  zeros(*batch, self.action_dim))
        logits, state = self.posterior(belief, embedding)
        return logits, state, belief

    @staticmethod
    def prior_mode(logits: torch.Tensor) -> torch.Tensor:
        """The most likely class of each categorical of ``logits (..., C, K)`` as a flat one-hot state,
        with straight-through gradients on the probabilities."""
        probs = torch.softmax(logits, dim=-1)
        mode = torch.nn.functional.one_hot(probs.argmax(-1), probs.shape[-1]).to(probs)
        return (mode + probs - probs.detach()).flatten(-2)

    def imagine_step(
        self, state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor, goal_embedding: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One open-loop transition: ``h_t = f(h_{t-1}, z_{t-1}, a_{t-1})``, ``z^_t ~ p(z^_t | h_t)``, ``r^_t``.

        Unvalidated tensor path used inside planning loops; shapes as in :meth:`imagine`.

        Returns:
            state ``(..., state_dim)``, belief ``(..., belief_dim)``, reward ``(..., 1)``.
        """
        state, belief = self.transition(state, belief, action)
        reward = self.reward_predictor(belief, state, goal_embedding)
        return state, belief, reward

    def transition(self, state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """The latent part of :meth:`imagine_step` (no reward head): ``(state, belief)`` after ``action``."""
        if self.imagine_mode == "mode":
            logits, belief = self.prior._belief_and_logits(state, belief, action)
            return self.prior_mode(logits), belief
        _, state, belief = self.prior(state, belief, action)
        return state, belief

    # ------------------------------------------------------------------ sequences
    def observe(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Filter a ``(*batch, time)`` sequence with the posterior (representation model).

        The sequence starts from the initial posterior of its first embedding
        (a slice sampled mid-episode carries no earlier latent) and restarts
        wherever ``is_init`` is set.

        Args:
            tensordict: ``(*batch, T)`` with ``"embedding"`` ``(*batch, T, E)`` (``e_t``),
                ``"action"`` ``(*batch, T, A)`` (``a_t``), ``("next", "embedding")``
                ``(*batch, T, E)`` (``e_{t+1}``) and optionally ``"is_init"``
                ``(*batch, T, 1)`` bool.

        Returns:
            A new tensordict sharing the inputs, plus ``"state"``, ``"belief"`` (latent of
            ``e_t``), ``("next", "state")``, ``("next", "belief")``,
            ``("next", "prior_logits")``, ``("next", "posterior_logits")`` (latent of ``e_{t+1}``).
        """
        where = "DeformNetWorldModel.observe"
        if tensordict.ndim < 1:
            raise ValueError(f"{where}: expected a tensordict with a time dimension, got batch size "
                             f"{tuple(tensordict.batch_size)}")
        shape = tensordict.batch_size
        embedding = _require(tensordict, "embedding", where)
        next_embedding = _require(tensordict, ("next", "embedding"), where)
        action = _require(tensordict, "action", where)
        for value, size, name in (
            (embedding, self.embedding_dim, "embedding"),
            (next_embedding, self.embedding_dim, "('next', 'embedding')"),
            (action, self.action_dim, "action"),
        ):
            _check_shape(value, shape, size, f"{where}: {name}")
            check_finite(value, f"{where}: {name}")
        is_init = tensordict.get("is_init", None)
        if is_init is not None:
            is_init = is_init.reshape(*shape, 1).to(torch.bool)

        time = shape[-1]
        _, state, belief = self.initial_posterior(embedding[..., 0, :])
        states, beliefs, next_states, next_beliefs, priors, posteriors = [], [], [], [], [], []
        for t in range(time):
            if t > 0 and is_init is not None and bool(is_init[..., t, :].any()):
                _, init_state, init_belief = self.initial_posterior(embedding[..., t, :])
                restart = is_init[..., t, :]
                state = torch.where(restart, init_state, state)
                belief = torch.where(restart, init_belief, belief)
            states.append(state)
            beliefs.append(belief)
            prior_logits, _, belief = self.prior(state, belief, action[..., t, :])
            posterior_logits, state = self.posterior(belief, next_embedding[..., t, :])
            priors.append(prior_logits)
            posteriors.append(posterior_logits)
            next_states.append(state)
            next_beliefs.append(belief)
        dim = len(shape) - 1
        out = tensordict.copy()
        out.set("state", torch.stack(states, dim))
        out.set("belief", torch.stack(beliefs, dim))
        out.set(("next", "state"), torch.stack(next_states, dim))
        out.set(("next", "belief"), torch.stack(next_beliefs, dim))
        out.set(("next", "prior_logits"), torch.stack(priors, dim))
        out.set(("next", "posterior_logits"), torch.stack(posteriors, dim))
        return out

    def imagine(
        self, tensordict: TensorDictBase, actions: torch.Tensor, *, predict_embedding: bool = True
    ) -> TensorDictBase:
        """Roll the transition predictor open loop from a latent, for a sequence of actions.

        Args:
            tensordict: ``(*batch)`` with ``"state"`` ``(*batch, state_dim)``, ``"belief"``
                ``(*batch, belief_dim)`` and ``"goal_embedding"`` ``(*batch, G)``.
            actions: ``(*batch, H, A)`` actions ``a_t .. a_{t+H-1}``.
            predict_embedding: also decode ``e^`` at every step.

        Returns:
            ``(*batch, H)`` tensordict with ``"action"`` and ``("next", "state")``,
            ``("next", "belief")``, ``("next", "reward")`` and, if asked,
            ``("next", "embedding_prediction")``.
        """
        where = "DeformNetWorldModel.imagine"
        state, belief, goal = _latent(tensordict, self, where)
        shape = tensordict.batch_size
        if actions.ndim != len(shape) + 2 or actions.shape[: len(shape)] != shape or actions.shape[-1] != self.action_dim:
            raise ValueError(f"{where}: actions: expected shape {(*shape, 'H', self.action_dim)}, "
                             f"got {tuple(actions.shape)}")
        horizon = actions.shape[-2]
        states, beliefs, rewards = [], [], []
        for t in range(horizon):
            state, belief, reward = self.imagine_step(state, belief, actions[..., t, :], goal)
            states.append(state)
            beliefs.append(belief)
            rewards.append(reward)
        dim = len(shape)
        next_td = {"state": torch.stack(states, dim), "belief": torch.stack(beliefs, dim),
                   "reward": torch.stack(rewards, dim)}
        if predict_embedding:
            next_td["embedding_prediction"] = self.embedding_predictor(next_td["belief"], next_td["state"])
        return TensorDict({"action": actions, "next": next_td}, [*shape, horizon])

    def open_loop(self, embedding: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Predicted embeddings after each of ``actions (B, H, A)`` from the posterior of ``embedding (B, E)``:
        ``(B, H, E)`` (the open-loop prediction the diagnostics and figures compare with what happened)."""
        _, state, belief = self.initial_posterior(embedding)
        latent = TensorDict({"state": state, "belief": belief,
                             "goal_embedding": embedding.new_zeros(*embedding.shape[:-1], self.goal_embedding_dim)},
                            embedding.shape[:-1])
        return self.imagine(latent, actions.to(embedding.dtype))["next", "embedding_prediction"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Alias of :meth:`observe`, so the model composes like a TorchRL world model."""
        return self.observe(tensordict)


def _latent(tensordict: TensorDictBase, model: DeformNetWorldModel, where: str):
    """Fetch and validate the planning latent ``state``, ``belief``, ``goal_embedding``."""
    shape = tensordict.batch_size
    values = []
    for key, size in (("state", model.state_dim), ("belief", model.belief_dim),
                      ("goal_embedding", model.goal_embedding_dim)):
        value = _require(tensordict, key, where)
        _check_shape(value, shape, size, f"{where}: {key}")
        check_finite(value, f"{where}: {key}")
        values.append(value)
    return values


def needs_generic_rollout(policy, tensordict, callback, kwargs: dict) -> bool:
    """Whether a latent env's ``rollout`` call needs TorchRL's generic loop: the tensor loop covers a policy and a
    starting tensordict with no callback and no option but ``return_contiguous`` / ``trust_policy``."""
    return (policy is None or tensordict is None or callback is not None
            or any(value not in (None, False) for key, value in kwargs.items()
                   if key not in ("return_contiguous", "trust_policy")))


def check_action_spec(action_spec, action_dim: int) -> None:
    """A latent env's action spec must be a TensorSpec of shape ``(action_dim,)`` (the model's action size)."""
    if not isinstance(action_spec, TensorSpec):
        raise TypeError(f"action_spec: expected a torchrl TensorSpec, got {type(action_spec).__name__}")
    if tuple(action_spec.shape) != (action_dim,):
        raise ValueError(f"action_spec: expected shape ({action_dim},) to match the model's action_dim, got "
                         f"{tuple(action_spec.shape)}")


class DeformNetLatentEnv(ModelBasedEnvBase):
    """A ``ModelBasedEnvBase`` whose step is one RSSM prior transition plus the goal-conditioned reward.

    Stateless and batch-unlocked (empty batch size): the batch of a call is the
    batch of its input, as TorchRL planners need. The observation and state
    are the planning latent ``state`` ``(state_dim,)``, ``belief`` ``(belief_dim,)``
    and ``goal_embedding`` ``(G,)`` (carried unchanged); the action spec is the
    real environment's; the reward is ``(1,)``; the model never signals ``done``.
    Reset returns the latent given in the input tensordict (there is no
    latent to invent). Rollouts are differentiable with respect to actions
    (straight-through categorical samples).

    ``rollout`` is specialised: TorchRL's generic loop spends more time in
    per-step spec checks, ``step_mdp`` key filtering and TensorDict building
    than a small RSSM spends computing, so the model runs on plain tensors and
    each step's tensordict is assembled without checks. It returns what the
    generic loop returns (same keys, shapes, a lazy stack along the last dim,
    named ``"time"``), plus root ``done``/``terminated`` on the first row. The generic
    path is taken for options it does not cover, or with ``fast_rollout=False``.

    Args:
        world_model (DeformNetWorldModel): the trained model.
        action_spec (TensorSpec): the real environment's action spec, shape ``(A,)``.
        fast_rollout (bool, optional): use the tensor loop in :meth:`rollout`.
            Defaults to ``True``.
        objective (str, optional): ``"sum"``: the reward of a step is the reward head's prediction for the
            state it reaches, so a planner maximises the summed rewards along the plan. ``"terminal"``: the
            reward of a step is the *change* of the prediction, ``r^(s_{t+1}) - r^(s_t)``, so the summed
            rewards telescope to the prediction for the final state minus a constant: any planner that
            sums rewards (CEM, MPPI, iCEM) then optimises the cost of the final predicted state, the
            paper's eq. (1). ``"embedding_distance"``: the reward of a step is minus the Euclidean distance
            of the embedding predicted for the state it reaches to the goal embedding (the reward head is
            not used; needs goal embeddings of the embedding's size). Defaults to ``"sum"``.
        device (torch.device, optional): defaults to ``"cpu"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import CEMPlanner
        >>> wm = DeformNetWorldModel(embedding_dim=6, action_dim=2, belief_dim=8, hidden_dim=16,
        ...                          num_categoricals=4, num_classes=4)
        >>> env = DeformNetLatentEnv(wm, Bounded(-1.0, 1.0, shape=(2,)))
        >>> latent = TensorDict({"state": torch.zeros(16), "belief": torch.zeros(8),
        ...                      "goal_embedding": torch.zeros(6)}, [])
        >>> traj = env.rollout(4, lambda td: td.set("action", torch.zeros(2)), tensordict=latent,
        ...                    auto_reset=False)
        >>> traj["next", "reward"].shape
        torch.Size([4, 1])
        >>> planner = CEMPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=8, top_k=3)
        >>> planner(latent)["action"].shape
        torch.Size([2])
    """

    def __init__(
        self,
        world_model: DeformNetWorldModel,
        action_spec: TensorSpec,
        *,
        fast_rollout: bool = True,
        device: torch.device | str = "cpu",
        objective: str = "sum",
    ):
        if objective not in ("sum", "terminal", "embedding_distance"):
            raise ValueError(f"objective: expected 'sum', 'terminal' or 'embedding_distance', got {objective!r}")
        if objective == "embedding_distance" and world_model.goal_embedding_dim != world_model.embedding_dim:
            raise ValueError(f"objective='embedding_distance': the goal embedding ({world_model.goal_embedding_dim}-d) "
                             f"must have the embedding's size ({world_model.embedding_dim}-d)")
        self.objective = objective
        if not isinstance(world_model, DeformNetWorldModel):
            raise TypeError(f"world_model: expected a DeformNetWorldModel, got {type(world_model).__name__}")
        check_action_spec(action_spec, world_model.action_dim)
        super().__init__(world_model, device=device, batch_size=torch.Size([]))
        latent = Composite(
            state=Unbounded((world_model.state_dim,), device=self.device),
            belief=Unbounded((world_model.belief_dim,), device=self.device),
            goal_embedding=Unbounded((world_model.goal_embedding_dim,), device=self.device),
            device=self.device,
        )
        self.observation_spec = latent
        self.state_spec = latent.clone()
        self.action_spec = action_spec.clone().to(self.device)
        # read once: EnvBase's spec properties cost more than a small model step in the rollout loop
        self._action_shape = tuple(self.action_spec.shape)
        self.reward_spec = Unbounded((1,), device=self.device)
        self.fast_rollout = fast_rollout

    # -------------------------------------------------------------- EnvBase hooks
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        where = "DeformNetLatentEnv.reset"
        if tensordict is None:
            raise ValueError(f"{where}: needs a tensordict with the latent to plan from "
                             "('state', 'belief', 'goal_embedding'), got None")
        state, belief, goal = _latent(tensordict, self.world_model, where)
        shape = tensordict.batch_size
        done = torch.zeros(*shape, 1, dtype=torch.bool, device=state.device)
        return TensorDict._new_unsafe(
            {"state": state, "belief": belief, "goal_embedding": goal, "done": done, "terminated": done.clone()},
            batch_size=shape, device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        action = self._checked_action(tensordict.get("action", None), shape)
        state, belief, goal = (tensordict.get(key, None) for key in ("state", "belief", "goal_embedding"))
        if state is None or belief is None or goal is None:
            missing = [key for key, value in zip(("state", "belief", "goal_embedding"), (state, belief, goal), strict=True)
                       if value is None]
            raise ValueError(f"DeformNetLatentEnv.step: the tensordict has no {missing} entry; a step needs the "
                             "latent state, belief and the goal_embedding the reward head is conditioned on")
        state, belief, reward = self._imagine_step(state, belief, action, goal)
        done = torch.zeros(*shape, 1, dtype=torch.bool, device=reward.device)
        return TensorDict._new_unsafe(
            {"state": state, "belief": belief, "goal_embedding": goal, "reward": reward,
             "done": done, "terminated": done.clone()},
            batch_size=shape, device=self.device,
        )

    def _imagine_step(self, state, belief, action, goal):
        """One model step and its reward under ``objective`` (``"embedding_distance"`` skips the reward head)."""
        if self.objective == "embedding_distance":
            state, belief = self.world_model.transition(state, belief, action)
            predicted = self.world_model.embedding_predictor(belief, state)
            return state, belief, -(predicted - goal).norm(dim=-1, keepdim=True)
        next_state, next_belief, reward = self.world_model.imagine_step(state, belief, action, goal)
        if self.objective == "terminal":
            reward = reward - self.world_model.reward_predictor(belief, state, goal)
        return next_state, next_belief, reward

    def _checked_action(self, action, shape: torch.Size) -> torch.Tensor:
        if action is None:
            raise ValueError("DeformNetLatentEnv.step: the tensordict has no 'action' entry")
        if not isinstance(action, torch.Tensor) or not action.is_floating_point():
            raise TypeError(f"DeformNetLatentEnv.step: action must be a floating point tensor, "
                            f"got {getattr(action, 'dtype', type(action))}")
        expected = (*shape, *self._action_shape)
        if action.shape != expected:
            raise ValueError(f"DeformNetLatentEnv.step: action: expected shape {expected} (batch "
                             f"{tuple(shape)} + action spec {tuple(self.action_spec.shape)}), got "
                             f"{tuple(action.shape)}")
        # a NaN action would flow silently into every predicted latent and reward (and a planner's
        # ranking of candidates): reject it where it enters
        check_finite(action, "DeformNetLatentEnv.step: action")
        return action

    # -------------------------------------------------------------- fast rollout
    def rollout(
        self,
        max_steps: int,
        policy=None,
        callback=None,
        *,
        auto_reset: bool = True,
        tensordict: TensorDictBase | None = None,
        break_when_any_done: bool | None = None,
        break_when_all_done: bool | None = None,
        **kwargs,
    ) -> TensorDictBase:
        """Roll the model out for ``max_steps`` steps; see :meth:`torchrl.envs.EnvBase.rollout`.

        With a policy and a starting tensordict, and no other option than
        ``auto_reset`` / ``break_when_*_done`` (the model never signals done, so
        those change nothing) / ``return_contiguous``, the loop runs on tensors; otherwise TorchRL's
        generic rollout runs. The policy is called once per step on a
        ``(*batch)`` tensordict holding ``state``, ``belief``, ``goal_embedding``
        and must write ``action``.

        Returns:
            ``(*batch, max_steps)`` tensordict with root ``state``, ``belief``,
            ``goal_embedding``, ``action``, ``done``, ``terminated`` and ``next``
            entries ``state``, ``belief``, ``goal_embedding``, ``reward``, ``done``,
            ``terminated``; the last dim is named ``"time"``. Lazily stacked unless
            ``return_contiguous=True``, like TorchRL's default.
        """
        if not self.fast_rollout or needs_generic_rollout(policy, tensordict, callback, kwargs):
            return super().rollout(max_steps, policy, callback, auto_reset=auto_reset, tensordict=tensordict,
                                   break_when_any_done=break_when_any_done,
                                   break_when_all_done=break_when_all_done, **kwargs)
        if max_steps < 1:
            raise ValueError(f"DeformNetLatentEnv.rollout: max_steps must be >= 1, got {max_steps}")
        state, belief, goal = _latent(tensordict, self.world_model, "DeformNetLatentEnv.rollout")
        shape = tensordict.batch_size
        device = self.device
        # the terminal objective carries the previous prediction instead of recomputing it every step
        imagine_step = self.world_model.imagine_step if self.objective == "terminal" else self._imagine_step
        new = TensorDict._new_unsafe
        steps = []
        terminal = self.objective == "terminal"
        previous_reward = self.world_model.reward_predictor(belief, state, goal) if terminal else None
        for _ in range(max_steps):
            step_td = new({"state": state, "belief": belief, "goal_embedding": goal}, batch_size=shape, device=device)
            step_td = policy(step_td)
            action = self._checked_action(step_td.get("action", None), shape)
            next_state, next_belief, reward = imagine_step(state, belief, action, goal)
            if terminal:
                reward, previous_reward = reward - previous_reward, reward
            flags = torch.zeros(4, *shape, 1, dtype=torch.bool, device=state.device)
            next_td = new({"state": next_state, "belief": next_belief, "goal_embedding": goal, "reward": reward,
                           "done": flags[0], "terminated": flags[1]}, batch_size=shape, device=device)
            steps.append(new({"state": state, "belief": belief, "goal_embedding": goal, "action": action,
                              "done": flags[2], "terminated": flags[3], "next": next_td},
                             batch_size=shape, device=device))
            state, belief = next_state, next_belief
        # A lazy stack, as TorchRL's rollout returns by default: planners read the rewards only, and copying
        # (candidates x horizon) latents into one tensor would cost more than the model for large states.
        # naming the stack dim at construction: refine_names on a lazy stack walks every step (~0.2 ms/step)
        out = LazyStackedTensorDict.lazy_stack(steps, len(shape), stack_dim_name="time")
        if kwargs.get("return_contiguous"):
            out = out.contiguous()
            out.refine_names(..., "time")
        return out

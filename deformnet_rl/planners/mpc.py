"""Closed-loop MPC policy: encoder -> RSSM posterior -> any TorchRL ``MPCPlannerBase`` (paper §"Closed-Loop Control")."""
from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules.planners import MPCPlannerBase

from deformnet_rl._validation import check_finite
from deformnet_rl.world_model import DeformNetWorldModel

__all__ = ["DeformNetMPCPolicy"]


def _goal_key(key: NestedKey) -> NestedKey:
    if isinstance(key, str):
        return f"goal_{key}"
    return (*key[:-1], f"goal_{key[-1]}")


def encode_observation_and_goal(encoder, tensordict: TensorDictBase, goal_keys: dict, embedding_key: NestedKey,
                                goal_embedding_key: NestedKey, owner: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The encoder's embedding of the observation and of the goal observation (``goal_keys``: encoder in-key
    -> goal key), or the input's ``goal_embedding_key`` entry when there is no goal observation; the errors
    name what is missing, prefixed by ``owner``. Shared by the MPC policies of both latent models."""

    def embed(keys: dict, what: str) -> torch.Tensor:
        missing = [target for target in keys.values() if tensordict.get(target, None) is None]
        if missing:
            raise ValueError(f"{owner}: no {what}: missing {missing}; present keys are "
                             f"{sorted(map(str, tensordict.keys(True, True)))}")
        source = TensorDict({key: tensordict.get(target) for key, target in keys.items()},
                            tensordict.batch_size, device=tensordict.device)
        embedding = encoder(source).get(embedding_key, None)
        if embedding is None:
            raise ValueError(f"{owner}: the encoder did not write {embedding_key!r}")
        return embedding

    embedding = embed({key: key for key in goal_keys}, "observation")
    # The goal observation wins over a goal_embedding entry: collectors carry the policy's own
    # outputs to the next step, and a carried embedding must not shadow a new goal.
    if all(tensordict.get(key, None) is not None for key in goal_keys.values()):
        return embedding, embed(goal_keys, "goal observation")
    goal = tensordict.get(goal_embedding_key, None)
    if goal is None:
        raise ValueError(f"{owner}: no goal observation or goal embedding: expected {list(goal_keys.values())} or "
                         f"{goal_embedding_key!r}; present keys are {sorted(map(str, tensordict.keys(True, True)))}")
    return embedding, goal


def other_head(objective: str) -> str:
    """The objective the stop gate's check asks: the reward head's for the embedding distance, else the distance's."""
    return "sum" if objective == "embedding_distance" else "embedding_distance"


def check_gate_arguments(stop_margin, stop_check) -> None:
    """``stop_margin`` a float (``-inf`` logs without stopping) or None, ``stop_check`` a bool that needs a margin."""
    if stop_margin is not None and (not isinstance(stop_margin, (int, float)) or stop_margin != stop_margin):
        raise ValueError(f"stop_margin: expected a float or None, got {stop_margin!r}")
    if not isinstance(stop_check, bool):
        raise ValueError(f"stop_check: expected a bool, got {stop_check!r}")
    if stop_check and stop_margin is None:
        raise ValueError("stop_check=True: the check is part of the stop gate; set stop_margin too")


class DeformNetMPCPolicy(TensorDictModuleBase):
    """MPC in DeformNet's latent space, usable as the policy of a TorchRL ``Collector``.

    At every real step it

    1. encodes the observation (``encoder`` writes ``embedding``);
    2. corrects the latent with it: the RSSM posterior of the previous latent,
       the previous action and the new embedding (eq. (3); zeroed at
       ``is_init``), as intermediate observations correct predictions in MPC;
    3. gets the goal embedding: the encoder applied to the goal observation
       (``goal_point_cloud`` for an encoder reading ``point_cloud``) or, when
       the input has no goal observation, its ``goal_embedding``;
    4. hands ``state``, ``belief``, ``goal_embedding`` and ``is_init`` (only
       those: planners expand their whole input by the number of candidates;
       ``is_init`` lets a planner with a warm start, like ``ICEMPlanner``,
       drop it at an episode start) to ``planner``;
    5. writes ``action`` and carries the latent to the next step under
       ``("next", "state")``, ``("next", "belief")``, ``("next", "previous_action")``;
    6. with ``stop_margin`` set, writes ``predicted_gain`` ``(*batch, 1)``: how much closer to the goal the
       model predicts the chosen action brings the state, under the latent env's objective, and ``stop``
       ``(*batch, 1)`` bool, ``predicted_gain <= stop_margin``: the model expects no improvement from
       acting, so an episode runner may end the episode here (the primitives have no "do nothing" action;
       the recipe's evaluation honours it, a collector ignores it);
    7. with ``stop_check`` too, also writes ``predicted_gain_check`` ``(*batch, 1)``: the same action's gain
       under the *other* head (the reward head's when the objective is the embedding distance, the embedding
       distance's for ``"sum"`` and ``"terminal"``), and ``stop`` is set when either gain is ``<=`` its
       margin (``stop_margin`` for the objective's, 0 for the check's; with ``stop_margin=-inf`` neither
       stops): the policy acts only when both heads expect progress.

    The gain compares like with like. For ``objective="embedding_distance"`` it is
    ``|e^(h_t) - g| - |mean_p e^(h'_p) - g|``: the embedding head on the current posterior ``h_t`` against
    the same head on ``gain_particles`` one-step prior samples ``h'_p`` after the chosen action (their
    predicted embeddings averaged first, so the spread of the samples does not read as distance). At an
    episode start (``is_init``) the encoder's embedding ``e_t`` stands in for ``e^(h_t)`` by default
    (``gain_start="encoder"``): eq. (4) decodes only posteriors reached by a step, and the initial posterior's
    decoded embedding is off by several times the head's error elsewhere (Pile cpu_long model, held-out frames:
    3.1 against 0.46). For a model trained with ``DeformNetDynamicsLoss(decode_initial=True)`` the head's
    decoding of the initial posterior is trained too, and ``gain_start="decoded"`` uses it. Elsewhere the head's
    own output is the fair reference: on Poke's test goals the gate with ``e_t`` throughout got the sign of
    the true change right on 30% of the steps, with ``e^(h_t)`` on 74% (docs/learning.md). For ``"sum"`` and
    ``"terminal"`` it is the reward head's mean prediction after the action minus its prediction at the
    current posterior (at an episode start, the initial posterior, with the same caveat). It is a fresh
    evaluation of the chosen action: the planner's own best return is the maximum over many noisy
    candidates and would overstate the gain.

    The latent survives between steps through the environment, as for TorchRL's
    recurrent modules: append :meth:`make_tensordict_primer` and an
    :class:`~torchrl.envs.InitTracker` to the real environment. A tensordict
    without ``state`` (a first call outside an environment) starts a fresh
    latent; one with ``state`` but no ``is_init`` is an error, since a missed
    episode boundary would silently carry the old latent over.

    Args:
        encoder (TensorDictModuleBase): writes ``embedding_key`` ``(*batch, E)`` from
            its ``in_keys`` (e.g. the PointNet encoder on ``point_cloud``).
        world_model (DeformNetWorldModel): provides the posterior (state estimator).
        planner (MPCPlannerBase): any planner over a latent env of ``world_model``
            (``CEMPlanner``, ``MPPIPlanner``, ``ICEMPlanner``).
        goal_keys (dict, optional): encoder in-key -> key of the same entry of
            the goal observation. Defaults to ``"goal_" + key`` for each in-key.
        embedding_key (NestedKey, optional): defaults to ``"embedding"``.
        goal_embedding_key (NestedKey, optional): defaults to ``"goal_embedding"``.
        action_key (NestedKey, optional): defaults to ``"action"``.
        stop_margin (float, optional): write ``stop`` when the predicted gain is ``<=`` this (same unit as
            the objective: embedding distance or reward). ``None`` (default): no gain, no ``stop``;
            ``-inf``: the gain is written and ``stop`` is never set (to study the gate offline). A margin
            at the model's own error: :func:`deformnet_rl.diagnostics.one_step_error_norm` of held-out
            trajectories (the recipe's ``planning.stop_margin=auto``).
        gain_particles (int, optional): prior samples averaged in the gain. Defaults to ``16``.
        gain_start (str, optional): the gain's reference at an episode start for the embedding distance:
            ``"encoder"`` (default; ``e_t``) or ``"decoded"`` (the head on the initial posterior; for models
            trained with ``decode_initial=True``).
        stop_check (bool, optional): also ask the other head (item 7); needs ``stop_margin``. Defaults to
            ``False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import CEMPlanner
        >>> from deformnet_rl.world_model import DeformNetLatentEnv
        >>> wm = DeformNetWorldModel(embedding_dim=6, action_dim=2, belief_dim=8, hidden_dim=16,
        ...                          num_categoricals=4, num_classes=4)
        >>> encoder = TensorDictModule(lambda pc: pc.mean(-2), in_keys=["point_cloud"], out_keys=["embedding"])
        >>> planner = CEMPlanner(DeformNetLatentEnv(wm, Bounded(-1.0, 1.0, shape=(2,))),
        ...                      planning_horizon=3, optim_steps=2, num_candidates=8, top_k=3)
        >>> policy = DeformNetMPCPolicy(encoder, wm, planner)
        >>> obs = TensorDict({"point_cloud": torch.rand(100, 6), "goal_point_cloud": torch.rand(100, 6)}, [])
        >>> out = policy(obs)
        >>> out["action"].shape, out["next", "state"].shape
        (torch.Size([2]), torch.Size([16]))
    """

    def __init__(
        self,
        encoder: TensorDictModuleBase,
        world_model: DeformNetWorldModel,
        planner: MPCPlannerBase,
        *,
        goal_keys: dict | None = None,
        embedding_key: NestedKey = "embedding",
        goal_embedding_key: NestedKey = "goal_embedding",
        action_key: NestedKey = "action",
        stop_margin: float | None = None,
        gain_particles: int = 16,
        gain_start: str = "encoder",
        stop_check: bool = False,
    ):
        super().__init__()
        if not isinstance(encoder, TensorDictModuleBase):
            raise TypeError(f"encoder: expected a TensorDictModuleBase, got {type(encoder).__name__}")
        if not isinstance(world_model, DeformNetWorldModel):
            raise TypeError(f"world_model: expected a DeformNetWorldModel, got {type(world_model).__name__}")
        if not isinstance(planner, MPCPlannerBase):
            raise TypeError(f"planner: expected a torchrl MPCPlannerBase, got {type(planner).__name__}")
        if tuple(planner.action_spec.shape) != (world_model.action_dim,):
            raise ValueError(f"planner: its action spec has shape {tuple(planner.action_spec.shape)}, the world "
                             f"model expects ({world_model.action_dim},)")
        check_gate_arguments(stop_margin, stop_check)
        if stop_margin is not None:
            objective = getattr(planner.env, "objective", None)
            if objective not in ("sum", "terminal", "embedding_distance"):
                raise ValueError("stop_margin: the gain needs the planner's env to be a DeformNetLatentEnv (with an "
                                 f"objective), got {type(planner.env).__name__}")
        if not isinstance(gain_particles, int) or gain_particles < 1:
            raise ValueError(f"gain_particles: expected an int >= 1, got {gain_particles!r}")
        if gain_start not in ("encoder", "decoded"):
            raise ValueError(f"gain_start: expected 'encoder' or 'decoded', got {gain_start!r}")
        self.stop_check = stop_check
        self.gain_start = gain_start
        self.stop_margin = None if stop_margin is None else float(stop_margin)
        self.gain_particles = gain_particles
        self.encoder = encoder
        self.world_model = world_model
        self.planner = planner
        self.state_estimator = world_model.state_estimator()
        self.embedding_key = embedding_key
        self.goal_embedding_key = goal_embedding_key
        self.action_key = action_key
        encoder_keys = list(encoder.in_keys)
        self.goal_keys = {key: _goal_key(key) for key in encoder_keys} if goal_keys is None else dict(goal_keys)
        if set(self.goal_keys) != set(encoder_keys):
            raise ValueError(f"goal_keys: expected a goal key for each encoder in-key {encoder_keys}, got "
                             f"{list(self.goal_keys)}")
        self.in_keys = [*encoder_keys, *self.goal_keys.values(), "state", "belief", "previous_action", "is_init"]
        self.out_keys = [embedding_key, goal_embedding_key, "state", "belief", action_key,
                         ("next", "state"), ("next", "belief"), ("next", "previous_action")]
        if self.stop_margin is not None:
            self.out_keys += ["predicted_gain", "stop"]
        if self.stop_check:
            self.out_keys += ["predicted_gain_check"]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The transform that gives the real env zeroed ``state``, ``belief``, ``previous_action`` entries.

        Use it with :class:`~torchrl.envs.InitTracker`, e.g.
        ``TransformedEnv(env, Compose(InitTracker(), policy.make_tensordict_primer()))``.
        """
        state_dim, belief_dim = self._latent_sizes()
        return TensorDictPrimer(
            Composite(
                state=Unbounded((state_dim,)),
                belief=Unbounded((belief_dim,)),
                previous_action=Unbounded(tuple(self.planner.action_spec.shape)),
            ),
            default_value=0.0,
        )

    def _checked(self, value: torch.Tensor, shape: torch.Size, size: int, name: str) -> torch.Tensor:
        if value.shape != (*shape, size):
            raise ValueError(f"DeformNetMPCPolicy: {name}: expected shape {(*shape, size)}, got {tuple(value.shape)}")
        check_finite(value, f"DeformNetMPCPolicy: {name}")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        wm = self.world_model
        shape = tensordict.batch_size
        action_shape = tuple(self.planner.action_spec.shape)
        with torch.no_grad():
            embedding, goal = encode_observation_and_goal(self.encoder, tensordict, self.goal_keys, self.embedding_key,
                                                          self.goal_embedding_key, "DeformNetMPCPolicy")
            embedding = self._checked(embedding, shape, wm.embedding_dim, f"{self.embedding_key!r} of the observation")
            goal = self._checked(goal, shape, wm.goal_embedding_dim, repr(self.goal_embedding_key))

            previous = tensordict.get("state", None)
            is_init = tensordict.get("is_init", None)
            if previous is None:
                zeros = embedding.new_zeros
                state_dim, belief_dim = self._latent_sizes()
                latent = {"state": zeros(*shape, state_dim), "belief": zeros(*shape, belief_dim),
                          "previous_action": zeros(*shape, *action_shape)}
                is_init = torch.ones(*shape, 1, dtype=torch.bool, device=embedding.device)
            else:
                if is_init is None:
                    raise ValueError("DeformNetMPCPolicy: the tensordict carries 'state' but no 'is_init'; add "
                                     "torchrl.envs.InitTracker to the environment so episode starts reset the latent")
                latent = {key: tensordict.get(key, None) for key in ("state", "belief", "previous_action")}
                absent = [key for key, value in latent.items() if value is None]
                if absent:
                    raise ValueError(f"DeformNetMPCPolicy: the latent is incomplete, missing {absent}; append "
                                     "policy.make_tensordict_primer() to the environment")
            state, belief = self._estimate(latent, embedding, is_init, shape)
        # is_init travels with the latent: planners with a warm start (ICEMPlanner) drop it at episode starts.
        plan_from = TensorDict({"state": state, "belief": belief, "goal_embedding": goal, "is_init": is_init,
                                **self._planning_extras(shape, embedding)}, shape, device=embedding.device)
        action = self.planner(plan_from).get(self.planner.out_keys[0]).detach()
        tensordict.set(self.embedding_key, embedding)
        tensordict.set(self.goal_embedding_key, goal)
        tensordict.set("state", state)
        tensordict.set("belief", belief)
        tensordict.set(self.action_key, action)
        tensordict.set(("next", "state"), state)
        tensordict.set(("next", "belief"), belief)
        tensordict.set(("next", "previous_action"), action)
        if self.stop_margin is not None:
            gain = self.predicted_gain(state, belief, goal, action, embedding, is_init)
            tensordict.set("predicted_gain", gain)
            stop = gain <= self.stop_margin
            if self.stop_check:
                check = self.predicted_gain(state, belief, goal, action, embedding, is_init,
                                            objective=self.check_objective)
                tensordict.set("predicted_gain_check", check)
                if self.stop_margin != float("-inf"):  # -inf: both gains logged, never stops
                    stop = stop | (check <= 0)
            tensordict.set("stop", stop)
        return tensordict

    @property
    def check_objective(self) -> str:
        """The other head's objective, which ``stop_check`` asks (item 7)."""
        return other_head(self.planner.env.objective)

    def _latent_sizes(self) -> tuple[int, int]:
        """Sizes of the carried ``state`` and ``belief``."""
        return self.world_model.state_dim, self.world_model.belief_dim

    def _estimate(self, latent: dict, embedding: torch.Tensor, is_init: torch.Tensor, shape: torch.Size
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """The posterior ``(state, belief)`` after the observation embedded as ``embedding``."""
        estimate = self.state_estimator(
            TensorDict({**latent, "embedding": embedding, "is_init": is_init}, shape, device=embedding.device))
        return estimate.get("state"), estimate.get("belief")

    def _planning_extras(self, shape: torch.Size, embedding: torch.Tensor) -> dict:
        """Entries besides the latent, the goal and ``is_init`` that the planner's env reads (none here)."""
        return {}

    @torch.no_grad()
    def predicted_gain(self, state: torch.Tensor, belief: torch.Tensor, goal: torch.Tensor,
                       action: torch.Tensor, embedding: torch.Tensor, is_init: torch.Tensor, *,
                       objective: str | None = None) -> torch.Tensor:
        """``(*batch, 1)``: how much closer to ``goal`` the model predicts ``action`` brings the posterior
        ``(state, belief)`` of the observation embedded as ``embedding`` (``is_init`` ``(*batch, 1)``: an
        episode start), under ``objective`` (default: the planner env's; see the class docstring)."""
        objective = self.planner.env.objective if objective is None else objective
        return predicted_gain(self.world_model, state, belief, goal, action, embedding, is_init, objective=objective,
                              particles=self.gain_particles, gain_start=self.gain_start)


@torch.no_grad()
def predicted_gain(world_model: DeformNetWorldModel, state: torch.Tensor, belief: torch.Tensor, goal: torch.Tensor,
                   action: torch.Tensor, embedding: torch.Tensor, is_init: torch.Tensor, *, objective: str,
                   particles: int, gain_start: str) -> torch.Tensor:
    """``(*batch, 1)``: the gain :class:`DeformNetMPCPolicy` writes (its docstring), for one model."""
    wm = world_model
    p = particles

    def repeat(x: torch.Tensor) -> torch.Tensor:
        return x.unsqueeze(0).expand(p, *x.shape)

    next_state, next_belief = wm.transition(repeat(state), repeat(belief), repeat(action))
    if objective == "embedding_distance":
        decoded = wm.embedding_predictor(belief, state)
        if gain_start == "encoder":
            decoded = torch.where(is_init, embedding, decoded)
        now = (decoded - goal).norm(dim=-1, keepdim=True)
        after = (wm.embedding_predictor(next_belief, next_state).mean(0) - goal).norm(dim=-1, keepdim=True)
        return now - after
    now = wm.reward_predictor(belief, state, goal)
    return wm.reward_predictor(next_belief, next_state, repeat(goal)).mean(0) - now

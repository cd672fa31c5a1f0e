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
       ``("next", "state")``, ``("next", "belief")``, ``("next", "previous_action")``.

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

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The transform that gives the real env zeroed ``state``, ``belief``, ``previous_action`` entries.

        Use it with :class:`~torchrl.envs.InitTracker`, e.g.
        ``TransformedEnv(env, Compose(InitTracker(), policy.make_tensordict_primer()))``.
        """
        wm = self.world_model
        return TensorDictPrimer(
            Composite(
                state=Unbounded((wm.state_dim,)),
                belief=Unbounded((wm.belief_dim,)),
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
                latent = {"state": zeros(*shape, wm.state_dim), "belief": zeros(*shape, wm.belief_dim),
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
            estimate = self.state_estimator(
                TensorDict({**latent, "embedding": embedding, "is_init": is_init}, shape, device=embedding.device)
            )
        state, belief = estimate.get("state"), estimate.get("belief")
        # is_init travels with the latent: planners with a warm start (ICEMPlanner) drop it at episode starts.
        plan_from = TensorDict({"state": state, "belief": belief, "goal_embedding": goal, "is_init": is_init},
                               shape, device=embedding.device)
        action = self.planner(plan_from).get(self.planner.out_keys[0]).detach()
        tensordict.set(self.embedding_key, embedding)
        tensordict.set(self.goal_embedding_key, goal)
        tensordict.set("state", state)
        tensordict.set("belief", belief)
        tensordict.set(self.action_key, action)
        tensordict.set(("next", "state"), state)
        tensordict.set(("next", "belief"), belief)
        tensordict.set(("next", "previous_action"), action)
        return tensordict

"""DeformNet's dynamics loss (paper eq. (4)) as a TorchRL ``LossModule``."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from deformnet_rl._validation import check_finite
from deformnet_rl.world_model import DeformNetWorldModel

__all__ = ["DeformNetDynamicsLoss"]


def _unimix_log_probs(logits: torch.Tensor, unimix: float) -> torch.Tensor:
    probs = torch.softmax(logits, dim=-1)
    if unimix > 0:
        probs = (1.0 - unimix) * probs + unimix / logits.shape[-1]
    return probs.clamp_min(1e-8).log()


class DeformNetDynamicsLoss(LossModule):
    """Embedding reconstruction + goal-conditioned reward NLL + balanced KL (eq. (4)).

    For a ``(batch, time)`` slice the world model filters the embeddings with
    its posterior (:meth:`DeformNetWorldModel.observe`), then

    .. code-block:: text

        loss_embedding = sum_t ||e_{t+1} - e^_{t+1}||^2
        loss_reward    = sum_t -ln N(r_{t+1}; r^_{t+1}, 1) + const = sum_t (r_{t+1} - r^_{t+1})^2 / 2
        loss_kl        = sum_t max(free_nats, alpha * KL(sg(q) || p) + ...)   (see below)

    each summed over time as in eq. (4) and averaged over the batch.
    KL balancing (DreamerV2, which the paper follows) trains the prior
    ``p(z^|h)`` towards the posterior faster than the reverse:
    ``alpha * max(free, KL(sg(q) || p)) + (1 - alpha) * max(free, KL(q || sg(p)))``,
    each KL summed over the categoricals, the free-nats floor applied per step.
    The reward is the negative task cost, modelled as a unit-variance Gaussian
    (see :class:`~deformnet_rl.modules.rssm.GoalConditionedRewardPredictor` for
    why); the constant ``ln(2 pi) / 2`` per step is left out so a perfect fit
    scores 0.

    Args:
        world_model (DeformNetWorldModel): the model to train (encoder frozen:
            embeddings come from the data).
        kl_alpha (float, optional): KL balance ``alpha``. Defaults to 0.8 (DreamerV2).
        free_nats (float, optional): per-step floor on each KL term, in nats.
            Defaults to 1.0 (DreamerV3); 0 disables it.
        lambda_embedding, lambda_reward, lambda_kl (float, optional): term
            weights. Default to 1.0 (eq. (4) weighs them equally).
        lambda_prior (float, optional): weight of the one-step *prior* prediction
            terms: the same embedding error and reward NLL, but from the prior's
            most likely state ``z^_{t+1}`` (what planning imagines) instead of the
            posterior's. Eq. (4) trains the embedding and reward heads only on
            posterior states and the prior only through the KL, so a prior that
            ignores the action costs little; this term is the one-step case of
            PlaNet's latent overshooting, on the quantities a planner ranks actions
            by. Reported as ``loss_prior``. Defaults to 0.0 (eq. (4) as written).
        decode_initial (bool, optional): also reconstruct ``e_t`` from the *initial* posterior of every
            slice start and episode start (``is_init``), as DreamerV2 decodes every posterior state. Eq. (4)
            as written decodes only posteriors reached by a step, so the embedding head never sees the
            latent a planner starts from at an episode start: its decoding there was off by 3.1 embedding
            units against 0.46 elsewhere (Pile, held-out frames; README). Reported as
            ``loss_initial`` (weighted by ``lambda_embedding``). Defaults to ``False`` (eq. (4)).
        slice_len (int, optional): length of the slices when the input is the
            flat ``(batch * time,)`` sample of a ``SliceSampler``; the loss then
            reshapes it to ``(batch, time)``. Defaults to ``None`` (input must
            already be at least 2-D).

    Input keys (``set_keys`` renames them): ``embedding`` and
    ``("next", embedding)`` ``(B, T, E)``, ``action`` ``(B, T, A)``,
    ``goal_embedding`` ``(B, T, G)``, ``("next", reward)`` ``(B, T, 1)``,
    optional ``is_init`` ``(B, T, 1)``.

    Returns:
        TensorDict with ``loss_embedding``, ``loss_reward``, ``loss_kl`` (scalars
        with gradients) and detached diagnostics ``kl`` (mean ``KL(q || p)`` per
        step, nats), ``reward_mae`` and ``embedding_mse`` (per step, per sample).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> wm = DeformNetWorldModel(embedding_dim=6, action_dim=2, belief_dim=8, hidden_dim=16,
        ...                          num_categoricals=4, num_classes=4)
        >>> loss_fn = DeformNetDynamicsLoss(wm)
        >>> data = TensorDict({
        ...     "embedding": torch.randn(3, 5, 6), "action": torch.randn(3, 5, 2),
        ...     "goal_embedding": torch.randn(3, 5, 6),
        ...     "next": {"embedding": torch.randn(3, 5, 6), "reward": -torch.rand(3, 5, 1)},
        ... }, [3, 5])
        >>> losses = loss_fn(data)
        >>> total = losses["loss_embedding"] + losses["loss_reward"] + losses["loss_kl"]
        >>> total.backward()
        >>> sorted(losses.keys())
        ['embedding_mse', 'kl', 'loss_embedding', 'loss_kl', 'loss_reward', 'reward_mae']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            embedding (NestedKey): encoder embedding ``e_t``, read at the root
                and under ``"next"``. Defaults to ``"embedding"``.
            action (NestedKey): action ``a_t``. Defaults to ``"action"``.
            goal_embedding (NestedKey): goal embedding ``e_g``. Defaults to ``"goal_embedding"``.
            reward (NestedKey): reward (negative task cost), read under ``"next"``.
                Defaults to ``"reward"``.
            is_init (NestedKey): episode-start flag. Defaults to ``"is_init"``.
        """

        embedding: NestedKey = "embedding"
        action: NestedKey = "action"
        goal_embedding: NestedKey = "goal_embedding"
        reward: NestedKey = "reward"
        is_init: NestedKey = "is_init"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        world_model: DeformNetWorldModel,
        *,
        kl_alpha: float = 0.8,
        free_nats: float = 1.0,
        lambda_embedding: float = 1.0,
        lambda_reward: float = 1.0,
        lambda_kl: float = 1.0,
        lambda_prior: float = 0.0,
        decode_initial: bool = False,
        slice_len: int | None = None,
    ):
        super().__init__()
        if not isinstance(world_model, DeformNetWorldModel):
            raise TypeError(f"world_model: expected a DeformNetWorldModel, got {type(world_model).__name__}")
        if not 0.0 <= kl_alpha <= 1.0:
            raise ValueError(f"kl_alpha: expected a value in [0, 1], got {kl_alpha}")
        if free_nats < 0:
            raise ValueError(f"free_nats: expected a value >= 0, got {free_nats}")
        if slice_len is not None and slice_len < 1:
            raise ValueError(f"slice_len: expected a positive integer or None, got {slice_len}")
        self.world_model = world_model
        self.kl_alpha = kl_alpha
        self.free_nats = free_nats
        self.lambda_embedding = lambda_embedding
        self.lambda_reward = lambda_reward
        self.lambda_kl = lambda_kl
        if lambda_prior < 0:
            raise ValueError(f"lambda_prior: expected a value >= 0, got {lambda_prior}")
        self.lambda_prior = lambda_prior
        if not isinstance(decode_initial, bool):
            raise TypeError(f"decode_initial: expected a bool, got {type(decode_initial).__name__}")
        self.decode_initial = decode_initial
        self.slice_len = slice_len

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _canonical(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Map the configured keys onto the names :meth:`DeformNetWorldModel.observe` reads."""
        if tensordict.ndim == 1:
            if self.slice_len is None:
                raise ValueError(
                    f"DeformNetDynamicsLoss: expected a (batch, time) tensordict, got batch size "
                    f"{tuple(tensordict.batch_size)}; reshape SliceSampler samples to (-1, slice_len) or "
                    "pass slice_len to the loss"
                )
            if tensordict.shape[0] % self.slice_len:
                raise ValueError(f"DeformNetDynamicsLoss: {tensordict.shape[0]} samples do not split into slices "
                                 f"of slice_len={self.slice_len}")
            tensordict = tensordict.reshape(-1, self.slice_len)
        elif tensordict.ndim < 1:
            raise ValueError("DeformNetDynamicsLoss: expected a (batch, time) tensordict, got a 0-dim one")
        keys = self.tensor_keys
        missing = [
            key for key in (keys.embedding, keys.action, keys.goal_embedding, ("next", keys.embedding),
                            ("next", keys.reward))
            if tensordict.get(key, None) is None
        ]
        if missing:
            raise ValueError(f"DeformNetDynamicsLoss: missing entries {missing}; present keys are "
                             f"{sorted(map(str, tensordict.keys(True, True)))}")
        source = {
            "embedding": tensordict.get(keys.embedding),
            "action": tensordict.get(keys.action),
            "goal_embedding": tensordict.get(keys.goal_embedding),
            "next": {
                "embedding": tensordict.get(("next", keys.embedding)),
                "reward": tensordict.get(("next", keys.reward)),
            },
        }
        is_init = tensordict.get(keys.is_init, None)
        if is_init is not None:
            source["is_init"] = is_init
        return TensorDict(source, tensordict.batch_size, device=tensordict.device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        data = self._canonical(tensordict)
        model = self.world_model
        shape = data.batch_size
        goal = data.get("goal_embedding")
        reward = data.get(("next", "reward"))
        if goal.shape != (*shape, model.goal_embedding_dim):
            raise ValueError(f"DeformNetDynamicsLoss: goal_embedding: expected shape "
                             f"{(*shape, model.goal_embedding_dim)}, got {tuple(goal.shape)}")
        if reward.shape != (*shape, 1):
            raise ValueError(f"DeformNetDynamicsLoss: ('next', reward): expected shape {(*shape, 1)}, "
                             f"got {tuple(reward.shape)}")
        check_finite(goal, "DeformNetDynamicsLoss: goal_embedding")
        check_finite(reward, "DeformNetDynamicsLoss: ('next', reward)")

        out = model.observe(data)
        next_belief = out.get(("next", "belief"))
        next_state = out.get(("next", "state"))
        target_embedding = data.get(("next", "embedding"))

        # eq. (4), first term: Gaussian embedding predictor -> squared error.
        predicted_embedding = model.embedding_predictor(next_belief, next_state)
        embedding_error = (predicted_embedding - target_embedding).pow(2).sum(-1)
        # eq. (4), second term: -ln p(r | h, z, e_g) of a unit-variance Gaussian, constant dropped.
        predicted_reward = model.reward_predictor(next_belief, next_state, goal, predicted_embedding)
        reward_error = predicted_reward - reward
        reward_nll = 0.5 * reward_error.pow(2).squeeze(-1)

        # eq. (4), third term, with KL balancing: the sg() halves route the gradient.
        post_log = _unimix_log_probs(out.get(("next", "posterior_logits")), model.unimix)
        prior_log = _unimix_log_probs(out.get(("next", "prior_logits")), model.unimix)
        post = post_log.exp()
        kl_dynamics = (post.detach() * (post_log.detach() - prior_log)).sum((-1, -2))
        kl_representation = (post * (post_log - prior_log.detach())).sum((-1, -2))
        kl_balanced = (self.kl_alpha * kl_dynamics.clamp_min(self.free_nats)
                       + (1.0 - self.kl_alpha) * kl_representation.clamp_min(self.free_nats))

        def sum_time_mean_batch(value: torch.Tensor) -> torch.Tensor:
            return value.sum(-1).mean()

        extra = {}
        if self.lambda_prior > 0:
            prior_state = model.prior_mode(out.get(("next", "prior_logits")))
            prior_embedding = model.embedding_predictor(next_belief, prior_state)
            prior_embedding_error = (prior_embedding - target_embedding).pow(2).sum(-1)
            prior_reward_error = model.reward_predictor(next_belief, prior_state, goal, prior_embedding) - reward
            prior_terms = prior_embedding_error + 0.5 * prior_reward_error.pow(2).squeeze(-1)
            extra["loss_prior"] = self.lambda_prior * sum_time_mean_batch(prior_terms)
            extra["prior_reward_mae"] = prior_reward_error.detach().abs().mean()
        if self.decode_initial:
            # the latents observe() started from e_t alone: every slice's first step and each restart.
            initial = torch.zeros(*shape, dtype=torch.bool, device=goal.device)
            initial[..., 0] = True
            is_init = data.get("is_init", None)
            if is_init is not None:
                initial = initial | is_init.reshape(*shape).to(torch.bool)
            decoded = model.embedding_predictor(out.get("belief"), out.get("state"))
            initial_error = (decoded - data.get("embedding")).pow(2).sum(-1) * initial
            extra["loss_initial"] = self.lambda_embedding * sum_time_mean_batch(initial_error)
            extra["initial_embedding_mse"] = (initial_error.detach().sum() / initial.sum())

        return TensorDict(
            {
                **extra,
                "loss_embedding": self.lambda_embedding * sum_time_mean_batch(embedding_error),
                "loss_reward": self.lambda_reward * sum_time_mean_batch(reward_nll),
                "loss_kl": self.lambda_kl * sum_time_mean_batch(kl_balanced),
                "kl": kl_dynamics.detach().mean(),
                "reward_mae": reward_error.detach().abs().mean(),
                "embedding_mse": embedding_error.detach().mean(),
            },
            [],
        )

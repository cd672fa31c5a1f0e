"""RSSM parts of DeformNet's dynamics model (paper eq. (3)).

The recurrent state-space model runs in the latent space of the frozen
PointNet encoder. Its five parts, in the paper's words:

.. code-block:: text

    recurrent model       h_t  = f(h_{t-1}, z_{t-1}, a_{t-1})   CategoricalRSSMPrior
    transition predictor  z^_t ~ p(z^_t | h_t)                   CategoricalRSSMPrior
    representation model  z_t  ~ q(z_t | h_t, e_t)              RSSMPosteriorV3 (TorchRL)
    embedding predictor   e^_t ~ p(e^_t | h_t, z_t)              EmbeddingPredictor
    reward predictor      r^_t ~ p(r^_t | h_t, z_t, e_g)         GoalConditionedRewardPredictor

``h_t`` is the ``belief`` (deterministic GRU state) and ``z_t`` the ``state``
(stochastic, ``num_categoricals`` one-hot categoricals flattened to
``num_categoricals * num_classes``, straight-through gradients).

TorchRL's DreamerV3 prior and posterior are reused as they are; the prior is
subclassed only because its ``torch.nn.GRUCell`` accepts 1-D or 2-D input,
while planners and sequence losses feed ``(batch, candidates, ...)`` shapes.
"""
from __future__ import annotations

import torch
from torch import nn
from torchrl.modules import MLP
from torchrl.modules.models.model_based import RSSMPosteriorV3, RSSMPriorV3

__all__ = [
    "CategoricalRSSMPrior",
    "RSSMPosteriorV3",
    "EmbeddingPredictor",
    "GoalConditionedRewardPredictor",
]


class CategoricalRSSMPrior(RSSMPriorV3):
    """Recurrent model and transition predictor of eq. (3), for any leading batch dims.

    Computes ``h_t = GRU(h_{t-1}, MLP([z_{t-1}, a_{t-1}]))`` and the prior
    ``p(z^_t | h_t) = Cat(MLP(h_t))``, sampling a straight-through one-hot state.
    Identical to :class:`torchrl.modules.RSSMPriorV3` (same parameters, same
    outputs) except that inputs may carry any number of leading dims: they are
    flattened around the GRU cell, which only takes 1-D/2-D input.

    Args:
        action_dim (int): size of the (flat) action vector ``a_t``.
        hidden_dim (int, optional): width of the projector MLPs. Defaults to 200.
        belief_dim (int, optional): size of ``h_t``. Defaults to 200.
        num_categoricals (int, optional): number of categorical variables in
            ``z_t``. Defaults to 32 (DreamerV2/V3).
        num_classes (int, optional): classes per categorical. Defaults to 32.
        unimix (float, optional): fraction of uniform probability mixed into the
            categorical before sampling, which keeps every class reachable and
            the KL finite. Defaults to 0.01 (DreamerV3).
        action_frequencies (int, optional): ``L > 0`` feeds the action to the
            recurrent model as ``[a, sin(2^k pi a), cos(2^k pi a)]_{k < L}`` (NeRF's
            positional encoding) instead of raw: the tasks' actions are positions
            (where to pinch or poke) whose effect on the shape is far from linear,
            and two raw numbers next to the 1024-d one-hot state barely move the
            first layer. Defaults to 0 (raw, as in DreamerV3).

    Inputs:
        state: ``(..., num_categoricals * num_classes)`` float, ``z_{t-1}``.
        belief: ``(..., belief_dim)`` float, ``h_{t-1}``.
        action: ``(..., action_dim)`` float, ``a_{t-1}``.

    Returns:
        prior_logits ``(..., num_categoricals, num_classes)``, state
        ``(..., num_categoricals * num_classes)`` (sampled ``z^_t``), belief
        ``(..., belief_dim)`` (``h_t``).

    Examples:
        >>> import torch
        >>> prior = CategoricalRSSMPrior(action_dim=2, hidden_dim=16, belief_dim=8,
        ...                              num_categoricals=4, num_classes=4)
        >>> logits, state, belief = prior(torch.zeros(5, 3, 16), torch.zeros(5, 3, 8),
        ...                               torch.zeros(5, 3, 2))
        >>> logits.shape, state.shape, belief.shape
        (torch.Size([5, 3, 4, 4]), torch.Size([5, 3, 16]), torch.Size([5, 3, 8]))
    """

    def __init__(
        self,
        action_dim: int,
        hidden_dim: int = 200,
        belief_dim: int = 200,
        num_categoricals: int = 32,
        num_classes: int = 32,
        unimix: float = 0.01,
        device: torch.device | str | None = None,
        action_frequencies: int = 0,
    ):
        if action_dim < 1:
            raise ValueError(f"action_dim: expected a positive integer, got {action_dim}")
        if action_frequencies < 0:
            raise ValueError(f"action_frequencies: expected >= 0, got {action_frequencies}")
        super().__init__(
            action_shape=(action_dim,),
            hidden_dim=hidden_dim,
            rnn_hidden_dim=belief_dim,
            num_categoricals=num_categoricals,
            num_classes=num_classes,
            action_dim=action_dim * (1 + 2 * action_frequencies),
            unimix=unimix,
            device=device,
        )
        self.action_frequencies = action_frequencies
        self.action_dim = action_dim
        self.belief_dim = belief_dim
        self.state_dim = num_categoricals * num_classes

    def encode_action(self, action: torch.Tensor) -> torch.Tensor:
        """The action as the recurrent model reads it (see ``action_frequencies``)."""
        if self.action_frequencies == 0:
            return action
        scales = torch.pi * 2.0 ** torch.arange(self.action_frequencies, device=action.device, dtype=action.dtype)
        angles = (action[..., None] * scales).flatten(-2)
        return torch.cat([action, torch.sin(angles), torch.cos(angles)], dim=-1)

    def _update_belief(self, state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        # The GRU cell rejects >2-D input; flattening keeps one code path for
        # filtering (batch, time), planning (batch, candidates) and acting.
        if action.shape[-1] == self.action_dim:
            action = self.encode_action(action.to(belief.dtype))
        batch_shape = belief.shape[:-1]
        if len(batch_shape) == 1:
            return super()._update_belief(state, belief, action)
        flat = super()._update_belief(
            state.reshape(-1, state.shape[-1]),
            belief.reshape(-1, belief.shape[-1]),
            action.reshape(-1, action.shape[-1]),
        )
        return flat.reshape(*batch_shape, flat.shape[-1])


def _silu_mlp(in_features: int, out_features: int, hidden_dim: int, depth: int) -> MLP:
    # SiLU as in the RSSM's own projectors (TorchRL's DreamerV3 prior and posterior)
    return MLP(in_features=in_features, out_features=out_features, depth=depth, num_cells=hidden_dim,
               activation_class=nn.SiLU)


class EmbeddingPredictor(nn.Module):
    """Embedding predictor ``p(e^_t | h_t, z_t)`` of eq. (3): the mean of a unit-variance Gaussian.

    Its negative log-likelihood is the squared error ``||e_t - e^_t||^2`` of
    eq. (4) up to a factor and a constant, so the module returns the mean only.

    Args:
        belief_dim (int): size of ``h_t``.
        state_dim (int): size of the flat ``z_t``.
        embedding_dim (int): size of the PointNet embedding ``e_t``.
        hidden_dim (int, optional): MLP width. Defaults to 200.
        depth (int, optional): number of hidden layers. Defaults to 2.

    Inputs:
        belief: ``(..., belief_dim)``; state: ``(..., state_dim)``.

    Returns:
        ``(..., embedding_dim)`` predicted embedding ``e^_t``.

    Examples:
        >>> import torch
        >>> head = EmbeddingPredictor(belief_dim=8, state_dim=16, embedding_dim=6, hidden_dim=32)
        >>> head(torch.zeros(4, 7, 8), torch.zeros(4, 7, 16)).shape
        torch.Size([4, 7, 6])
    """

    def __init__(self, belief_dim: int, state_dim: int, embedding_dim: int, hidden_dim: int = 200, depth: int = 2):
        super().__init__()
        self.embedding_dim = embedding_dim
        self.net = _silu_mlp(belief_dim + state_dim, embedding_dim, hidden_dim, depth)

    def forward(self, belief: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([belief, state], dim=-1))


class GoalConditionedRewardPredictor(nn.Module):
    """Reward predictor ``p(r^_t | h_t, z_t, e_g)`` of eq. (3), conditioned on the goal embedding.

    The reward is the negative task cost (CD, EMD, SIoU or D2CD against the
    goal). It is modelled as a unit-variance Gaussian whose mean this module
    returns, as in DreamerV2, whose RSSM and KL balancing the paper adopts:
    the task costs are bounded and of order 1e-3..1 (metres or IoU), so the
    heavy-tailed scale problems that DreamerV3's symlog two-hot head solves do
    not arise, and a scalar mean gives the planner's gradient step a smooth,
    binless reward to follow.

    Args:
        belief_dim (int): size of ``h_t``.
        state_dim (int): size of the flat ``z_t``.
        goal_embedding_dim (int): size of the goal embedding ``e_g``.
        hidden_dim (int, optional): MLP width. Defaults to 200.
        depth (int, optional): number of hidden layers. Defaults to 2.
        embedding_predictor (EmbeddingPredictor, optional): if given, the head also reads
            ``e^_t - e_g`` and its square, with ``e^_t`` this predictor's embedding of ``(h_t, z_t)`` (still
            a function of ``h_t, z_t, e_g`` only). Defaults to None (the paper's plain concatenation).

    Inputs:
        belief: ``(..., belief_dim)``; state: ``(..., state_dim)``;
        goal_embedding: ``(..., goal_embedding_dim)``.

    Returns:
        ``(..., 1)`` predicted reward mean.

    Examples:
        >>> import torch
        >>> head = GoalConditionedRewardPredictor(belief_dim=8, state_dim=16, goal_embedding_dim=6,
        ...                                       hidden_dim=32)
        >>> head(torch.zeros(3, 8), torch.zeros(3, 16), torch.zeros(3, 6)).shape
        torch.Size([3, 1])
    """

    def __init__(
        self, belief_dim: int, state_dim: int, goal_embedding_dim: int, hidden_dim: int = 200, depth: int = 2,
        embedding_predictor: EmbeddingPredictor | None = None,
    ):
        super().__init__()
        extra = 0
        if embedding_predictor is not None:
            if embedding_predictor.embedding_dim != goal_embedding_dim:
                raise ValueError(f"embedding_predictor: predicts {embedding_predictor.embedding_dim}-d embeddings, "
                                 f"the goal embedding is {goal_embedding_dim}-d; they must match to be compared")
            extra = 2 * goal_embedding_dim
        # kept in a tuple, not registered: the world model owns the predictor and its parameters
        self._compare = (embedding_predictor,) if embedding_predictor is not None else ()
        self.net = _silu_mlp(belief_dim + state_dim + goal_embedding_dim + extra, 1, hidden_dim, depth)

    def forward(self, belief: torch.Tensor, state: torch.Tensor, goal_embedding: torch.Tensor,
                predicted_embedding: torch.Tensor | None = None) -> torch.Tensor:
        """``predicted_embedding``: the embedding predictor's output for ``(belief, state)`` when the caller
        already has it (it is computed here otherwise); read only with ``embedding_predictor``."""
        inputs = [belief, state, goal_embedding]
        if self._compare:
            # the predicted embedding's difference to the goal, as explicit inputs: the head then compares
            # two embeddings instead of having to learn the comparison for every goal from (h, z, e_g)
            if predicted_embedding is None:
                predicted_embedding = self._compare[0](belief, state)
            difference = predicted_embedding - goal_embedding
            inputs += [difference, difference.square()]
        return self.net(torch.cat(inputs, dim=-1))

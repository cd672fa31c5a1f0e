"""Hindsight goal relabeling for the goal-conditioned reward head.

The task gives a handful of training goals; a reward head trained only on them has never seen the test
goals. Any stored state can serve as a goal instead, with its true cost computed from the stored
(privileged) particles: :class:`GoalRelabeler` rewrites ``goal_embedding`` and ``("next", "reward")`` of a
share of the sampled sequences with a goal drawn from a pool of stored states, so the reward head learns
``r(state, goal)`` over many goals (hindsight experience replay, Andrychowicz et al. 2017, with goals taken
from anywhere in the buffer rather than only from the same trajectory).

Pooled goals are rarely close to the state they are paired with, while planning is decided among states
close to the goal. ``future_fraction`` adds HER's own "future" goals: the sequence's own last next state,
whose cost against each step of the sequence is computed from the batch's particles (0 at the last step),
so the head also sees the states next to their goal.
"""
from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase

__all__ = ["GoalRelabeler"]


class GoalRelabeler:
    """Replace the goal of a share of ``(batch, time)`` sequences by a pooled stored state.

    Args:
        fraction: share of the sequences of a batch that get a pooled goal (the others keep the task's).
        reward_scale: factor applied to ``-cost`` (the recipe trains on rewards in centimetres).
        seed: seed of the draws.
        future_fraction: share of the sequences that get their own last next state as goal (HER "future");
            drawn among the sequences that did not get a pooled goal. Needs ``("next", "particles")`` and
            ``("next", "embedding")`` in the batch, and ``cost_fn``.
        cost_fn: ``(particles (n, P, 3), goal_particles (n, P, 3)) -> (n,)`` task cost (metres), e.g.
            :func:`deformnet_rl.metrics.chamfer_distance`.

    Call :meth:`set_pool` with the pool's goal embeddings ``(G, E)`` and the cost matrix ``(N, G)`` of
    every stored frame's next state against every pool goal (row = the frame's ``frame_index``), then
    call the relabeler on batches that carry ``frame_index`` ``(B, T)`` or ``(B, T, 1)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> relabel = GoalRelabeler(fraction=1.0, reward_scale=100.0)
        >>> relabel.set_pool(torch.eye(3), torch.tensor([[0.0, 0.01, 0.02], [0.01, 0.0, 0.03]]))
        >>> batch = TensorDict({"frame_index": torch.tensor([[0, 1]]), "goal_embedding": torch.zeros(1, 2, 3),
        ...                     "next": {"reward": torch.zeros(1, 2, 1)}}, [1, 2])
        >>> out = relabel(batch)
        >>> bool((out["goal_embedding"].sum(-1) == 1).all()), out["next", "reward"].shape
        (True, torch.Size([1, 2, 1]))
    """

    def __init__(self, fraction: float = 0.5, *, reward_scale: float = 1.0, seed: int = 0,
                 future_fraction: float = 0.0, cost_fn: Callable | None = None):
        for name, value in (("fraction", fraction), ("future_fraction", future_fraction)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}: expected a value in [0, 1], got {value}")
        if fraction + future_fraction > 1.0:
            raise ValueError(f"fraction + future_fraction: expected at most 1, got {fraction + future_fraction}")
        if future_fraction > 0 and cost_fn is None:
            raise ValueError("future_fraction > 0 needs cost_fn, the task cost between two particle sets")
        self.fraction = float(fraction)
        self.future_fraction = float(future_fraction)
        self.cost_fn = cost_fn
        self.reward_scale = float(reward_scale)
        self.generator = torch.Generator().manual_seed(seed)
        self.goal_embeddings: torch.Tensor | None = None
        self.costs: torch.Tensor | None = None

    @property
    def ready(self) -> bool:
        return (self.goal_embeddings is not None and self.fraction > 0) or self.future_fraction > 0

    def set_pool(self, goal_embeddings: torch.Tensor, costs: torch.Tensor) -> None:
        """Set the pool: goal embeddings ``(G, E)`` and costs ``(N, G)`` (metres, or the task's unit)."""
        goal_embeddings, costs = torch.as_tensor(goal_embeddings).float(), torch.as_tensor(costs).float()
        if goal_embeddings.ndim != 2 or costs.ndim != 2 or costs.shape[1] != goal_embeddings.shape[0]:
            raise ValueError(f"set_pool: expected goal_embeddings (G, E) and costs (N, G), got "
                             f"{tuple(goal_embeddings.shape)} and {tuple(costs.shape)}")
        if goal_embeddings.shape[0] == 0:
            raise ValueError("set_pool: the goal pool is empty")
        if not bool(torch.isfinite(costs).all()) or not bool(torch.isfinite(goal_embeddings).all()):
            raise ValueError("set_pool: non-finite costs or goal embeddings")
        self.goal_embeddings, self.costs = goal_embeddings, costs

    def update_embeddings(self, goal_embeddings: torch.Tensor) -> None:
        """New embeddings of the same pool (after the encoder changed)."""
        if self.goal_embeddings is None or goal_embeddings.shape != self.goal_embeddings.shape:
            raise ValueError("update_embeddings: call set_pool first, with the same pool size")
        self.goal_embeddings = goal_embeddings.float()

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if not self.ready:
            return batch
        if batch.ndim != 2:
            raise ValueError(f"GoalRelabeler: expected a (batch, time) tensordict, got batch size {tuple(batch.batch_size)}")
        B, T = batch.batch_size
        draw = torch.rand(B, generator=self.generator)
        pooled_rows = draw < self.fraction if self.goal_embeddings is not None else torch.zeros(B, dtype=torch.bool)
        future_rows = (draw >= self.fraction) & (draw < self.fraction + self.future_fraction)
        goals = torch.randint(self.goal_embeddings.shape[0], (B,), generator=self.generator) \
            if self.goal_embeddings is not None else None
        if not bool(pooled_rows.any()) and not bool(future_rows.any()):
            return batch
        goal_embedding = batch.get("goal_embedding").clone()
        reward = batch.get(("next", "reward")).clone()
        if bool(pooled_rows.any()):
            index = batch.get("frame_index", None)
            if index is None:
                raise ValueError("GoalRelabeler: the batch has no 'frame_index' entry (store it at collection)")
            index = index.reshape(batch.batch_size).long()
            if int(index.max()) >= self.costs.shape[0]:
                raise ValueError(f"GoalRelabeler: frame_index {int(index.max())} beyond the cost matrix's "
                                 f"{self.costs.shape[0]} rows; call set_pool after the buffer grew")
            rows = pooled_rows.nonzero()[:, 0]
            goal_embedding[rows] = self.goal_embeddings[goals[rows]][:, None, :].expand(-1, T, -1).to(goal_embedding)
            pooled = -self.costs[index[rows], goals[rows][:, None]] * self.reward_scale  # (b, T)
            reward[rows] = pooled[..., None].to(reward)
        if bool(future_rows.any()):
            for key in (("next", "particles"), ("next", "embedding")):
                if key not in batch.keys(include_nested=True):
                    raise ValueError(f"GoalRelabeler: future goals need {key} in the batch")
            rows = future_rows.nonzero()[:, 0]
            particles = batch.get(("next", "particles"))[rows]  # (b, T, P, 3)
            last = batch.get(("next", "embedding"))[rows, -1]  # (b, E)
            goal_embedding[rows] = last[:, None, :].expand(-1, T, -1).to(goal_embedding)
            b, P = particles.shape[0], particles.shape[-2]
            goal_particles = particles[:, -1:].expand(-1, T, -1, -1)
            cost = torch.as_tensor(self.cost_fn(particles.reshape(b * T, P, 3), goal_particles.reshape(b * T, P, 3)))
            reward[rows] = (-cost.reshape(b, T, 1) * self.reward_scale).to(reward)
        batch.set("goal_embedding", goal_embedding)
        batch.set(("next", "reward"), reward)
        return batch

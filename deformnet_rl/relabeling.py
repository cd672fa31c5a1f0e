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

:class:`GoalPool` keeps the pool and its cost matrix (every stored state against every pool goal) across the
buffer's growth: a reservoir, so that a grown buffer costs only its new rows and the goals that entered.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase

__all__ = ["GoalPool", "GoalRelabeler"]


class GoalPool:
    """A pool of stored states to serve as relabeled goals, and the true cost of every stored state to each.

    The pool is a reservoir (Vitter's algorithm R): the first :meth:`update` draws ``size`` states uniformly, and
    each state stored after it enters with probability ``size / (its index + 1)`` in the place of a uniformly
    drawn one, so the pool stays a uniform draw of everything stored. When the storage grew from ``n0`` to ``n``
    states, only the new rows (``n - n0`` states against the pool) and the old rows against the goals that
    entered are computed; the rest of the matrix is kept. Growing from 320 to 360 stored states with 64 goals,
    that is a fifth of the pairs of a full recomputation (``benchmarks/relabel_pool.py``: 4.8x faster on
    Pinch's particle sets). A storage that shrank (a resume truncates it) starts over with a fresh draw.

    Written here because the pool must index the cost matrix by the storage's own rows (``frame_index``), which
    TorchRL's samplers do not expose; the costs themselves come from ``pairwise_cost``, e.g.
    :func:`deformnet_rl.diagnostics.pairwise_chamfer`.

    Args:
        size: goals in the pool (fewer while fewer states are stored).
        pairwise_cost: ``(a (A, P, 3), b (B, P, 3)) -> (A, B)`` costs, in the task's unit.
        seed: the draws of update ``k`` use ``seed + len(storage)``, so every process draws the same pool.
        key: the entry of the stored states whose costs are compared.

    Attributes:
        indices: ``(G,)`` storage rows of the goals; ``costs``: ``(N, G)`` float64; ``pairs``: pairs computed.

    Examples:
        >>> import numpy as np, torch
        >>> from tensordict import TensorDict
        >>> from deformnet_rl.diagnostics import pairwise_chamfer
        >>> stored = TensorDict({"next": {"particles": torch.rand(12, 5, 3)}}, [12])
        >>> pool = GoalPool(4, pairwise_chamfer)
        >>> pool.update(stored[:8]), pool.update(stored[:8]), pool.update(stored)
        (True, False, True)
        >>> np.allclose(pool.costs, pairwise_chamfer(stored["next", "particles"], stored[pool.indices]["next", "particles"]))
        True
    """

    def __init__(self, size: int, pairwise_cost: Callable, *, seed: int = 0,
                 key: tuple[str, ...] | str = ("next", "particles")):
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"GoalPool: size expected a positive integer, got {size!r}")
        self.size, self.pairwise_cost, self.seed, self.key = size, pairwise_cost, int(seed), key
        self.n: int | None = None
        self.indices: torch.Tensor | None = None
        self.costs: torch.Tensor | None = None
        self.pairs = 0

    def update(self, storage, *, compute: bool = True, share: Callable | None = None) -> bool:
        """Bring the pool and its matrix up to ``storage`` (indexable by a ``LongTensor``, with ``len``).

        ``compute=False`` draws the same pool without computing costs, and ``share`` (``costs or None -> costs``,
        e.g. a broadcast from the process that computed them) supplies the matrix: for ranks other than 0.
        Returns whether anything changed.
        """
        n = len(storage)
        if n == 0:
            raise ValueError("GoalPool.update: the storage is empty")
        if n == self.n:
            return False
        g = torch.Generator().manual_seed(self.seed + n)
        n0 = self.n
        costs = None
        if n0 is None or n0 > n:  # first call, or the storage shrank: a fresh uniform draw, the whole matrix
            chosen = torch.randperm(n, generator=g)[: min(self.size, n)]
            if compute:
                states = storage[torch.arange(n)][self.key]
                costs = self._cost(states, states[chosen])
            computed = n * len(chosen)
        else:
            chosen, entered = self._draw(n0, n, g)
            if compute:
                goals = storage[chosen][self.key]
                costs = np.zeros((n, len(chosen)))
                kept = sorted(set(range(len(chosen))) - set(entered))
                costs[:n0, kept] = self.costs.numpy()[:, kept]
                costs[n0:] = self._cost(storage[torch.arange(n0, n)][self.key], goals)
                if entered:
                    costs[:n0, entered] = self._cost(storage[torch.arange(n0)][self.key], goals[entered])
            computed = (n - n0) * len(chosen) + n0 * len(entered)
        if share is not None:
            costs = share(costs)
        if costs is None:
            raise ValueError("GoalPool.update: compute=False needs share, which supplies the costs")
        self.costs = torch.as_tensor(np.asarray(costs, dtype=np.float64))
        self.indices, self.n = chosen, n
        self.pairs += computed
        return True

    def _draw(self, n0: int, n: int, g: torch.Generator) -> tuple[torch.Tensor, list[int]]:
        """Algorithm R over the new rows ``n0 .. n - 1``: the grown pool and its slots that took a new row."""
        chosen = list(self.indices.tolist())
        entered: set[int] = set()
        for index in range(n0, n):
            if len(chosen) < self.size:  # not full yet: fewer than `size` states were stored before
                chosen.append(index)
                entered.add(len(chosen) - 1)
                continue
            slot = int(torch.randint(index + 1, (1,), generator=g))
            if slot < self.size:
                chosen[slot] = index
                entered.add(slot)
        return torch.tensor(chosen, dtype=torch.long), sorted(entered)

    def _cost(self, a, b) -> np.ndarray:
        return np.asarray(self.pairwise_cost(a, b), dtype=np.float64)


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

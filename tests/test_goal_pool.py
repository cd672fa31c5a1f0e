"""The recipe's relabeling pool (``update_goal_pool``): a reservoir whose cost matrix grows with the buffer.

When the buffer grows, only the new rows and the old rows against the goals that entered are computed; the
matrix must equal a full recomputation on the same pool, and the pool must stay a uniform draw of
everything stored.
"""
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from deformnet_recipes.deformnet.deformnet import update_goal_pool
from deformnet_rl.diagnostics import pairwise_chamfer
from deformnet_rl.relabeling import GoalRelabeler


def _stored(n: int, points: int = 16, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"next": {"particles": torch.rand(n, points, 3, generator=g),
                                "embedding": torch.randn(n, 4, generator=g)}}, [n])


class _Counting:
    """``pairwise_chamfer`` that records the shape of every matrix it was asked for."""

    def __init__(self):
        self.calls = []

    def __call__(self, a, b):
        self.calls.append((len(a), len(b)))
        return pairwise_chamfer(a, b)


def test_a_grown_pool_equals_a_full_recomputation_and_computes_only_the_new_pairs():
    stored, cost = _stored(60), _Counting()
    relabeler, cache = GoalRelabeler(fraction=0.5), {}
    update_goal_pool(relabeler, stored[:30], 8, seed=0, costs_done=cache, pairwise_cost=cost)
    assert cost.calls == [(30, 8)] and cache["pairs"] == 240
    first_pool = cache["pool"].clone()
    update_goal_pool(relabeler, stored[:30], 8, seed=0, costs_done=cache, pairwise_cost=cost)
    assert len(cost.calls) == 1, "an unchanged buffer recomputed the matrix"

    update_goal_pool(relabeler, stored, 8, seed=0, costs_done=cache, pairwise_cost=cost)
    pool = cache["pool"]
    entered = int((pool != first_pool).sum())
    assert bool((pool[pool != first_pool] >= 30).all()), "a goal that entered is not one of the new states"
    assert 0 < entered < 8, f"{entered} of 8 goals entered (expected about 8 ln 2 = 5.5); pick another seed"
    expected = pairwise_chamfer(stored["next", "particles"], stored[pool]["next", "particles"])
    np.testing.assert_allclose(cache["costs"].numpy(), expected, rtol=1e-12)
    assert cost.calls[1:] == [(30, 8), (30, entered)]
    assert cache["pairs"] == 240 + 30 * 8 + 30 * entered
    torch.testing.assert_close(relabeler.goal_embeddings, stored[pool]["next", "embedding"])
    assert tuple(relabeler.costs.shape) == (60, 8)


def test_the_pool_fills_up_first_and_a_shrunk_buffer_starts_over():
    stored, cost = _stored(20), _Counting()
    relabeler, cache = GoalRelabeler(fraction=0.5), {}
    update_goal_pool(relabeler, stored[:5], 8, seed=1, costs_done=cache, pairwise_cost=cost)
    assert sorted(cache["pool"].tolist()) == [0, 1, 2, 3, 4]
    update_goal_pool(relabeler, stored[:12], 8, seed=1, costs_done=cache, pairwise_cost=cost)
    assert len(cache["pool"]) == 8 and len(set(cache["pool"].tolist())) == 8
    np.testing.assert_allclose(cache["costs"].numpy(), pairwise_chamfer(
        stored[:12]["next", "particles"], stored[cache["pool"]]["next", "particles"]), rtol=1e-12)
    update_goal_pool(relabeler, stored[:10], 8, seed=1, costs_done=cache, pairwise_cost=cost)
    assert cost.calls[-1] == (10, 8) and tuple(cache["costs"].shape) == (10, 8)


def test_the_reservoir_keeps_the_pool_a_uniform_draw_of_everything_stored():
    # every index's share of the draws should be pool / n, old and new states alike
    stored = _stored(60, points=2)
    counts = np.zeros(60)
    for seed in range(400):
        cache = {}
        update_goal_pool(GoalRelabeler(fraction=0.5), stored[:30], 8, seed=seed, costs_done=cache,
                         pairwise_cost=lambda a, b: np.zeros((len(a), len(b))))
        update_goal_pool(GoalRelabeler(fraction=0.5), stored, 8, seed=seed, costs_done=cache,
                         pairwise_cost=lambda a, b: np.zeros((len(a), len(b))))
        counts[cache["pool"].numpy()] += 1
    expected = 400 * 8 / 60  # 53.3 per index; the mean of 30 indices has a std of about 1.3
    assert abs(counts[:30].mean() - expected) < 6 and abs(counts[30:].mean() - expected) < 6, counts


def test_the_pool_benchmark_runs_and_checks_the_reservoir_against_the_full_matrix():
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "relabel_pool.py"
    out = subprocess.run([sys.executable, str(script), "--states", "12", "--pool", "8", "--particles", "16",
                          "--baseline-pairs", "4", "--growth", "12", "20"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "| given | 12 x 8 |" in out.stdout and "| given: 12 -> 20 |" in out.stdout
    bad = subprocess.run([sys.executable, str(script), "--growth", "20", "12"], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2 and "--growth: expected 1 <= BEFORE < AFTER, got 20 12" in bad.stderr

"""The relabeling pool (``GoalPool``, used by the recipe's ``update_goal_pool``): a reservoir whose cost matrix
grows with the buffer.

When the buffer grows, only the new rows and the old rows against the goals that entered are computed; the
matrix must equal a full recomputation on the same pool, and the pool must stay a uniform draw of
everything stored.
"""
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from script_runner import run_script
from tensordict import TensorDict

from deformnet_recipes.deformnet.deformnet import update_goal_pool
from deformnet_rl.diagnostics import pairwise_chamfer
from deformnet_rl.relabeling import GoalPool, GoalRelabeler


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
    relabeler, cache = GoalRelabeler(fraction=0.5), GoalPool(8, cost, seed=0)
    update_goal_pool(relabeler, stored[:30], cache)
    assert cost.calls == [(30, 8)] and cache.pairs == 240
    first_pool = cache.indices.clone()
    update_goal_pool(relabeler, stored[:30], cache)
    assert len(cost.calls) == 1, "an unchanged buffer recomputed the matrix"

    update_goal_pool(relabeler, stored, cache)
    pool = cache.indices
    entered = int((pool != first_pool).sum())
    assert bool((pool[pool != first_pool] >= 30).all()), "a goal that entered is not one of the new states"
    assert 0 < entered < 8, f"{entered} of 8 goals entered (expected about 8 ln 2 = 5.5); pick another seed"
    expected = pairwise_chamfer(stored["next", "particles"], stored[pool]["next", "particles"])
    np.testing.assert_allclose(cache.costs.numpy(), expected, rtol=1e-12)
    assert cost.calls[1:] == [(30, 8), (30, entered)]
    assert cache.pairs == 240 + 30 * 8 + 30 * entered
    torch.testing.assert_close(relabeler.goal_embeddings, stored[pool]["next", "embedding"])
    assert tuple(relabeler.costs.shape) == (60, 8)


def test_the_pool_fills_up_first_and_a_shrunk_buffer_starts_over():
    stored, cost = _stored(20), _Counting()
    relabeler, cache = GoalRelabeler(fraction=0.5), GoalPool(8, cost, seed=1)
    update_goal_pool(relabeler, stored[:5], cache)
    assert sorted(cache.indices.tolist()) == [0, 1, 2, 3, 4]
    update_goal_pool(relabeler, stored[:12], cache)
    assert len(cache.indices) == 8 and len(set(cache.indices.tolist())) == 8
    np.testing.assert_allclose(cache.costs.numpy(), pairwise_chamfer(
        stored[:12]["next", "particles"], stored[cache.indices]["next", "particles"]), rtol=1e-12)
    update_goal_pool(relabeler, stored[:10], cache)
    assert cost.calls[-1] == (10, 8) and tuple(cache.costs.shape) == (10, 8)


def test_the_reservoir_keeps_the_pool_a_uniform_draw_of_everything_stored():
    # every index's share of the draws should be pool / n, old and new states alike
    stored = _stored(60, points=2)
    counts = np.zeros(60)
    for seed in range(400):
        pool = GoalPool(8, lambda a, b: np.zeros((len(a), len(b))), seed=seed)
        pool.update(stored[:30])
        pool.update(stored)
        counts[pool.indices.numpy()] += 1
    expected = 400 * 8 / 60  # 53.3 per index; the mean of 30 indices has a std of about 1.3
    assert abs(counts[:30].mean() - expected) < 6 and abs(counts[30:].mean() - expected) < 6, counts


def test_a_rank_that_does_not_compute_takes_the_shared_matrix_and_bad_pools_are_named():
    stored = _stored(20)
    main, other = GoalPool(4, pairwise_chamfer, seed=3), GoalPool(4, pairwise_chamfer, seed=3)
    for n in (10, 20):
        main.update(stored[:n])
        other.update(stored[:n], compute=False, share=lambda costs: main.costs.numpy())
        assert torch.equal(main.indices, other.indices) and torch.equal(main.costs, other.costs)
    with pytest.raises(ValueError, match="compute=False needs share"):
        GoalPool(4, pairwise_chamfer).update(stored, compute=False)
    with pytest.raises(ValueError, match="the storage is empty"):
        GoalPool(4, pairwise_chamfer).update(stored[:0])
    with pytest.raises(ValueError, match="size expected a positive integer, got 0"):
        GoalPool(0, pairwise_chamfer)


def test_the_pool_benchmark_runs_and_checks_the_reservoir_against_the_full_matrix():
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "relabel_pool.py"
    out = run_script([sys.executable, str(script), "--states", "12", "--pool", "8", "--particles", "16",
                      "--baseline-pairs", "4", "--growth", "12", "20"])
    assert out.returncode == 0, out.stderr
    assert "| given | 12 x 8 |" in out.stdout and "| given: 12 -> 20 |" in out.stdout
    bad = run_script([sys.executable, str(script), "--growth", "20", "12"])
    assert bad.returncode == 2 and "--growth: expected 1 <= BEFORE < AFTER, got 20 12" in bad.stderr

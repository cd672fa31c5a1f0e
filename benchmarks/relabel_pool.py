"""Cost of the goal-relabeling pool's true-cost matrix, the recipe's largest single computation in the dynamics stage.

Each time the replay buffer has grown, the recipe (``deformnet_rl.relabeling.GoalPool``) computes the Chamfer
distance of every stored next state to each of ``dynamics.relabel_goals`` (64) pool states, with
:func:`deformnet_rl.diagnostics.pairwise_chamfer` (one k-d tree per set, batched queries on every core). This
script times that matrix at the sizes the presets reach on Pinch (2,995 particles; the quarter-turn augmentation
stores every trajectory 4 times) and, in the same process, the per-pair baseline it replaced
(:func:`deformnet_rl.metrics.chamfer_distance` on each pair, timed on a sample of pairs and scaled to the matrix).

The particle sets are made here: a cube of ``P`` particles (Pinch's start shape) with a smooth random
displacement per state, so the k-d trees see coherent, clustered sets like the simulator's.

The second table times what the recipe does when the buffer grows: the pool is a reservoir (``GoalPool``), so
only the new rows and the old rows against the goals that entered are computed. Beside it, in the same process, the full recomputation of the same grown pool's matrix (what the recipe did before);
the two must agree.

Usage::

    .venv/bin/python benchmarks/relabel_pool.py                     # quickstart and cpu_long sizes on Pinch
    .venv/bin/python benchmarks/relabel_pool.py --states 150 --particles 2000
    .venv/bin/python benchmarks/relabel_pool.py --growth-only --particles 1000

Measured 2026-12-21 beside two training runs (not a timing): ``--states 80`` took 27.7 s for the 80 x 64 matrix,
1.6x faster than the per-pair baseline in the same run. In the quickstart, where the recipe times it as its own
stage (``relabel_pool``), its two matrices (320 and 360 stored states) took 177 s on the idle machine, against
203 s for all the dynamics updates (README, "Two commands"). The second table, ``--growth-only`` beside two
training runs (not a timing): 320 -> 360 stored states 22.9 s against 110.4 s for the full matrix (4.8x), 600 ->
700 57.6 s against 238.2 s (4.1x); with the reservoir the quickstart's stage took 128 s on the idle machine.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from tensordict import TensorDict

from deformnet_rl.diagnostics import pairwise_chamfer
from deformnet_rl.metrics import chamfer_distance
from deformnet_rl.relabeling import GoalPool

# (label, stored next states, pool): Pinch's cpu preset (16 random trajectories x 5 steps x 4 quarter-turns, then
# 2 MPC trajectories) and cpu_long (30 random, then 5 per round)
SIZES = [("quickstart, round 0", 320, 64), ("quickstart, round 1", 360, 64), ("cpu_long, round 0", 600, 64)]
# (label, stored before, stored after, pool): the buffer's growth after an MPC round
GROWTH = [("quickstart, round 1", 320, 360, 64), ("cpu_long, round 1", 600, 700, 64)]


def particle_sets(n: int, p: int, seed: int = 0) -> torch.Tensor:
    """``(n, p, 3)``: a 4 cm cube of ``p`` particles, each state displaced by its own smooth random field."""
    g = torch.Generator().manual_seed(seed)
    cube = torch.rand(p, 3, generator=g) * 0.04
    freq = torch.randn(n, 3, 3, generator=g) * 40.0
    amp = torch.rand(n, 1, 3, generator=g) * 0.01
    return cube + amp * torch.sin(cube @ freq)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--states", type=int, default=None, help="one size instead of the presets' (with --pool)")
    parser.add_argument("--pool", type=int, default=64)
    parser.add_argument("--particles", type=int, default=2995, help="particles per set (Pinch: 2,995)")
    parser.add_argument("--baseline-pairs", type=int, default=40, help="pairs timed for the per-pair baseline")
    parser.add_argument("--growth-only", action="store_true", help="only the second table (the buffer's growth)")
    parser.add_argument("--growth", type=int, nargs=2, metavar=("BEFORE", "AFTER"), default=None,
                        help="one growth instead of the presets' (stored states before and after, with --pool)")
    args = parser.parse_args()
    if args.growth is not None and not 1 <= args.growth[0] < args.growth[1]:
        parser.error(f"--growth: expected 1 <= BEFORE < AFTER, got {args.growth[0]} {args.growth[1]}")
    for name in ("states", "pool", "particles", "baseline_pairs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')}: expected a positive integer, got {value}")
    sizes = SIZES if args.states is None else [("given", args.states, args.pool)]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.particles} particles per set")
    if not args.growth_only:
        full_matrices(sizes, args)
    growth(GROWTH if args.growth is None else [("given", *args.growth, args.pool)], args)


def growth(sizes, args) -> None:
    print("\nThe buffer grew: the reservoir's update against the full recomputation of the same pool")
    print("| growth | pairs computed (reservoir / full) | GoalPool.update s | full matrix s | speed-up |")
    print("|---|---|---:|---:|---:|")
    for label, n0, n, pool in sizes:
        sets = particle_sets(n, args.particles, seed=1)
        stored = TensorDict({"next": {"particles": sets}}, [n])
        reservoir = GoalPool(pool, pairwise_chamfer, seed=0)
        reservoir.update(stored[:n0])
        before = reservoir.pairs
        t0 = time.perf_counter()
        reservoir.update(stored)
        grown = time.perf_counter() - t0
        t0 = time.perf_counter()
        full = pairwise_chamfer(sets, sets[reservoir.indices])
        baseline = time.perf_counter() - t0
        assert np.allclose(reservoir.costs.numpy(), full, rtol=1e-12), "the reservoir's matrix is not the full one"
        print(f"| {label}: {n0} -> {n} | {reservoir.pairs - before} / {n * len(reservoir.indices)} | {grown:.1f} | {baseline:.1f} | "
              f"{baseline / grown:.1f}x |")


def full_matrices(sizes, args) -> None:
    print("| size | states x pool | pairwise_chamfer s | per-pair baseline s (scaled) | speed-up |")
    print("|---|---|---:|---:|---:|")
    for label, n, pool in sizes:
        sets = particle_sets(n, args.particles)
        pool = min(pool, n)  # a pool larger than the buffer holds every stored state, as in the recipe
        goals = sets[:pool]
        t0 = time.perf_counter()
        matrix = pairwise_chamfer(sets, goals)
        fast = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        pairs = [(int(i), int(j)) for i, j in zip(rng.integers(0, n, args.baseline_pairs),
                                                  rng.integers(0, pool, args.baseline_pairs), strict=True)]
        t0 = time.perf_counter()
        slow = [float(chamfer_distance(sets[i].double(), goals[j].double())) for i, j in pairs]
        per_pair = (time.perf_counter() - t0) / len(pairs)
        assert np.allclose([matrix[i, j] for i, j in pairs], slow, rtol=1e-6, atol=1e-9), "the two disagree"
        print(f"| {label} | {n} x {pool} | {fast:.1f} | {per_pair * n * pool:.1f} | {per_pair * n * pool / fast:.1f}x |")


if __name__ == "__main__":
    main()

"""Imagined transitions per second through DeformNetLatentEnv against the raw RSSM modules.

A planner's inner loop is a batched rollout: ``num_candidates`` latents stepped
``horizon`` times. This script times, on the same batch and in the same run:

* ``raw``: the prior + reward head called on tensors in a python loop (the
  model's own cost), and the same loop keeping every step's outputs (the
  memory a returned trajectory needs);
* ``env (fast)``: ``DeformNetLatentEnv.rollout`` exactly as ``CEMPlanner``
  calls it (precomputed-action policy, ``auto_reset=False``);
* ``env (generic)``: the same env with ``fast_rollout=False``, i.e. TorchRL's
  ``EnvBase.rollout`` loop (``step`` -> spec checks, ``step_mdp``, per-step
  TensorDicts, final stack);
* one ``CEMPlanner`` call on each env.

and prints transitions/s and each path's time over ``raw``. ``--profile``
prints where the generic path spends its time.

Usage::

    .venv/bin/python benchmarks/world_model.py            # 1000 candidates x horizon 10, two model sizes
    .venv/bin/python benchmarks/world_model.py --profile
"""
from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.modules import CEMPlanner
from torchrl.modules.planners.cem import _PrecomputedActionsSequentialSetter

from deformnet_rl.world_model import DeformNetLatentEnv, DeformNetWorldModel

SIZES = {
    # name: (belief_dim, hidden_dim, num_categoricals, num_classes)
    "tiny (belief 16, hidden 16, 4x4)": (16, 16, 4, 4),
    "small (belief 64, hidden 64, 8x8)": (64, 64, 8, 8),
    "default (belief 200, hidden 200, 32x32)": (200, 200, 32, 32),
}


CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}
_clock = time.process_time


def _interleaved_times(fns: dict, repeats: int) -> dict:
    """Median seconds per call of each ``(prepare, call)`` pair, timed round-robin so load changes hit all alike.

    ``prepare()`` runs untimed and its result is passed to ``call``.
    """
    for prepare, call in fns.values():
        call(prepare())  # warm-up: allocator, lazy inits
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, (prepare, call) in fns.items():
            arg = prepare()
            start = _clock()
            call(arg)
            times[name].append(_clock() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def run(size: str, candidates: int, horizon: int, repeats: int, grad: bool, profile: bool) -> None:
    belief_dim, hidden_dim, num_categoricals, num_classes = SIZES[size]
    embedding_dim, action_dim = 64, 4
    torch.manual_seed(0)
    model = DeformNetWorldModel(embedding_dim, action_dim, belief_dim=belief_dim, hidden_dim=hidden_dim,
                                num_categoricals=num_categoricals, num_classes=num_classes)
    spec = Bounded(-1.0, 1.0, shape=(action_dim,))
    fast_env = DeformNetLatentEnv(model, spec)
    generic_env = DeformNetLatentEnv(model, spec, fast_rollout=False)
    latent = TensorDict({
        "state": torch.zeros(candidates, model.state_dim), "belief": torch.zeros(candidates, belief_dim),
        "goal_embedding": torch.randn(candidates, embedding_dim)}, [candidates])
    actions = torch.rand(candidates, horizon, action_dim) * 2 - 1

    def raw(_):
        state, belief, goal = latent["state"], latent["belief"], latent["goal_embedding"]
        for t in range(horizon):
            _, state, belief = model.prior(state, belief, actions[:, t])
            model.reward_predictor(belief, state, goal)

    def raw_kept(_):
        # the same, holding on to every step's outputs as a trajectory must
        state, belief, goal = latent["state"], latent["belief"], latent["goal_embedding"]
        kept = []
        for t in range(horizon):
            _, state, belief = model.prior(state, belief, actions[:, t])
            kept.append((state, belief, model.reward_predictor(belief, state, goal)))
        return kept

    def through(env):
        # the generic rollout writes into its input: each call gets a fresh copy, made untimed
        def go(start):
            env.rollout(max_steps=horizon, policy=_PrecomputedActionsSequentialSetter(actions), auto_reset=False,
                        tensordict=start, break_when_any_done=False)
        return latent.clone, go

    root = TensorDict({key: latent[key][0] for key in latent.keys()}, [])

    def cem(env):
        planner = CEMPlanner(env, planning_horizon=horizon, optim_steps=3, num_candidates=candidates,
                             top_k=max(2, candidates // 20))
        return root.clone, planner

    mode = torch.enable_grad() if grad else torch.no_grad()
    with mode:
        rollouts = _interleaved_times(
            {"raw": (lambda: None, raw), "raw_kept": (lambda: None, raw_kept), "fast": through(fast_env),
             "generic": through(generic_env)}, repeats)
        plans = _interleaved_times({"fast": cem(fast_env), "generic": cem(generic_env)}, max(1, repeats // 3))
        if profile:
            profiler = cProfile.Profile()
            profiler.enable()
            prepare, call = through(generic_env)
            for _ in range(5):
                call(prepare())
            profiler.disable()
            out = io.StringIO()
            pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(15)
            print(out.getvalue())
    t_raw, t_fast, t_generic = rollouts["raw"], rollouts["fast"], rollouts["generic"]
    t_cem_fast, t_cem_generic = plans["fast"], plans["generic"]

    steps = candidates * horizon
    print(f"\n{size}, {candidates} candidates x horizon {horizon}, grad {'on' if grad else 'off'}, "
          f"{torch.get_num_threads()} threads, {'process CPU' if _clock is time.process_time else 'wall'} time")
    print(f"  {'path':<22}{'ms / rollout':>14}{'transitions/s':>16}{'x raw':>8}{'overhead us/step':>18}")
    rows = (("raw modules", t_raw), ("raw, outputs kept", rollouts["raw_kept"]), ("env (fast)", t_fast),
            ("env (generic TorchRL)", t_generic))
    for name, seconds in rows:
        overhead = (seconds - t_raw) / horizon * 1e6
        print(f"  {name:<22}{seconds * 1e3:>14.2f}{steps / seconds:>16,.0f}{seconds / t_raw:>8.2f}{overhead:>18.0f}")
    print(f"  CEMPlanner call (3 iterations): fast env {t_cem_fast * 1e3:.1f} ms, generic env "
          f"{t_cem_generic * 1e3:.1f} ms ({t_cem_generic / t_cem_fast:.2f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=int, default=1000)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: with the cpu clock, timings then ignore other processes)")
    parser.add_argument("--clock", choices=list(CLOCKS), default="cpu",
                        help="cpu: this process's CPU time (robust on a shared machine); wall: elapsed time")
    parser.add_argument("--size", choices=list(SIZES), default=None, help="one size only (default: all)")
    parser.add_argument("--grad", action="store_true", help="time with autograd on (gradient-step planners)")
    parser.add_argument("--profile", action="store_true", help="cProfile the generic TorchRL path")
    args = parser.parse_args()
    global _clock
    _clock = CLOCKS[args.clock]
    torch.set_num_threads(args.threads)
    for size in [args.size] if args.size else list(SIZES):
        run(size, args.candidates, args.horizon, args.repeats, args.grad, args.profile)


if __name__ == "__main__":
    main()

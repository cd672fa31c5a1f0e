"""The exact receding-horizon reference of ``benchmarks/planners.py --peers``: it must bound every plan."""
import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from deformnet_rl.planners import ICEMPlanner


def _benchmark():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "planners.py"
    spec = importlib.util.spec_from_file_location("planners_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, module)  # its dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


def test_exact_plan_bounds_every_sampled_plan_and_pins_the_first_action():
    bench = _benchmark()
    env = bench.PEER_PROBLEMS["point_mass_asym"][0]()
    root = env.reset().select("observation")
    best, plan = bench._exact_plan(env, root)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    assert plan.shape == (bench.PEER_HORIZON, 2)
    assert (torch.as_tensor(plan) >= low.double() - 1e-9).all() and (torch.as_tensor(plan) <= high.double() + 1e-9).all()
    planner = ICEMPlanner(env, bench.PEER_HORIZON, 4, 256, 26, seed=0, bound_handling="project", init_std=2.0)
    sampled = planner.plan(root.clone())
    assert float(sampled["predicted_return"]) <= best + 1e-6  # no sampled plan beats the solved one
    assert float(sampled["predicted_return"]) > best - 0.05 * abs(best)  # and the solve is not off somewhere else
    # pinning the first action to a poor one costs return; pinning it to the optimum's costs nothing
    worse, pinned = bench._exact_plan(env, root, plan.ravel(), first=high.double().numpy(), restarts=0)
    assert worse < best - 1e-3 and abs(pinned[0] - high.double().numpy()).max() < 1e-12
    same, _ = bench._exact_plan(env, root, plan.ravel(), first=plan[0], restarts=0)
    assert abs(same - best) < 1e-6


def test_population_for_counts_the_gradient_rollouts():
    bench = _benchmark()
    bench.ICEM_VARIANTS["with-grad"] = {"grad_steps": 3}
    try:
        plain = bench._evaluations_per_call("icem", 100)
        assert bench._evaluations_per_call("with-grad", 100) == plain + 4  # 3 steps + the scoring rollout
        assert bench._population_for("with-grad", 384) < bench._population_for("icem", 384) + 1
    finally:
        del bench.ICEM_VARIANTS["with-grad"]


def test_evaluations_per_call_is_what_each_variant_evaluates_once_warm():
    bench = _benchmark()
    for name in ("icem", "icem-bounded"):  # the reference schedule, and a flat one keeping half the elites
        env = bench.PEER_PROBLEMS["point_mass_asym"][0]()
        planner = bench.make_peer(name, env, 100, seed=0)
        td = env.reset()
        planner(td.clone())
        planner(td.clone())
        assert planner.last_num_trajectories == bench._evaluations_per_call(name, 100), name


def test_paired_difference_is_the_mean_and_standard_error_of_the_per_seed_differences():
    bench = _benchmark()
    diff, se = bench.paired_difference([1.0, 2.0, 4.0], [0.0, 1.0, 1.0])
    assert diff == 5 / 3
    assert abs(se - (((1 - 5 / 3) ** 2 * 2 + (3 - 5 / 3) ** 2) / 2) ** 0.5 / 3 ** 0.5) < 1e-12
    assert bench.paired_difference([1.0], [0.5]) == (0.5, float("inf"))  # one seed: no noise estimate
    with pytest.raises(ValueError, match="equal, non-empty"):
        bench.paired_difference([1.0, 2.0], [1.0])

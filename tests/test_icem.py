"""ICEMPlanner and the analytic control problems it is checked on.

Optimality gaps are stated against the exact box-constrained optimum of the point mass (a linear-quadratic
problem solved by ``LinearQuadraticEnv.optimal_plan``); the thresholds carry a margin over the gaps measured
on a few seeds: iCEM (H=10, 5 iterations, N=200, K=10) 1-2 % from the default start and up to 5.6 % from
other starts; the gradient step (10 Adam steps) brings a 5-11 % gap (3 iterations, N=50) under 0.8 %.
"""
from __future__ import annotations

import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import CEMPlanner

from deformnet_rl.planners import ICEMPlanner, colored_noise
from deformnet_rl.planners.control_problems import (
    AnalyticControlEnv,
    LinearQuadraticEnv,
    PendulumSwingUpEnv,
    PointMassEnv,
)

LOW = torch.tensor([-1.0, -0.5])
HIGH = torch.tensor([0.5, 1.0])


def _asym_point_mass():
    return PointMassEnv(action_low=LOW, action_high=HIGH)


def _closed_loop_cost(env, planner, steps):
    with torch.no_grad():
        return -float(env.rollout(steps, planner)["next", "reward"].sum())


def _sequence_return(env, observation, actions):
    """Return of an open-loop ``actions (H, m)`` from one state, by rolling the env out."""
    td = env.reset(TensorDict(observation=observation.clone(), batch_size=[]))
    total = 0.0
    with torch.no_grad():
        for a in actions:
            td["action"] = a
            td = env.step(td)
            total += float(td["next", "reward"])
            td = td["next"].exclude("reward", "done", "terminated")
    return total


class _ScaledReward(nn.Module):
    def __init__(self, inner: nn.Module, scale: float):
        super().__init__()
        self.inner = inner
        self.scale = scale

    def forward(self, observation, action):
        nxt, reward = self.inner(observation, action)
        return nxt, reward * self.scale


class _Detached(nn.Module):
    """Wraps dynamics so that nothing downstream depends differentiably on the action."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner

    def forward(self, observation, action):
        nxt, reward = self.inner(observation, action.detach())
        return nxt, reward


def _env_like(env, dynamics):
    return AnalyticControlEnv(
        dynamics, env.initial_observation, env.action_spec.space.low, env.action_spec.space.high,
        env.action_spec.shape[-1],
    )


# -- coloured noise -------------------------------------------------------------------------------------


def test_colored_noise_has_unit_variance_and_power_law_spectrum():
    g = torch.Generator().manual_seed(0)
    x = colored_noise(2.0, (4000, 64), generator=g, dtype=torch.float64)
    assert abs(float(x.var()) - 1.0) < 0.05
    power = torch.fft.rfft(x, dim=-1).abs().pow(2).mean(0)[1:]
    f = torch.fft.rfftfreq(64, dtype=torch.float64)[1:]
    slope = torch.linalg.lstsq(
        torch.stack([f.log(), torch.ones_like(f)], -1), power.log().unsqueeze(-1)
    ).solution[0, 0]
    assert abs(float(slope) + 2.0) < 0.15


def test_colored_noise_is_reproducible_from_its_generator_only():
    a = colored_noise(2.5, (3, 2, 7), generator=torch.Generator().manual_seed(3))
    torch.manual_seed(123)  # the global RNG must not matter
    b = colored_noise(2.5, (3, 2, 7), generator=torch.Generator().manual_seed(3))
    c = colored_noise(2.5, (3, 2, 7), generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


@pytest.mark.parametrize("samples", [10, 9])
def test_colored_noise_full_edge_power_puts_the_power_law_into_the_dc_and_nyquist_bins(samples):
    g = torch.Generator().manual_seed(0)
    half = colored_noise(3.0, (40000, samples), generator=g, dtype=torch.float64)
    full = colored_noise(3.0, (40000, samples), generator=g, dtype=torch.float64, edge_power="full")
    assert abs(float(half.var()) - 1.0) < 0.03 and abs(float(full.var()) - 1.0) < 0.03
    # the expected power per Fourier bin follows the power law (f clipped to 1 / T) up to one common factor,
    # for every bin with "full" and for every bin but the real-only ones with "half"
    f = torch.fft.rfftfreq(samples, dtype=torch.float64).clamp_min(1.0 / samples)
    law = f ** -3.0
    for x, edges in ((full, 1.0), (half, 0.5)):
        ratio = torch.fft.rfft(x, dim=-1).abs().pow(2).mean(0) / law
        ratio = ratio / ratio[1]
        expected = torch.ones_like(ratio)
        expected[0] = edges
        if samples % 2 == 0:
            expected[-1] = edges
        assert torch.allclose(ratio, expected, rtol=0.06), (edges, ratio)


def test_colored_noise_half_edge_power_is_the_default():
    a = colored_noise(2.0, (3, 10), generator=torch.Generator().manual_seed(5))
    b = colored_noise(2.0, (3, 10), generator=torch.Generator().manual_seed(5), edge_power="half")
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="edge_power"):
        colored_noise(2.0, (3, 10), edge_power="double")


def test_colored_noise_rejects_negative_exponent():
    with pytest.raises(ValueError, match="beta"):
        colored_noise(-1.0, (2, 5))


# -- analytic problems ----------------------------------------------------------------------------------


def test_linear_quadratic_optimum_matches_unconstrained_solution_and_beats_perturbations():
    env = LinearQuadraticEnv(
        A=torch.tensor([[1.0, 0.1], [0.0, 1.0]]), B=torch.tensor([[0.0], [0.1]]), Q=torch.eye(2),
        R=0.1 * torch.eye(1), initial_observation=torch.tensor([1.0, 0.0]), action_low=-100.0, action_high=100.0,
    )
    actions, ret = env.optimal_plan(env.initial_observation, horizon=6)
    # Loose bounds: the optimum is the zero of the return's gradient.
    a = actions.clone().requires_grad_(True)
    x, total = env.initial_observation, 0.0
    dyn = env.world_model.module
    for t in range(6):
        x, r = dyn(x, a[t])
        total = total + r.sum()
    (grad,) = torch.autograd.grad(total, a)
    assert float(grad.abs().max()) < 1e-3
    assert abs(_sequence_return(env, env.initial_observation, actions) - float(ret)) < 1e-4
    for seed in range(5):
        noise = 0.05 * torch.randn(6, 1, generator=torch.Generator().manual_seed(seed))
        assert _sequence_return(env, env.initial_observation, actions + noise) < float(ret)


def test_point_mass_optimum_respects_asymmetric_bounds():
    env = _asym_point_mass()
    actions, ret = env.optimal_plan(env.initial_observation, horizon=10)
    assert bool((actions >= LOW - 1e-6).all() and (actions <= HIGH + 1e-6).all())
    assert abs(_sequence_return(env, env.initial_observation, actions) - float(ret)) < 1e-4


def test_control_problem_rejects_inverted_bounds():
    with pytest.raises(ValueError, match="action_high"):
        PointMassEnv(action_low=1.0, action_high=-1.0)


# -- planner quality ------------------------------------------------------------------------------------


def test_icem_plan_is_within_three_percent_of_the_lq_optimum():
    env = _asym_point_mass()
    _, opt = env.optimal_plan(env.initial_observation, horizon=10)
    gaps = []
    for seed in range(3):
        planner = ICEMPlanner(env, 10, 5, 200, 10, seed=seed)
        ret = planner.plan(env.reset())["predicted_return"]
        gaps.append(float((opt - ret) / abs(opt)))
    assert min(gaps) >= -1e-5  # nothing beats the exact optimum
    assert max(gaps) < 0.03


def test_icem_predicted_return_is_the_true_return_of_the_sequence():
    env = _asym_point_mass()
    plan = ICEMPlanner(env, 10, 3, 50, 5, seed=1).plan(env.reset())
    true = _sequence_return(env, env.initial_observation, plan["action_sequence"])
    assert abs(true - float(plan["predicted_return"])) < 1e-4


def test_gradient_step_improves_the_returned_sequence():
    env = _asym_point_mass()
    _, opt = env.optimal_plan(env.initial_observation, horizon=10)
    for seed in range(3):
        plain = ICEMPlanner(env, 10, 3, 50, 5, seed=seed).plan(env.reset())["predicted_return"]
        refined = ICEMPlanner(env, 10, 3, 50, 5, seed=seed, grad_steps=10).plan(env.reset())
        gain = float(refined["predicted_return"] - plain)
        assert gain > 0.1 * float(opt.abs() * 0.01)  # a real improvement, not rounding
        assert float((opt - refined["predicted_return"]) / abs(opt)) < 0.01
        seq = refined["action_sequence"]
        assert bool((seq >= LOW).all() and (seq <= HIGH).all())


@pytest.mark.parametrize("optimizer", ["adam", "sgd"])
def test_gradient_step_never_makes_the_plan_worse(optimizer):
    env = _asym_point_mass()
    for seed in range(3):
        plain = ICEMPlanner(env, 10, 2, 20, 4, seed=seed).plan(env.reset())["predicted_return"]
        refined = ICEMPlanner(env, 10, 2, 20, 4, seed=seed, grad_steps=3, grad_lr=5.0,
                              grad_optimizer=optimizer).plan(env.reset())["predicted_return"]
        assert float(refined) >= float(plain)


def test_gradient_step_leaves_model_parameters_without_grad():
    env = PendulumSwingUpEnv()
    params = list(env.world_model.parameters())
    assert params and all(p.requires_grad for p in params)
    planner = ICEMPlanner(env, 8, 2, 16, 4, seed=0, grad_steps=3, grad_candidates=2)
    planner(env.reset())
    assert all(p.grad is None for p in params)
    assert planner.last_num_gradient_rollouts == 4


def test_gradient_step_on_non_differentiable_env_is_skipped_with_one_warning():
    base = _asym_point_mass()
    env = _env_like(base, _Detached(base.world_model.module))
    planner = ICEMPlanner(env, 6, 2, 16, 4, seed=0, grad_steps=5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            action = planner(env.reset())["action"]
    ours = [w for w in caught if "gradient step is skipped" in str(w.message)]
    assert len(ours) == 1
    assert bool(torch.isfinite(action).all())
    assert planner.last_num_gradient_rollouts == 1


def test_icem_beats_torchrl_cem_at_equal_sample_budget():
    env = PointMassEnv()
    icem_costs, cem_costs = [], []
    for seed in range(4):
        torch.manual_seed(seed)
        icem = ICEMPlanner(env, 10, 3, 40, 5, seed=seed)
        cem = CEMPlanner(env, 10, 4, 25, 5)
        icem_costs.append(_closed_loop_cost(env, icem, 10))
        cem_costs.append(_closed_loop_cost(env, cem, 10))
        # iCEM's budget (decayed populations + shifted elites) is at most CEM's 4 x 25 = 100 per step.
        assert icem.last_num_trajectories <= 100
    assert sum(icem_costs) < sum(cem_costs)


def test_icem_respects_asymmetric_action_bounds_in_closed_loop():
    env = PendulumSwingUpEnv(action_low=-0.5, action_high=2.0)
    planner = ICEMPlanner(env, 10, 2, 32, 4, seed=0, grad_steps=2, grad_lr=1.0)
    traj = env.rollout(10, planner)
    a = traj["action"]
    assert float(a.min()) >= -0.5 and float(a.max()) <= 2.0
    # the bounds are used, not ignored: the planner pushes against the strong side
    assert float(a.max()) > 1.0


def test_project_mode_evaluates_and_executes_only_actions_inside_the_bounds():
    env = PointMassEnv(initial_observation=torch.tensor([3.0, 2.0, 0.0, 0.0]), action_low=LOW, action_high=HIGH)
    planner = ICEMPlanner(env, 6, 4, 32, 4, seed=0, init_std=2.0, bound_handling="project")
    calls = []
    hook = env.world_model.register_forward_pre_hook(lambda m, args: calls.append(args[0]["action"].clone()))
    traj = env.rollout(5, planner)
    hook.remove()
    seen = torch.cat([c.reshape(-1, 2) for c in calls])
    assert float(seen.min(0).values.sub(LOW).min()) >= 0 and float(HIGH.sub(seen.max(0).values).min()) >= 0
    a = traj["action"]
    assert bool((a >= LOW).all() and (a <= HIGH).all())
    # the optimum rides the lower bounds from this start, and the unclipped mean moves past them
    assert torch.allclose(a[0], LOW, atol=1e-6)
    mean = planner._warm["mean"]
    assert bool((mean[0] < LOW).all())
    margin = 2.0 * (HIGH - LOW) / 2
    assert bool((mean >= LOW - margin - 1e-6).all() and (mean <= HIGH + margin + 1e-6).all())


def test_project_mode_reaches_a_bound_active_optimum_closer_than_clip_at_a_small_budget():
    # the optimum from (1, -0.5) with x force >= -0.3 pushes on that bound for several steps
    def make():
        return PointMassEnv(initial_observation=torch.tensor([1.0, -0.5, 0.0, 0.0]), action_low=[-0.3, -1.0],
                            action_high=[1.0, 1.0])

    costs = {}
    for mode in ("clip", "project"):
        runs = [_closed_loop_cost(env := make(), ICEMPlanner(env, 10, 4, 32, 4, seed=s, init_std=2.0,
                                                             bound_handling=mode), 12) for s in range(4)]
        costs[mode] = sum(runs) / len(runs)
    assert costs["project"] < costs["clip"]


def test_icem_initial_std_follows_the_bounds():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 4, 1, 8, 2, init_std=0.5, seed=0)
    mean, std, elites = planner._initial_distribution(env.reset(), torch.Size([]))
    assert torch.allclose(mean, ((LOW + HIGH) / 2).expand(4, 2))
    assert torch.allclose(std, (0.25 * (HIGH - LOW)).expand(4, 2))
    assert elites is None


def test_icem_init_mean_sets_the_cold_start_mean_and_is_checked():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 4, 1, 8, 2, init_mean=0.0, seed=0)
    mean, _, _ = planner._initial_distribution(env.reset(), torch.Size([]))
    assert torch.equal(mean, torch.zeros(4, 2))
    per_axis = ICEMPlanner(env, 4, 1, 8, 2, init_mean=[0.2, -0.1], seed=0)
    assert torch.allclose(per_axis._initial_distribution(env.reset(), torch.Size([]))[0][0], torch.tensor([0.2, -0.1]))
    outside = [float(LOW[0]) - 0.1, 0.0]
    with pytest.raises(ValueError, match="init_mean: expected finite values inside the action bounds"):
        ICEMPlanner(env, 4, 1, 8, 2, init_mean=outside)
    with pytest.raises(ValueError, match="init_mean: expected a scalar or a tensor broadcastable"):
        ICEMPlanner(env, 4, 1, 8, 2, init_mean=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="init_mean"):
        ICEMPlanner(env, 4, 1, 8, 2, init_mean=float("nan"))


def test_icem_warm_init_std_sets_the_std_of_warm_started_calls_only():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 4, 2, 16, 4, init_std=2.0, warm_init_std=0.25, seed=0)
    half = (HIGH - LOW) / 2
    _, std, _ = planner._initial_distribution(env.reset(), torch.Size([]))
    assert torch.allclose(std, (2.0 * half).expand(4, 2))  # cold start
    planner(env.reset())
    _, std, _ = planner._initial_distribution(env.reset(), torch.Size([]))
    assert torch.allclose(std, (0.25 * half).expand(4, 2))  # warm start
    # an element that was just reset (is_init) starts cold again
    batched = env.reset().expand(2).clone()
    planner(batched)
    batched.set("is_init", torch.tensor([[True], [False]]))
    _, std, _ = planner._initial_distribution(batched, torch.Size([2]))
    assert torch.allclose(std[0], (2.0 * half).expand(4, 2)) and torch.allclose(std[1], (0.25 * half).expand(4, 2))
    with pytest.raises(ValueError, match="warm_init_std: expected None or a positive fraction"):
        ICEMPlanner(env, 4, 2, 16, 4, warm_init_std=0.0)


# -- warm start -----------------------------------------------------------------------------------------


def test_warm_start_shifts_mean_and_elites_by_one_step():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 6, 2, 20, 4, keep_elites_fraction=0.5, seed=0)
    planner(env.reset())
    warm = {k: v.clone() for k, v in planner._warm.items() if torch.is_tensor(v)}
    mean, _, elites = planner._initial_distribution(env.reset(), torch.Size([]))
    assert torch.equal(mean[:-1], warm["mean"][1:])
    assert torch.equal(mean[-1], warm["mean"][-1])
    assert elites.shape == (2, 6, 2)
    assert torch.equal(elites[:, :-1], warm["elites"][:2, 1:])
    assert bool((elites[:, -1] >= LOW).all() and (elites[:, -1] <= HIGH).all())


def test_prior_shift_tail_restarts_the_new_step_from_the_cold_start_mean():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 6, 2, 20, 4, keep_elites_fraction=0.5, seed=0, init_mean=0.0, shift_tail="prior",
                          warm_init_std=0.25)
    planner(env.reset())
    warm = {k: v.clone() for k, v in planner._warm.items() if torch.is_tensor(v)}
    mean, _, elites = planner._initial_distribution(env.reset(), torch.Size([]))
    assert torch.equal(mean[:-1], warm["mean"][1:])
    assert torch.equal(mean[-1], torch.zeros(2))
    assert torch.equal(elites[:, :-1], warm["elites"][:2, 1:])
    # the new steps of many draws scatter around zero with the warm std, 0.25 of the half-range
    tails = torch.stack([planner._initial_distribution(env.reset(), torch.Size([]))[2][:, -1] for _ in range(2000)])
    half = (HIGH - LOW) / 2
    assert torch.allclose(tails.reshape(-1, 2).mean(0), torch.zeros(2), atol=0.02)
    assert torch.allclose(tails.reshape(-1, 2).std(0), 0.25 * half, rtol=0.05)


def test_elite_std_correction_is_bessels():
    env = _asym_point_mass()
    seen = {}
    for c in (0, 1):
        planner = ICEMPlanner(env, 6, 2, 20, 4, seed=0, alpha=0.0, elite_std_correction=c)
        stds = []
        sample = planner._sample
        planner._sample = lambda mean, std, num, _s=sample, _l=stds: (_l.append(std.clone()), _s(mean, std, num))[1]
        planner(env.reset())
        seen[c] = stds
    # the first iteration draws the same samples; the second samples with the elites' std, which (momentum 0)
    # is sqrt(K / (K - 1)) times larger with the correction
    assert torch.equal(seen[0][0], seen[1][0])
    assert torch.allclose(seen[1][1], seen[0][1] * (4 / 3) ** 0.5)


def test_reset_and_batch_shape_change_discard_the_warm_start():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 6, 2, 20, 4, seed=0)
    planner(env.reset())
    assert planner._warm is not None
    planner.reset()
    assert planner._initial_distribution(env.reset(), torch.Size([]))[2] is None
    planner(env.reset())
    batched = env.reset(TensorDict(observation=torch.zeros(3, 4), batch_size=[3]))
    mean, _, elites = planner._initial_distribution(batched, torch.Size([3]))
    assert elites is None and planner._warm is None
    assert torch.allclose(mean, ((LOW + HIGH) / 2).expand(3, 6, 2))


def test_is_init_flag_resets_only_the_flagged_batch_elements():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 6, 2, 20, 4, seed=0)
    td = env.reset(TensorDict(observation=torch.randn(3, 4), batch_size=[3]))
    planner(td)
    warm_mean = planner._warm["mean"].clone()
    td["is_init"] = torch.tensor([[False], [True], [False]])
    mean, _, _ = planner._initial_distribution(td, torch.Size([3]))
    center = (LOW + HIGH) / 2
    assert torch.allclose(mean[1], center.expand(6, 2))
    assert torch.equal(mean[0, :-1], warm_mean[0, 1:])
    assert torch.equal(mean[2, :-1], warm_mean[2, 1:])


def test_warm_start_improves_closed_loop_plans():
    env = _asym_point_mass()
    costs = {}
    for shift in (True, False):
        total = 0.0
        for seed in range(3):
            planner = ICEMPlanner(env, 10, 2, 16, 4, shift_elites=shift, seed=seed)
            total += _closed_loop_cost(env, planner, 6)
        costs[shift] = total
    assert costs[True] < costs[False]


# -- batching, determinism, numerics --------------------------------------------------------------------


def test_icem_plans_leading_batch_dims_independently():
    env = _asym_point_mass()
    x0 = torch.tensor([[1.0, -0.5, 0.0, 0.0], [-0.5, 0.8, 0.1, 0.0], [0.0, 0.0, 0.0, 0.0]])
    x0 = torch.stack([x0, -x0])  # (2, 3, 4)
    td = env.reset(TensorDict(observation=x0, batch_size=[2, 3]))
    planner = ICEMPlanner(env, 10, 5, 200, 10, seed=0)
    plan = planner.plan(td)
    assert plan["action_sequence"].shape == (2, 3, 10, 2)
    assert plan["predicted_return"].shape == (2, 3)
    assert planner(td)["action"].shape == (2, 3, 2)
    for i in range(2):
        for j in range(3):
            _, opt = env.optimal_plan(x0[i, j], horizon=10)
            got = plan["predicted_return"][i, j]
            assert float(opt - got) <= 0.08 * abs(float(opt)) + 0.01
            true = _sequence_return(env, x0[i, j], plan["action_sequence"][i, j])
            assert abs(true - float(got)) < 1e-4


def test_icem_is_deterministic_under_a_seed():
    env = PendulumSwingUpEnv()
    runs = []
    for seed in (7, 7, 8):
        torch.manual_seed(seed + 100)  # global RNG state differs between runs with the same planner seed
        runs.append(env.rollout(4, ICEMPlanner(env, 8, 2, 16, 4, seed=seed, grad_steps=1))["action"])
    assert torch.equal(runs[0], runs[1])
    assert not torch.equal(runs[0], runs[2])


def test_icem_seed_defaults_to_torch_global_rng():
    env = _asym_point_mass()
    torch.manual_seed(5)
    a = ICEMPlanner(env, 6, 2, 16, 4)(env.reset())["action"]
    torch.manual_seed(5)
    b = ICEMPlanner(env, 6, 2, 16, 4)(env.reset())["action"]
    assert torch.equal(a, b)


def test_icem_with_top_k_one_is_finite():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 6, 4, 8, 1, seed=0, grad_steps=2)
    traj = env.rollout(5, planner)
    assert bool(torch.isfinite(traj["action"]).all())


@pytest.mark.parametrize("scale", [2.0**-40, 2.0**40])
def test_icem_plan_is_invariant_to_reward_scale(scale):
    base = _asym_point_mass()
    scaled = _env_like(base, _ScaledReward(base.world_model.module, scale))
    ref = ICEMPlanner(base, 8, 3, 32, 4, seed=3).plan(base.reset())
    got = ICEMPlanner(scaled, 8, 3, 32, 4, seed=3).plan(scaled.reset())
    assert torch.equal(ref["action_sequence"], got["action_sequence"])
    assert math.isclose(float(got["predicted_return"]) / scale, float(ref["predicted_return"]), rel_tol=1e-6)


def test_gradient_step_gain_does_not_depend_on_reward_scale():
    base = _asym_point_mass()
    rets = []
    for scale in (2.0**-30, 1.0, 2.0**30):
        env = _env_like(base, _ScaledReward(base.world_model.module, scale))
        plan = ICEMPlanner(env, 8, 2, 16, 4, seed=3, grad_steps=5).plan(env.reset())
        rets.append(float(plan["predicted_return"]) / scale)
    assert max(rets) - min(rets) < 1e-3 * abs(rets[1])


def test_nan_candidates_rank_last_and_all_nan_raises():
    base = _asym_point_mass()

    class NanWhenPushingRight(nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, observation, action):
            nxt, reward = self.inner(observation, action)
            return nxt, torch.where(action[..., :1] > 0.3, torch.full_like(reward, math.nan), reward)

    env = _env_like(base, NanWhenPushingRight(base.world_model.module))
    plan = ICEMPlanner(env, 5, 3, 32, 4, seed=0).plan(env.reset())
    assert bool(torch.isfinite(plan["predicted_return"]))
    assert bool((plan["action_sequence"][:, 0] <= 0.3).all())

    class AllNan(nn.Module):
        def forward(self, observation, action):
            return observation, torch.full_like(action[..., :1], math.nan)

    bad = _env_like(base, AllNan())
    with pytest.raises(ValueError, match="non-finite"):
        ICEMPlanner(bad, 5, 2, 8, 2, seed=0).plan(bad.reset())


# -- options --------------------------------------------------------------------------------------------


def test_early_stop_when_predicted_return_passes_threshold():
    env = _asym_point_mass()
    easy = ICEMPlanner(env, 6, 5, 16, 4, return_threshold=-1e9, grad_steps=3, seed=0)
    easy(env.reset())
    assert easy.last_num_iterations == 1
    assert easy.last_num_gradient_rollouts == 0
    hard = ICEMPlanner(env, 6, 5, 16, 4, return_threshold=1.0, seed=0)
    hard(env.reset())
    assert hard.last_num_iterations == 5


def test_execute_mean_returns_the_mean_sequence_and_its_true_return():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 8, 3, 32, 4, execute="mean", seed=0)
    plan = planner.plan(env.reset())
    assert torch.allclose(plan["action_sequence"], planner._warm["mean"])
    true = _sequence_return(env, env.initial_observation, plan["action_sequence"])
    assert abs(true - float(plan["predicted_return"])) < 1e-4


def test_population_decays_to_twice_top_k():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 4, 6, 100, 10, population_decay=2.0, seed=0)
    assert [planner._population_size(i) for i in range(6)] == [100, 50, 25, 20, 20, 20]
    planner(env.reset())
    assert planner.last_num_trajectories == 100 + 50 + 25 + 20 + 20 + 20


def test_drop_in_for_cem_planner_signature():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 5, 2, 16, 4, ("next", "reward"), "action")
    td = env.rollout(3, planner)
    assert td["action"].shape == (3, 2)
    assert planner.in_keys == CEMPlanner(env, 5, 2, 16, 4).in_keys


# -- errors ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((5, 2, 8, 9), {}, "top_k"),
        ((0, 2, 8, 2), {}, "planning_horizon"),
        ((5, 0, 8, 2), {}, "optim_steps"),
        ((5, 2, 8, 2), {"noise_beta": -1.0}, "noise_beta"),
        ((5, 2, 8, 2), {"population_decay": 0.5}, "population_decay"),
        ((5, 2, 8, 2), {"keep_elites_fraction": 1.5}, "keep_elites_fraction"),
        ((5, 2, 8, 2), {"alpha": 1.0}, "alpha"),
        ((5, 2, 8, 2), {"execute": "first"}, "execute"),
        ((5, 2, 8, 2), {"bound_handling": "reflect"}, "bound_handling"),
        ((5, 2, 8, 2), {"grad_optimizer": "lbfgs"}, "grad_optimizer"),
        ((5, 2, 8, 2), {"grad_candidates": 3}, "grad_candidates"),
        ((5, 2, 8, 2), {"noise_edge_power": "double"}, "noise_edge_power"),
        ((5, 2, 8, 2), {"shift_tail": "zero"}, "shift_tail"),
        ((5, 2, 8, 2), {"elite_std_correction": 2}, "elite_std_correction"),
        ((5, 2, 8, 1), {"elite_std_correction": 1}, "top_k >= 2"),
    ],
)
def test_icem_rejects_bad_arguments(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ICEMPlanner(_asym_point_mass(), *args, **kwargs)


def test_icem_rejects_non_int_horizon():
    with pytest.raises(TypeError, match="planning_horizon"):
        ICEMPlanner(_asym_point_mass(), 5.0, 2, 8, 2)


def test_icem_rejects_env_without_bounded_action_spec():
    env = _asym_point_mass()
    env.action_spec = Unbounded((2,))
    with pytest.raises(ValueError, match="bounded continuous action spec"):
        ICEMPlanner(env, 5, 2, 8, 2)


def test_icem_rejects_env_with_a_batch_size():
    class BatchedEnv(ModelBasedEnvBase):
        def __init__(self):
            world_model = TensorDictModule(nn.Identity(), in_keys=["observation"], out_keys=["observation"])
            super().__init__(world_model, batch_size=torch.Size([2]))
            self.observation_spec = Composite(observation=Unbounded((2, 3)), shape=(2,))
            self.action_spec = Bounded(-1.0, 1.0, shape=(2, 1))
            self.reward_spec = Unbounded((2, 1))

        def _reset(self, tensordict=None, **kwargs):
            return TensorDict(observation=torch.zeros(2, 3), batch_size=[2])

    env = BatchedEnv()
    with pytest.raises(ValueError, match="empty batch size"):
        ICEMPlanner(env, 5, 2, 8, 2)


def test_icem_names_missing_model_inputs():
    env = _asym_point_mass()
    planner = ICEMPlanner(env, 5, 2, 8, 2)
    with pytest.raises(KeyError, match="observation"):
        planner(TensorDict({}, batch_size=[]))


class _NoisyWhenPositive(nn.Module):
    """A one-step bandit: expected reward -a^2 (best at a = 0), noise of std 3 relu(a) on the reward."""

    def forward(self, observation, action):
        a = action[..., :1]
        reward = -(a**2) + 3.0 * torch.relu(a) * torch.randn_like(a)
        return observation, reward


def test_particles_rank_candidates_by_their_mean_return_not_a_lucky_draw():
    base = PointMassEnv(action_low=[-1.0], action_high=[1.0])
    env = _env_like(base, _NoisyWhenPositive())
    chosen = {}
    for particles in (1, 256):
        torch.manual_seed(0)
        planner = ICEMPlanner(env, 1, 3, 64, 8, num_particles=particles, seed=0)
        chosen[particles] = torch.stack([planner.plan(env.reset())["action_sequence"][0, 0] for _ in range(10)])
    # one draw per candidate: the best "return" is a noisy positive action (0.89 measured); 256 draws
    # average the noise out towards a = 0 (0.17 measured)
    assert float(chosen[1].mean()) > 0.6
    assert float(chosen[256].abs().mean()) < 0.3
    # on a deterministic env every particle is the same rollout: the same plan as one particle
    det = _asym_point_mass()
    one = ICEMPlanner(det, 5, 3, 32, 4, seed=1).plan(det.reset())
    four = ICEMPlanner(det, 5, 3, 32, 4, num_particles=4, seed=1).plan(det.reset())
    torch.testing.assert_close(one["action_sequence"], four["action_sequence"])
    with pytest.raises(ValueError, match="num_particles"):
        ICEMPlanner(det, 5, 3, 32, 4, num_particles=0)

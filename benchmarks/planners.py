"""Closed-loop cost against sample budget for MPC planners on the same analytic model envs.

Planners, all planning on the same TorchRL model env and run in this process:

- ``icem``: :class:`deformnet_rl.planners.ICEMPlanner` with its reference defaults, 3 iterations;
- ``icem-bounded``: the same with the setting chosen on the bounded problems of ``--peers`` (below);
- ``icem+grad``: the same with the gradient step (5 Adam steps on the best sequence);
- ``cem``: TorchRL's ``CEMPlanner``, 5 iterations;
- ``mppi``: TorchRL's ``MPPIPlanner``, 5 iterations, reward-to-go advantage, temperature 1;
- ``mbrl-icem``: mbrl-lib's ``ICEMOptimizer`` (if ``mbrl`` imports), 3 iterations, its example settings
  (decay 1.25, colour exponent 2, keep 0.3, alpha 0.1) behind ``TrajectoryOptimizer`` (shifted warm start).

Each planner runs closed loop (plan, execute the first action on the env, repeat) for a fixed number of
steps from the problem's start state, for every population size in a grid and every seed. The cost is the
episode's summed negative reward. "Samples" are imagined trajectories per env step, counted by a hook on the
world model (rows it is called on / horizon), so every planner is measured the same way; gradient-step
rollouts count as samples too (their backward passes show in the time, not in the count).

Reported: a markdown table, the sample-efficiency ratio against CEM (CEM's budget at its largest population
divided by the smallest budget at which a planner's mean cost is <= CEM's final mean cost), and the time per
planner call split into model compute (world-model forward calls), TorchRL rollout machinery (inside
``env.rollout`` but outside the model) and the planner's own work (the rest). The plot goes to
``docs/figures/planners_cost_vs_samples.png``.

``--peers``: ICEMPlanner (its defaults, ``bound_handling="project", init_std=1.0``, and ``icem-bounded``:
``project``, ``init_std=1.25``, ``init_mean=0.0``, ``warm_init_std=0.5``, ``noise_beta=3``, ``noise_edge_power="full"``,
``population_decay=1.0``, ``keep_elites_fraction=0.5``, ``alpha=0.05``, ``elite_std_correction=1``,
``shift_tail="prior"``) beside mbrl-lib's
``ICEMOptimizer`` and pytorch_icem's ``iCEM`` (``make bench-peers`` installs both), closed loop for 12 MPC
steps with horizon 10 and 4 iterations per call, on four problems with asymmetric action bounds whose
optimum sits on a bound, at 48 to 3,072 trajectory evaluations per call (each planner's population chosen
so that its own count matches; the count printed is measured on the model). It prints each cell's return
and gap to the best known return (the best cell, or the reference: the exact receding-horizon controller on the
three convex point-mass problems, a long ICEMPlanner run on the pendulum), the time per call, and the
targets: ICEMPlanner's mean return >= the better peer's in every cell, its time per call <= 1.5x mbrl-lib's. A cell
behind also shows the paired difference over the seeds (the same start and seed for both planners) with twice its
standard error, and the line counts the cells behind beyond that: at 20 seeds the closest cells are within it.

Usage::

    .venv/bin/python benchmarks/planners.py              # both problems, 5 seeds
    .venv/bin/python benchmarks/planners.py --quick      # a smaller grid, 2 seeds, for a smoke run
    .venv/bin/python benchmarks/planners.py --peers      # against mbrl-lib and pytorch_icem (~3 min)
    .venv/bin/python benchmarks/planners.py --peers --first-seed 25   # the same on held-out seeds 25-29
    .venv/bin/python benchmarks/planners.py --peers --seeds 20 --first-seed 25   # 20 held-out seeds (~9 min)
    .venv/bin/python benchmarks/planners.py --peers --regret --budgets 768 --seeds 10 --first-seed 5

``--regret``: on the three convex problems, each planner is fed the exact receding-horizon controller's states in
order (warm-starting from its own previous call) and scored by the regret of the action it executes,
``J*(s) - J*(s | a)`` with ``J*`` the exact planning return (scipy's L-BFGS-B): a per-call measure of the
optimiser that an early mistake cannot pay back later in the episode.
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp
from torchrl.modules import CEMPlanner, MPPIPlanner

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from deformnet_rl.planners import ICEMPlanner  # noqa: E402
from deformnet_rl.planners.advantage import RewardToGo  # noqa: E402
from deformnet_rl.planners.control_problems import PendulumSwingUpEnv, PointMassEnv  # noqa: E402

try:
    import mbrl.planning
    import omegaconf

    HAVE_MBRL = True
except Exception:  # noqa: BLE001 - mbrl-lib is an optional peer; its absence is reported, not hidden
    HAVE_MBRL = False

try:
    import colorednoise
    import pytorch_icem
    import pytorch_icem.icem

    HAVE_PYTORCH_ICEM = True
except Exception:  # noqa: BLE001 - pytorch_icem is an optional peer; its absence is reported, not hidden
    HAVE_PYTORCH_ICEM = False

PEERS_INSTALL = "make bench-peers (pip install --no-deps mbrl==0.2.0 termcolor pytorch_icem==0.1.0 colorednoise " \
                "arm-pytorch-utilities pytorch-seed)"


@dataclass
class Meter:
    """Counts world-model rows and times model calls and nested ``env.rollout`` calls of one env."""

    horizon: int
    active: bool = False
    rows: int = 0
    model_s: float = 0.0
    rollout_s: float = 0.0
    _t0: list = field(default_factory=list)

    def attach(self, env):
        def pre(module, args):
            if self.active:
                self.rows += args[0].batch_size.numel()
                self._t0.append(time.perf_counter())

        def post(module, args, out):
            if self.active:
                self.model_s += time.perf_counter() - self._t0.pop()

        env.world_model.register_forward_pre_hook(pre)
        env.world_model.register_forward_hook(post)
        rollout = env.rollout

        def timed_rollout(*a, **k):
            t = time.perf_counter()
            try:
                return rollout(*a, **k)
            finally:
                if self.active:
                    self.rollout_s += time.perf_counter() - t

        env.rollout = timed_rollout
        return self


class _OpenLoop:
    """Writes ``actions[:, t]`` at rollout step ``t`` (a class: ``env.rollout`` wraps bare functions)."""

    def __init__(self, actions):
        self.actions = actions
        self.t = 0

    def __call__(self, td):
        td.set("action", self.actions[:, self.t])
        self.t += 1
        return td


class MbrlICEMPolicy:
    """mbrl-lib's ICEMOptimizer as a closed-loop policy on a TorchRL model env (benchmark peer)."""

    def __init__(self, env, horizon, iterations, population, top_k):
        cfg = omegaconf.OmegaConf.create(
            {
                "_target_": "mbrl.planning.ICEMOptimizer",
                "num_iterations": iterations,
                "elite_ratio": top_k / population,
                "population_size": population,
                "population_decay_factor": 1.25,
                "colored_noise_exponent": 2.0,
                "keep_elite_frac": 0.3,
                "alpha": 0.1,
                "lower_bound": "???",
                "upper_bound": "???",
                "return_mean_elites": False,
                "device": "cpu",
            }
        )
        spec = env.action_spec
        self.env = env
        self.horizon = horizon
        self.optimizer = mbrl.planning.TrajectoryOptimizer(
            cfg, spec.space.low.numpy(), spec.space.high.numpy(), planning_horizon=horizon
        )

    def __call__(self, td):
        root = td.select("observation")

        def returns(actions):  # (n, H, A) -> (n,)
            n = actions.shape[0]
            batch = root.unsqueeze(0).expand(n).clone()
            out = self.env.rollout(self.horizon, _OpenLoop(actions), auto_reset=False, tensordict=batch,
                                   break_when_any_done=False)
            return out["next", "reward"].sum((1, 2))

        with torch.no_grad():
            plan = self.optimizer.optimize(returns)
        td.set("action", torch.as_tensor(plan[0], dtype=torch.float32))
        return td


class _SeededColoredNoise:
    """Stands in for the ``colorednoise`` module inside pytorch_icem, with a seeded generator."""

    def __init__(self, noise):
        self.powerlaw_psd_gaussian = noise


class PytorchICEMPolicy:
    """pytorch_icem's ``iCEM`` (UM-ARM-Lab, 0.1.0) as a closed-loop policy on a TorchRL model env (peer).

    pytorch_icem has no action bounds: it samples ``mean + std * noise`` unclipped and leaves the bounds to
    the dynamics. The adapter clips every sequence into the env's bounds before it is evaluated, and the
    executed action too, which is what an env that saturates its inputs does. Its cost of a sequence is the
    negative return of that (clipped) sequence rolled out through the env from the current state, so
    evaluations are counted exactly as for every other planner. Its own defaults are kept (colored-noise
    exponent 3, keep 0.5 of the elites, momentum 0.05, zero initial mean, shifted distribution between
    calls); ``sigma`` is set to a quarter of the action range, the same initial std as the other planners.
    """

    def __init__(self, env, horizon, iterations, population, top_k, seed):
        spec = env.action_spec
        self.low, self.high = spec.space.low.float(), spec.space.high.float()
        self.env, self.horizon = env, horizon
        self.root = None
        # pytorch_icem draws its coloured noise with colorednoise.powerlaw_psd_gaussian and no random_state,
        # i.e. from fresh OS entropy on every call: unseeded. The adapter hands it a seeded generator.
        self.rng = np.random.default_rng(seed)
        noise = colorednoise.powerlaw_psd_gaussian
        self.noise = lambda exponent, size: noise(exponent, size, random_state=self.rng)

        def dynamics(x, u):  # the state is carried by the env rollout in the cost below
            return x

        def trajectory_cost(x, u):
            u = torch.maximum(torch.minimum(u, self.high), self.low)
            n = u.shape[0]
            batch = self.root.unsqueeze(0).expand(n).clone()
            out = self.env.rollout(self.horizon, _OpenLoop(u), auto_reset=False, tensordict=batch,
                                   break_when_any_done=False)
            return -out["next", "reward"].sum((1, 2))

        nx, nu = env.observation_spec["observation"].shape[-1], spec.shape[-1]
        # pytorch_icem 0.1.0 checks ``len(sigma.shape) != nu``, which rejects every sigma (even its default)
        # when nu > 1; a (1, ..., 1, nu) tensor passes that check and broadcasts like a (nu,) one.
        sigma = ((self.high - self.low) / 4).reshape(*([1] * (nu - 1)), nu)
        self.icem = pytorch_icem.iCEM(dynamics, trajectory_cost, nx, nu, sigma=sigma, num_samples=population,
                                      num_elites=top_k, horizon=horizon, warmup_iters=iterations,
                                      online_iters=iterations, device="cpu")

    def __call__(self, td):
        self.root = td.select("observation")
        pytorch_icem.icem.colorednoise = _SeededColoredNoise(self.noise)
        with torch.no_grad():
            action = self.icem.command(td["observation"])
        td.set("action", torch.maximum(torch.minimum(action.float(), self.high), self.low))
        return td


def make_planner(name, env, horizon, population, seed):
    top_k = max(2, math.ceil(0.1 * population))
    if name == "icem":
        return ICEMPlanner(env, horizon, 3, population, top_k, seed=seed)
    if name == "icem+grad":
        return ICEMPlanner(env, horizon, 3, population, top_k, seed=seed, grad_steps=5)
    if name == "icem-bounded":
        return ICEMPlanner(env, horizon, 3, population, top_k, seed=seed, **ICEM_VARIANTS["icem-bounded"])
    if name == "cem":
        return CEMPlanner(env, horizon, 5, population, top_k)
    if name == "mppi":
        return MPPIPlanner(env, RewardToGo(), 1.0, horizon, 5, population, top_k)
    if name == "mbrl-icem":
        return MbrlICEMPolicy(env, horizon, 3, population, top_k)
    raise ValueError(name)


def closed_loop(env, policy, meter, steps):
    """Run ``policy`` for ``steps`` env steps; returns (cost, per-call seconds)."""
    td = env.reset()
    cost, call_s = 0.0, 0.0
    for _ in range(steps):
        meter.active = True
        t = time.perf_counter()
        td = policy(td)
        call_s += time.perf_counter() - t
        meter.active = False
        with torch.no_grad():
            td = env.step(td)
        cost -= float(td["next", "reward"].detach())
        td = step_mdp(td, keep_other=False).select("observation")
        td = TensorDict(observation=td["observation"].detach(), batch_size=[])
    return cost, call_s / steps


PROBLEMS = {
    # name: (factory, horizon, episode steps)
    "pendulum": (PendulumSwingUpEnv, 20, 50),
    "point_mass": (PointMassEnv, 10, 30),
}


def run(problems, planners, grid, seeds, out_png):
    results = {}  # (problem, planner, population) -> dict
    for prob in problems:
        factory, horizon, steps = PROBLEMS[prob]
        for name in planners:
            pops = grid[name]
            for pop in pops:
                costs, calls, samples, model, roll = [], [], [], [], []
                for seed in range(seeds):
                    env = factory()
                    meter = Meter(horizon).attach(env)
                    torch.manual_seed(seed)
                    policy = make_planner(name, env, horizon, pop, seed)
                    cost, call_s = closed_loop(env, policy, meter, steps)
                    costs.append(cost)
                    calls.append(call_s)
                    samples.append(meter.rows / horizon / steps)
                    model.append(meter.model_s / steps)
                    roll.append(meter.rollout_s / steps)
                r = {
                    "cost": statistics.mean(costs),
                    "cost_std": statistics.stdev(costs) if len(costs) > 1 else 0.0,
                    "samples": statistics.mean(samples),
                    "call_ms": 1e3 * statistics.mean(calls),
                    "model_ms": 1e3 * statistics.mean(model),
                    "rollout_ms": 1e3 * statistics.mean(roll),
                }
                results[(prob, name, pop)] = r
                print(
                    f"{prob:10s} {name:10s} N={pop:4d} samples/step={r['samples']:7.1f} "
                    f"cost={r['cost']:9.3f}±{r['cost_std']:.3f} call={r['call_ms']:.1f}ms",
                    flush=True,
                )
    return results


def report(results, problems, planners, grid, seeds, out_png):
    print(f"\n## Closed-loop cost vs samples ({seeds} seeds; mean ± std)\n")
    print("| problem | planner | N | samples/step | cost | ms/call | model ms | rollout machinery ms | planner own ms |")
    print("|---|---|---|---|---|---|---|---|---|")
    for prob in problems:
        for name in planners:
            for pop in grid[name]:
                r = results[(prob, name, pop)]
                print(
                    f"| {prob} | {name} | {pop} | {r['samples']:.1f} | {r['cost']:.3f} ± {r['cost_std']:.3f} | "
                    f"{r['call_ms']:.1f} | {r['model_ms']:.1f} | {r['rollout_ms'] - r['model_ms']:.1f} | "
                    f"{r['call_ms'] - r['rollout_ms']:.1f} |"
                )
    print("\n## Samples to reach CEM's final cost (ratio = CEM's budget / planner's budget)\n")
    print("| problem | CEM final cost (samples/step) | planner | samples/step to reach it | ratio |")
    print("|---|---|---|---|---|")
    for prob in problems:
        cem_pop = max(grid["cem"])
        cem = results[(prob, "cem", cem_pop)]
        for name in planners:
            if name == "cem":
                continue
            reach = [results[(prob, name, p)]["samples"] for p in grid[name]
                     if results[(prob, name, p)]["cost"] <= cem["cost"]]
            if reach:
                s = min(reach)
                ratio = f"{cem['samples'] / s:.1f}x"
                got = f"{s:.1f}"
            else:
                ratio, got = "not reached", "-"
            print(f"| {prob} | {cem['cost']:.3f} ({cem['samples']:.0f}) | {name} | {got} | {ratio} |")
    print("\n## Planner's own time per call (call time minus model compute), at the largest common N\n")
    print("| problem | planner | N | ms/call | model ms | call - model ms | call - env.rollout ms |")
    print("|---|---|---|---|---|---|---|")
    common = max(set.intersection(*(set(grid[n]) for n in planners)))
    for prob in problems:
        for name in planners:
            r = results[(prob, name, common)]
            print(f"| {prob} | {name} | {common} | {r['call_ms']:.1f} | {r['model_ms']:.1f} | "
                  f"{r['call_ms'] - r['model_ms']:.1f} | {r['call_ms'] - r['rollout_ms']:.1f} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(problems), figsize=(6 * len(problems), 4.5), squeeze=False)
    for ax, prob in zip(axes[0], problems, strict=True):
        for name in planners:
            xs = [results[(prob, name, p)]["samples"] for p in grid[name]]
            ys = [results[(prob, name, p)]["cost"] for p in grid[name]]
            es = [results[(prob, name, p)]["cost_std"] / math.sqrt(seeds) for p in grid[name]]
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=name)
        ax.set_xscale("log")
        ax.set_xlabel("imagined trajectories per env step")
        ax.set_ylabel("closed-loop episode cost (lower is better)")
        h, t = PROBLEMS[prob][1], PROBLEMS[prob][2]
        ax.set_title(f"{prob} (H={h}, {t} steps, {seeds} seeds, ± s.e.m.)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    os.makedirs(os.path.dirname(out_png), exist_ok=True)
    fig.savefig(out_png, dpi=120)
    print(f"\nplot: {out_png}")


# -- iCEM against its peers on bounded problems (--peers) ----------------------------------------------------

PEER_PROBLEMS = {
    "point_mass_far": (
        lambda: PointMassEnv(initial_observation=torch.tensor([-3.0, 0.5, 0.0, 0.0]),
                             action_low=[-0.3, -1.0], action_high=[1.0, 1.0]),
        "point mass from (-3, 0.5), x force in [-0.3, 1]: the optimum rides the x upper bound (the far one)"),
    # name: (factory, description). Every one: 12 MPC steps, horizon 10, 4 iterations per call.
    "point_mass_asym": (
        lambda: PointMassEnv(initial_observation=torch.tensor([1.0, -0.5, 0.0, 0.0]),
                             action_low=[-0.3, -1.0], action_high=[1.0, 1.0]),
        "point mass from (1, -0.5) to the origin, x force in [-0.3, 1]: the optimum rides the x lower bound"),
    "point_mass_corner": (
        lambda: PointMassEnv(initial_observation=torch.tensor([3.0, 2.0, 0.0, 0.0]),
                             action_low=[-0.3, -0.5], action_high=[1.0, 1.0]),
        "point mass from (3, 2), forces in [-0.3, 1] x [-0.5, 1]: both axes on their lower bounds"),
    "pendulum_asym": (
        lambda: PendulumSwingUpEnv(action_low=-0.5, action_high=2.0),
        "pendulum hanging down, torque in [-0.5, 2]: swings on a one-sided torque"),
}
# The point-mass problems are linear-quadratic with box bounds: every call's planning problem is a convex QP,
# so the receding-horizon controller that solves each one exactly has a single closed-loop return, the figure a
# perfect optimiser would reach (the pendulum's is not convex: its reference is a long ICEMPlanner run).
CONVEX_PEER_PROBLEMS = ("point_mass_far", "point_mass_asym", "point_mass_corner")
PEER_BUDGETS = (48, 96, 192, 384, 768, 1536, 3072)
PEER_STEPS, PEER_HORIZON, PEER_ITERS = 12, 10, 4


def _top_k(population):
    return max(2, math.ceil(0.1 * population))


def _evaluations_per_call(name, population):
    """Steady-state trajectory evaluations per call (a warm start present), as each implementation counts."""
    k = _top_k(population)
    if name == "pytorch-icem":
        return PEER_ITERS * population  # kept elites are part of the population and re-evaluated
    if name == "mbrl-icem":
        kept = math.ceil(0.3 * k)
        pops = [math.ceil(max(population * 1.25 ** -i, 2 * k)) for i in range(PEER_ITERS)]
        # kept (shifted) elites re-evaluated every iteration but the last, which adds the mean instead
        return sum(pops) + kept * (PEER_ITERS - 1) + 1
    variant = ICEM_VARIANTS.get(name, {})
    kept = math.ceil(variant.get("keep_elites_fraction", 0.3) * k)
    decay = variant.get("population_decay", 1.25)
    pops = [min(population, max(int(population * decay ** -i), 2 * k)) for i in range(PEER_ITERS)]
    # the gradient step rolls its candidates out once per step and once more to score the last step
    grad = (variant.get("grad_steps", 0) + 1) * variant.get("grad_candidates", 1) if variant.get("grad_steps") else 0
    return sum(pops) + kept + grad  # shifted elites at the first iteration; later kept elites are not re-simulated


def _population_for(name, budget):
    return min(range(2, budget + 1), key=lambda n: (abs(_evaluations_per_call(name, n) - budget), n))


# icem-bounded: chosen on seeds 5-24 (docs/benchmarks/planners_peers.md, 2026-12-21 session 41): pytorch_icem's
# population schedule, momentum, kept elites, Bessel-corrected elite std and prior tail, with the noise spectrum of
# the colorednoise package, beside this project's wider cold start (init_std 1.25, warm 0.5). Held-out check:
# --seeds 20 --first-seed 25 and --first-seed 45.
ICEM_VARIANTS = {"icem": {}, "icem-project": {"bound_handling": "project", "init_std": 1.0},
                 "icem-bounded": {"bound_handling": "project", "init_std": 1.25, "init_mean": 0.0,
                                  "warm_init_std": 0.5, "noise_beta": 3.0, "noise_edge_power": "full",
                                  "population_decay": 1.0, "keep_elites_fraction": 0.5, "alpha": 0.05,
                                  "elite_std_correction": 1, "shift_tail": "prior"}}


def make_peer(name, env, population, seed):
    if name in ICEM_VARIANTS:
        icem_kwargs = ICEM_VARIANTS[name]
        return ICEMPlanner(env, PEER_HORIZON, PEER_ITERS, population, _top_k(population), seed=seed, **icem_kwargs)
    if name == "mbrl-icem":
        return MbrlICEMPolicy(env, PEER_HORIZON, PEER_ITERS, population, _top_k(population))
    if name == "pytorch-icem":
        return PytorchICEMPolicy(env, PEER_HORIZON, PEER_ITERS, population, _top_k(population), seed)
    raise ValueError(name)


def _exact_plan(env, root, warm=None, first=None, restarts=3):
    """The horizon-``PEER_HORIZON`` plan from state ``root`` solved to tolerance: ``(return, plan (H, A))``.

    scipy's L-BFGS-B (box bounds; the gradient by autograd through the model env itself) rather than a hand-written
    QP solver: it is the bounded quasi-Newton method made for this. Started from ``warm`` and from ``restarts``
    random points; on the convex problems they agree. ``first`` pins the first action (for the regret of an action).
    """
    from scipy.optimize import minimize

    spec = env.action_spec
    low, high = spec.space.low.double().numpy(), spec.space.high.double().numpy()
    horizon, dim = PEER_HORIZON, spec.shape[-1]
    lo, hi = np.tile(low, horizon), np.tile(high, horizon)
    if first is not None:
        lo[:dim] = hi[:dim] = np.asarray(first, dtype=np.float64)

    def negative_return(x):
        u = torch.tensor(x.reshape(horizon, dim), requires_grad=True)
        td, total = root.clone(), 0.0
        for t in range(horizon):
            td.set("action", u[t].to(spec.dtype))
            td = env.step(td)
            total = total + td["next", "reward"].double().sum()
            td = step_mdp(td)
        (grad,) = torch.autograd.grad(-total, u)
        return -float(total.detach()), grad.numpy().ravel()

    rng = np.random.default_rng(0)
    starts = [np.zeros_like(lo) if warm is None else warm] + [rng.uniform(lo, hi) for _ in range(restarts)]
    best = min((minimize(negative_return, np.clip(x0, lo, hi), jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi, strict=True)),
                         options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 5000}) for x0 in starts),
               key=lambda r: r.fun)
    return -float(best.fun), best.x.reshape(horizon, dim)


def exact_mpc_trajectory(factory):
    """The exact receding-horizon controller on a convex peers problem: each call's plan solved by
    :func:`_exact_plan` (warm-started from the shifted previous one), its first action executed, ``PEER_STEPS``
    times. Returns ``(closed-loop return, the states it planned from)``: a perfect optimiser's figure."""
    env = factory()
    td, total, warm, states = env.reset(), 0.0, None, []
    for _ in range(PEER_STEPS):
        root = td.select("observation")
        states.append(root.clone())
        _, plan = _exact_plan(env, root, warm)
        td.set("action", torch.as_tensor(plan[0], dtype=env.action_spec.dtype))
        td = env.step(td)
        total += float(td["next", "reward"].sum())
        td = step_mdp(td)
        warm = np.concatenate([plan[1:], plan[-1:]]).ravel()
    return total, states


def planning_regret(problems, planners, budgets, seeds, first_seed=0):
    """Per-call regret on the exact controller's states: ``J*(s) - J*(s | first action = a)``, where ``a`` is the
    action a planner executes from ``s`` (each planner fed the same ``PEER_STEPS`` states in order, warm-starting
    from its own previous call) and ``J*`` the exact planning return. Zero is a perfect call. Unlike the closed-loop
    return, it does not let an early error be paid back later in the episode, and needs far fewer seeds."""
    print(f"\n## Planning regret per call on the exact controller's states ({PEER_STEPS} calls, horizon "
          f"{PEER_HORIZON}, {PEER_ITERS} iterations, seeds {first_seed}..{first_seed + seeds - 1}; mean of "
          "J*(s) - J*(s | a))\n")
    print("| problem | evals/call | " + " | ".join(planners) + " |")
    print("|---|---|" + "---|" * len(planners))
    out = {}
    for prob in problems:
        factory = PEER_PROBLEMS[prob][0]
        env = factory()
        _, states = exact_mpc_trajectory(factory)
        exact = [_exact_plan(env, s) for s in states]
        for budget in budgets:
            cells = []
            for name in planners:
                regrets = []
                for seed in range(first_seed, first_seed + seeds):
                    run_env = factory()
                    torch.manual_seed(seed)
                    policy = make_peer(name, run_env, _population_for(name, budget), seed)
                    for s, (j, plan) in zip(states, exact, strict=True):
                        action = policy(s.clone())["action"].double().numpy()
                        regrets.append(j - _exact_plan(env, s, plan.ravel(), first=action, restarts=0)[0])
                out[(prob, name, budget)] = statistics.mean(regrets)
                cells.append(f"{out[(prob, name, budget)]:.2e}")
            print(f"| {prob} | {budget} | " + " | ".join(cells) + " |", flush=True)
    return out


def run_peers(problems, planners, budgets, seeds, first_seed=0):
    """Every (problem, budget) cell runs all planners seed by seed, interleaved (seed 0 of every planner, then
    seed 1, ...), so a change of machine load during the run falls on all of them alike and the time ratios
    compare calls made at the same moment; the planner order rotates with the seed."""
    results = {}
    for prob in problems:
        factory = PEER_PROBLEMS[prob][0]
        for budget in budgets:
            pops = {name: _population_for(name, budget) for name in planners}
            rets = {name: [] for name in planners}
            calls = {name: [] for name in planners}
            evals = {name: [] for name in planners}
            for j, seed in enumerate(range(first_seed, first_seed + seeds)):
                for name in planners[j % len(planners):] + planners[: j % len(planners)]:
                    env = factory()
                    meter = Meter(PEER_HORIZON).attach(env)
                    torch.manual_seed(seed)
                    policy = make_peer(name, env, pops[name], seed)
                    cost, call_s = closed_loop(env, policy, meter, PEER_STEPS)
                    rets[name].append(-cost)
                    calls[name].append(call_s)
                    evals[name].append(meter.rows / PEER_HORIZON / PEER_STEPS)
            for name in planners:
                results[(prob, name, budget)] = {
                    "return": statistics.mean(rets[name]),
                    "std": statistics.stdev(rets[name]) if seeds > 1 else 0.0,
                    "evals": statistics.mean(evals[name]), "call_ms": 1e3 * statistics.mean(calls[name]),
                    "population": pops[name], "returns": rets[name]}
                r = results[(prob, name, budget)]
                print(f"{prob:18s} {name:13s} budget {budget:5d} (N={pops[name]:4d}) evals/call {r['evals']:7.1f} "
                      f"return {r['return']:10.4f} ± {r['std']:.4f}  {r['call_ms']:.1f} ms/call", flush=True)
        # the best known return: the best cell, or the reference, whichever is higher. The reference is the exact
        # receding-horizon controller on the convex problems, else a long ICEMPlanner run (10 iterations of 1,024
        # candidates with the gradient step, about 8,000 evaluations per call)
        if prob in CONVEX_PEER_PROBLEMS:
            results[(prob, "reference")] = exact_mpc_trajectory(factory)[0]
            results[(prob, "reference_kind")] = "exact receding-horizon controller"
        else:
            rets = []
            for seed in range(first_seed, first_seed + seeds):
                env = factory()
                torch.manual_seed(seed)
                planner = ICEMPlanner(env, PEER_HORIZON, 10, 1024, 32, seed=seed, grad_steps=20, init_std=1.0,
                                      bound_handling="project")
                rets.append(-closed_loop(env, planner, Meter(PEER_HORIZON), PEER_STEPS)[0])
            results[(prob, "reference")] = statistics.mean(rets)
            results[(prob, "reference_kind")] = "long ICEMPlanner run"
        results[(prob, "best")] = max([results[(prob, "reference")]] + [
            r["return"] for (p, *_), r in results.items() if p == prob and isinstance(r, dict)])
    return results


def paired_difference(mine, peer):
    """Mean and standard error of ``mine[s] - peer[s]`` over the seeds both ran (the same start and seed per pair)."""
    if len(mine) != len(peer) or not mine:
        raise ValueError(f"paired_difference: expected two equal, non-empty lists of returns, got {len(mine)} and {len(peer)}")
    diffs = [a - b for a, b in zip(mine, peer, strict=True)]
    se = statistics.stdev(diffs) / math.sqrt(len(diffs)) if len(diffs) > 1 else math.inf
    return statistics.mean(diffs), se


def report_peers(results, problems, planners, budgets, seeds, first_seed=0):
    print(f"\n## iCEM implementations, closed loop ({PEER_STEPS} MPC steps, horizon {PEER_HORIZON}, "
          f"{PEER_ITERS} iterations, {seeds} seeds ({first_seed}..{first_seed + seeds - 1}); "
          "gap = 1 - return / best known return)\n")
    for prob in problems:
        print(f"**{prob}**: {PEER_PROBLEMS[prob][1]}; best known return {results[(prob, 'best')]:.5f} "
              f"(reference, {results[(prob, 'reference_kind')]}: {results[(prob, 'reference')]:.5f})\n")
        print("| budget (evals/call) | " + " | ".join(f"{n} return (gap) | {n} evals, ms/call" for n in planners) + " |")
        print("|---" * (1 + 2 * len(planners)) + "|")
        best = results[(prob, "best")]
        for b in budgets:
            cells = []
            for n in planners:
                r = results[(prob, n, b)]
                gap = (best - r["return"]) / abs(best)
                cells += [f"{r['return']:.4f} ± {r['std']:.4f} ({100 * gap:.1f}%)", f"{r['evals']:.0f}, {r['call_ms']:.1f}"]
            print(f"| {b} | " + " | ".join(cells) + " |")
        print()
    print("### Summary: gap to the best known return (time per call)\n")
    print("| problem | evals/call | " + " | ".join(planners) + " |")
    print("|---|---|" + "---|" * len(planners))
    for prob in problems:
        best = results[(prob, "best")]
        for b in budgets:
            cells = [f"{100 * (best - results[(prob, n, b)]['return']) / abs(best):.1f}% "
                     f"({results[(prob, n, b)]['call_ms']:.1f} ms)" for n in planners]
            print(f"| {prob} | {b} | " + " | ".join(cells) + " |")
    print()
    ours = [n for n in planners if n in ICEM_VARIANTS]
    peers = [n for n in planners if n not in ICEM_VARIANTS]
    if not ours or not peers:
        return
    for mine in ours:
        settings = ", ".join(f"{k}={v!r}" for k, v in ICEM_VARIANTS[mine].items()) or "its defaults"
        fails, beyond = [], 0
        for prob in problems:
            for b in budgets:
                r = results[(prob, mine, b)]["return"]
                peer = max(peers, key=lambda n: results[(prob, n, b)]["return"])
                top = results[(prob, peer, b)]["return"]
                if r < top - 1e-9 * abs(top):  # equal returns (both on the optimum) count as a tie
                    diff, se = paired_difference(results[(prob, mine, b)]["returns"], results[(prob, peer, b)]["returns"])
                    beyond += diff + 2 * se < 0
                    fails.append(f"{prob} at {b}: {r:.4f} < {top:.4f} (by {100 * (top - r) / abs(top):.3f}%; "
                                 f"paired difference {diff:+.2e} ± {2 * se:.1e})")
        noise = f"; {beyond} of them beyond twice the paired standard error over the seeds" if fails else ""
        print(f"target ({mine}: ICEMPlanner with {settings}): mean return >= the better peer's at every budget "
              f"on every problem: {'met' if not fails else 'NOT met in ' + str(len(fails)) + ' of ' + str(len(problems) * len(budgets)) + ' cells (' + '; '.join(fails) + ')'}{noise}")
        if "mbrl-icem" in planners:
            ratios = [results[(p, mine, b)]["call_ms"] / results[(p, "mbrl-icem", b)]["call_ms"]
                      for p in problems for b in budgets]
            print(f"target ({mine}): wall time per call <= 1.5x mbrl-lib's at equal evaluations: worst ratio "
                  f"{max(ratios):.2f}, median {statistics.median(ratios):.2f}: {'met' if max(ratios) <= 1.5 else 'NOT met'}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="small grid and 2 seeds (smoke run)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--first-seed", type=int, default=0, help="--peers: seeds first_seed .. first_seed + seeds - 1")
    parser.add_argument("--regret", action="store_true",
                        help="--peers: the per-call planning regret on the convex problems instead of closed-loop returns")
    parser.add_argument("--budgets", type=int, nargs="+", default=None, help="--peers: evaluations per call")
    parser.add_argument("--peers", action="store_true",
                        help="ICEMPlanner against mbrl-lib's and pytorch_icem's iCEM on bounded problems, by budget")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "docs", "figures",
                                                        "planners_cost_vs_samples.png"))
    args = parser.parse_args()
    if (args.regret or args.budgets) and not args.peers:
        parser.error("--regret and --budgets apply to --peers only")
    if args.seeds < 1:
        parser.error(f"--seeds: expected at least 1, got {args.seeds}")
    torch.set_num_threads(args.threads)
    if args.peers:
        peers = list(ICEM_VARIANTS) + (["mbrl-icem"] if HAVE_MBRL else []) + (
            ["pytorch-icem"] if HAVE_PYTORCH_ICEM else [])
        if len(peers) < 3:
            print(f"peer implementations missing ({sorted({'mbrl-icem', 'pytorch-icem'} - set(peers))}): {PEERS_INSTALL}")
        problems = list(PEER_PROBLEMS)
        budgets = tuple(args.budgets) if args.budgets else PEER_BUDGETS if not args.quick else (48, 384)
        if any(b < 8 for b in budgets):
            parser.error(f"--budgets: expected evaluations per call >= 8, got {budgets}")
        seeds = 2 if args.quick else args.seeds
        t = time.perf_counter()
        if args.regret:
            planning_regret(list(CONVEX_PEER_PROBLEMS), peers, budgets, seeds, args.first_seed)
            print(f"total wall time {time.perf_counter() - t:.0f} s (torch threads: {args.threads})")
            return
        results = run_peers(problems, peers, budgets, seeds, args.first_seed)
        report_peers(results, problems, peers, budgets, seeds, args.first_seed)
        print(f"total wall time {time.perf_counter() - t:.0f} s (torch threads: {args.threads})")
        return
    planners = ["icem", "icem-bounded", "icem+grad", "cem", "mppi"] + (["mbrl-icem"] if HAVE_MBRL else [])
    if not HAVE_MBRL:
        print("mbrl-lib not importable: its ICEMOptimizer is left out (pip install --no-deps mbrl==0.2.0 termcolor)")
    small = [8, 16, 32, 64, 128]
    large = [16, 64, 256]
    if args.quick:
        small, large, args.seeds = [8, 32], [16, 64], 2
    grid = {n: (large if n in ("cem", "mppi") else small) for n in planners}
    t = time.perf_counter()
    results = run(args.problems, planners, grid, args.seeds, args.out)
    report(results, args.problems, planners, grid, args.seeds, os.path.normpath(args.out))
    print(f"total wall time {time.perf_counter() - t:.0f} s (torch threads: {args.threads})")


if __name__ == "__main__":
    main()

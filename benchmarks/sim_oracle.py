"""How far can the planner get with a perfect model? iCEM on the true Genesis simulator, horizon 1.

The recipe's ``planner=sim_oracle`` exists where a task has a cheap batched model (SyntheticPoke). On the
Genesis tasks a candidate is one primitive on the one CPU scene (about 1-2 s at the cpu preset), so the
oracle lives here, kept small: iCEM with ``--candidates`` samples for ``--iterations`` iterations, planning
one primitive ahead (:class:`deformnet_envs.env.SimulatorStepModel`: every candidate run from the saved
state, the state restored), for the recipe's episode length on each task's **test** goals.

Rows, per task, on the same goals (episode ``i`` has test goal ``i mod G`` and planner/random seed ``i``):

* ``No-op``: the start state against the goal (the start is the task's own, the same for every episode).
* ``Random``: uniform actions for the whole episode.
* ``Oracle``: greedy iCEM on the simulator, acting every step.
* ``Oracle, gate``: the same episodes cut before the first step that raised the true cost (the recipe's
  stop gate with a perfect model; the actions up to the cut are the same, so it pairs exactly).

A task where the gated oracle stays near 1× the No-op cost is one where one-primitive lookahead with this
planner cannot reach the goal at all; a task where it is far below is one where the learned model is what
is missing. Ratios are mean cost / mean No-op cost over the episodes, with the paired bootstrap interval of
the cost removed (``deformnet_rl.scoring.cost_reduction``).

Usage::

    python benchmarks/sim_oracle.py --task pile                       # 2 episodes (one per test goal)
    python benchmarks/sim_oracle.py --task pinch poke --episodes 4 --json out.json --markdown out.md
    python benchmarks/sim_oracle.py --from-json a.json b.json --markdown all.md --figure all.png  # no simulation
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_module
from tensordict import TensorDict
from torchrl.data import Bounded
from tqdm import tqdm

from deformnet_recipes.deformnet.deformnet_utils import _genesis_gym_env, unwrapped_env
from deformnet_rl.planners.oracle import SimOraclePolicy
from deformnet_rl.scoring import cost_reduction

GENESIS_TASKS = ("pinch", "poke", "write", "push", "pile", "transport")


def raw_env(task: str, preset: str):
    """The gymnasium env of ``task`` exactly as the recipe builds it at ``preset`` (test goals)."""
    import gymnasium as gym

    import deformnet_envs  # noqa: F401  (registers the ids)

    with initialize_config_module(config_module="deformnet_recipes.deformnet", version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"task={task}", f"preset={preset}"])
    return unwrapped_env(_genesis_gym_env(cfg, "test", gym)), cfg


def run_episode(env, goal: str, act) -> list[float]:
    """Costs ``[start, after step 1, ...]`` of one episode; ``act(obs, step) -> action``. Ends like the
    recipe's episodes: at the env's step limit, on success, or on an unstable (undone) step."""
    obs, info = env.reset(options={"goal": goal})
    costs = [float(info["cost"])]
    for step in range(env.max_steps):
        obs, _, terminated, truncated, info = env.step(act(obs, step))
        costs.append(float(info["cost"]))
        if terminated or truncated:
            break
    return costs


def gated(costs: list[float]) -> list[float]:
    """The episode cut before its first step that did not lower the true cost (then it does nothing)."""
    out = [costs[0]]
    for c in costs[1:]:
        if c >= out[-1]:
            break
        out.append(c)
    return out


def bench_task(task: str, *, preset: str, episodes: int, candidates: int, iterations: int) -> dict:
    t0 = time.perf_counter()
    env, cfg = raw_env(task, preset)
    build_s = time.perf_counter() - t0
    goals = env.task.test_goals
    dim = env.task.action_dim
    spec = Bounded(-1.0, 1.0, shape=(dim,))
    model = env.one_step_model()
    p = cfg.planning
    rows = {"No-op": [], "Random": [], "Oracle": [], "Oracle, gate": []}
    goal_of = [goals[i % len(goals)] for i in range(episodes)]
    t_oracle = 0.0
    for i in tqdm(range(episodes), desc=f"{task}: episodes", leave=False):
        goal = goal_of[i]
        rng = np.random.default_rng(i)
        rand = run_episode(env, goal, lambda obs, step, rng=rng: rng.uniform(-1, 1, dim).astype(np.float32))
        policy = SimOraclePolicy(model, spec, planning_horizon=1, optim_steps=iterations,
                                 num_candidates=candidates, top_k=max(2, candidates // 4), grad_steps=0,
                                 init_std=p.init_std, bound_handling=p.bound_handling, seed=i)

        def oracle_act(obs, step, policy=policy):
            td = TensorDict(particles=torch.as_tensor(obs["particles"]),
                            goal_particles=torch.as_tensor(obs["goal_particles"]))
            return policy(td)["action"].numpy()

        t1 = time.perf_counter()
        orc = run_episode(env, goal, oracle_act)
        t_oracle += time.perf_counter() - t1
        rows["No-op"].append([rand[0]])
        rows["Random"].append(rand)
        rows["Oracle"].append(orc)
        rows["Oracle, gate"].append(gated(orc))
        tqdm.write(f"  {task} episode {i} ({goal}): No-op {rand[0]:.4f}  Random {rand[-1]:.4f}  "
                   f"Oracle {orc[-1]:.4f} (gate {rows['Oracle, gate'][-1][-1]:.4f})  costs {np.round(orc, 4).tolist()}")
    noop = np.array([r[0] for r in rows["No-op"]])
    summary = {}
    for name, traces in rows.items():
        final = np.array([t[-1] for t in traces])
        red = cost_reduction(final, noop)
        summary[name] = {"final": final.tolist(), "ratio": float(final.mean() / noop.mean()), "removed": red,
                         "steps": float(np.mean([len(t) - 1 for t in traces])), "traces": traces}
    return {"task": task, "preset": preset, "metric": env.task.metric, "goals": goal_of, "episodes": episodes,
            "candidates": candidates, "iterations": iterations, "simulated_candidates": model.calls,
            "oracle_seconds": t_oracle, "build_seconds": build_s,
            "seconds_per_candidate": t_oracle / max(model.calls, 1), "rows": summary}


def markdown(results: list[dict]) -> str:
    lines = ["| task | cost | iCEM budget | No-op | Random | Oracle (removed) | Oracle, gate (removed) | oracle steps "
             "kept (gate) | episodes | candidates simulated (s each) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        rows = r["rows"]

        def cell(name, rows=rows):
            red = rows[name]["removed"]
            return f"{rows[name]['ratio']:.2f} ({red['mean']:+.2f} [{red['low']:+.2f}, {red['high']:+.2f}])"

        cost = {"chamfer_distance": "CD", "soft_iou": "1 − SIoU", "d2cd": "D2CD"}.get(r["metric"], r["metric"])
        lines.append(f"| {r['task']} | {cost} | {r['candidates']} × {r['iterations']} | 1 | "
                     f"{rows['Random']['ratio']:.2f} | {cell('Oracle')} | "
                     f"{cell('Oracle, gate')} | {rows['Oracle, gate']['steps']:.1f} of "
                     f"{rows['Oracle']['steps']:.1f} | {r['episodes']} | {r['simulated_candidates']} "
                     f"({r['seconds_per_candidate']:.2f}) |")
    return "\n".join(lines)


def cost_by_step(result: dict, row: str) -> np.ndarray:
    """Mean cost after each step ÷ the mean No-op cost; an episode that ended keeps its last cost."""
    traces = result["rows"][row]["traces"]
    steps = max(len(t) for t in result["rows"]["Oracle"]["traces"] + result["rows"]["Random"]["traces"])
    padded = np.array([t + [t[-1]] * (steps - len(t)) for t in traces])
    noop = np.mean([t[0] for t in result["rows"]["No-op"]["traces"]])
    return padded.mean(0) / noop


def figure(results: list[dict], path: Path) -> None:
    """One panel per task: cost after each step ÷ No-op's for Random and the oracle (acting every step,
    and gated), one pair of lines per budget when ``results`` holds several runs of a task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in results))
    cols = min(3, len(tasks))
    rows = -(-len(tasks) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 2.8 * rows), squeeze=False)
    for ax in axes.flat[len(tasks):]:
        ax.axis("off")
    for ax, task in zip(axes.flat, tasks, strict=False):  # spare panels are off
        runs = [r for r in results if r["task"] == task]
        y = cost_by_step(runs[0], "Random")
        ax.plot(range(len(y)), y, "C3:", marker="o", ms=3, label=f"Random ({runs[0]['episodes']} ep.)")
        for k, r in enumerate(runs):
            budget = f"{r['candidates']}×{r['iterations']}, {r['episodes']} ep."
            for row, style in (("Oracle", "-"), ("Oracle, gate", "--")):
                y = cost_by_step(r, row)
                ax.plot(range(len(y)), y, style, color=f"C{2 * k}", marker="o", ms=3, label=f"{row} {budget}")
        ax.axhline(1.0, color="k", lw=0.8, label="No-op")
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylim(0, 2.0)
    for row in axes:
        row[0].set_ylabel("cost ÷ No-op cost")
    axes.flat[0].legend(fontsize=6)
    fig.suptitle("iCEM on the true simulator, horizon 1, test goals", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", nargs="+", default=list(GENESIS_TASKS), choices=GENESIS_TASKS)
    parser.add_argument("--preset", default="cpu_long", help="the recipe preset whose env is used")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per task (goal i mod G, seed i)")
    parser.add_argument("--candidates", type=int, default=8, help="iCEM samples per iteration")
    parser.add_argument("--iterations", type=int, default=2, help="iCEM iterations per step")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--markdown", type=Path, default=None)
    parser.add_argument("--figure", type=Path, default=None, help="cost after each step, one panel per task (png)")
    parser.add_argument("--from-json", type=Path, nargs="+", default=None,
                        help="re-tabulate and plot earlier --json outputs instead of simulating")
    args = parser.parse_args()
    if args.from_json:  # re-tabulate: no simulation
        results = [r for f in args.from_json for r in json.loads(f.read_text())]
    else:
        if args.episodes < 1 or args.candidates < 2 or args.iterations < 1:
            parser.error("--episodes >= 1, --candidates >= 2 and --iterations >= 1")
        results = []
        for task in args.task:
            r = bench_task(task, preset=args.preset, episodes=args.episodes, candidates=args.candidates,
                           iterations=args.iterations)
            results.append(r)
            print(f"== {task}: {r['episodes']} episodes, {r['simulated_candidates']} candidates simulated, "
                  f"{r['seconds_per_candidate']:.2f} s each, oracle {r['oracle_seconds']:.0f} s, env build "
                  f"{r['build_seconds']:.0f} s", flush=True)
            for name, row in r["rows"].items():
                red = row["removed"]
                print(f"   {name:13s} {row['ratio']:.3f} x No-op  removed {red['mean']:+.2f} [{red['low']:+.2f}, "
                      f"{red['high']:+.2f}]  steps {row['steps']:.1f}", flush=True)
            if args.json:  # written after every task: a long run keeps what it measured
                args.json.write_text(json.dumps(results, indent=1))
        print()
    table = markdown(results)
    print(table)
    if args.markdown:
        args.markdown.write_text(table + "\n")
    if args.figure:
        figure(results, args.figure)

if __name__ == "__main__":
    main()

"""The start of a Genesis run: importing the recipe and Genesis and building the first scene, in two import orders.

Quadrants, Genesis's kernel compiler, inspects the calling frame of each kernel Genesis defines at import
(``quadrants.lang.kernel_impl._inside_class``, through ``inspect.getframeinfo``). For a kernel defined at module
level that frame is importlib's, whose file does not exist, and ``inspect.getmodule`` then scans all of
``sys.modules`` on every call: the import's time grows with how much was imported before it. The recipe imports
torchrl, tensordict, hydra and wandb (about 4,600 modules), so ``deformnet-rl train`` imports Genesis before them
when the task runs on it (``deformnet_recipes.cli._import_genesis_first``).

Each measurement is a fresh process (import order only exists per process), timing:

- ``recipe first``: ``import deformnet_recipes.deformnet.deformnet``, then ``gymnasium.make`` of the task (which
  imports Genesis and builds its scene), as before;
- ``Genesis first``: ``import genesis``, then the same two.

The two orders alternate, ``--repeats`` times each, so that a change of the machine's load hits both. Genesis's kernel
cache is warm after the first process; a fresh machine's first build (about 1.5 min) is not part of these figures.

Usage::

    .venv/bin/python benchmarks/startup.py                 # Pinch, 3 repeats per order
    .venv/bin/python benchmarks/startup.py --task Pile --repeats 5
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

_CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
if sys.argv[1] == "genesis":
    import genesis  # noqa: F401
t1 = time.perf_counter()
import deformnet_recipes.deformnet.deformnet  # noqa: F401
t2 = time.perf_counter()
import gymnasium as gym
import deformnet_envs  # noqa: F401
env = gym.make(f"DeformNet/{sys.argv[2]}-v0", preset="cpu", goal_split="train")
env.reset(seed=0)
t3 = time.perf_counter()
print(json.dumps({"genesis": t1 - t0, "recipe": t2 - t1, "env": t3 - t2, "total": t3 - t0,
                  "modules": len(sys.modules)}))
"""


def run_once(order: str, task: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, order, task], capture_output=True, text=True,
                         env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if out.returncode != 0:  # the child's own error (Genesis missing, a scene that fails to build), not a timing
        raise SystemExit(f"startup.py: the {order}-first process failed:\n{out.stderr.strip()[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Pinch")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats: expected a positive count, got {args.repeats}")
    from deformnet_envs import TASKS  # the Genesis tasks (no simulator imported here)

    if args.task not in TASKS:
        parser.error(f"--task: expected one of the Genesis tasks {list(TASKS)}, got {args.task!r}")
    run_once("genesis", args.task)  # warms Genesis's kernel cache, so neither order pays the first build
    runs = {"recipe": [], "genesis": []}
    for _ in range(args.repeats):
        for order in ("recipe", "genesis"):
            runs[order].append(run_once(order, args.task))
    print(f"{args.task}, cpu preset, {args.repeats} fresh processes per order (alternating), load average "
          f"{os.getloadavg()[0]:.1f}; seconds, median:\n")
    print("| order | import Genesis | import the recipe | make + reset the env | total |\n|---|---|---|---|---|")
    medians = {}
    for order, label in (("recipe", "recipe first (before)"), ("genesis", "Genesis first (the CLI now)")):
        m = {k: statistics.median(r[k] for r in runs[order]) for k in ("genesis", "recipe", "env", "total")}
        medians[order] = m
        print(f"| {label} | {m['genesis']:.1f} | {m['recipe']:.1f} | {m['env']:.1f} | {m['total']:.1f} |")
    print(f"\nratio recipe-first / Genesis-first total: {medians['recipe']['total'] / medians['genesis']['total']:.2f}; "
          f"saved {medians['recipe']['total'] - medians['genesis']['total']:.1f} s per Genesis run's start")


if __name__ == "__main__":
    main()

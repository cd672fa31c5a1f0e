"""``deformnet-rl``: the console entry point of the recipes.

    deformnet-rl train task=pinch preset=cpu [key=value ...]
    deformnet-rl train method=nerf_dy task=pinch preset=cpu [key=value ...]
    deformnet-rl train method=ppo task=pinch preset=cpu [key=value ...]
    deformnet-rl train method=nerf_rl task=pinch preset=cpu [key=value ...]
    deformnet-rl train method=dreamer_v2 task=pinch preset=cpu [key=value ...]
    deformnet-rl evaluate checkpoint=results/<run>/checkpoint.pt [evaluation.episodes=10 ...]
    deformnet-rl table tasks=[synthetic_poke] methods=[deformnet,nerf_dy] seeds=[0,1,2] preset=cpu output_dir=DIR

``train`` runs :mod:`deformnet_recipes.deformnet.deformnet` with hydra overrides (``method=nerf_dy``: the NeRF-dy
baseline, :mod:`deformnet_recipes.nerf_dy.nerf_dy`, DeformNet's pipeline with a deterministic MLP model); ``evaluate`` rebuilds the
models of a checkpoint and runs the closed-loop evaluation again (the checkpoint's config, overridable;
``task=<name>`` only checks that the checkpoint is of that task). Unknown keys are errors in both. The
results table has a No-op row (each episode's start state) and the fraction of its cost each method removes.
``table`` runs every (task, method, seed) cell as its own run folder (finished cells are not run again) and
writes the paper's Table I layout (:mod:`deformnet_recipes.table`).
"""
from __future__ import annotations

import sys

USAGE = __doc__

# Errors that mean "the command line or a file it names is wrong": printed as one line, exit status 2.
# Anything else is a bug and keeps its traceback.
_USER_ERRORS = (ValueError, FileNotFoundError)
METHODS = ("deformnet", "nerf_dy", "ppo", "nerf_rl", "dreamer_v2")  # method=<name> of `train`: a recipe package under deformnet_recipes


def _fail(command: str, err: BaseException) -> int:
    print(f"deformnet-rl {command}: {err}", file=sys.stderr)
    return 2


def _override_problem(overrides: list[str]) -> str | None:
    """What is wrong with ``train``'s overrides, in one line, before hydra turns it into a page: an argument
    that is not ``key=value``, an unknown key, or a task/preset file that does not exist."""
    from deformnet_recipes.deformnet.config_keys import CONFIG_DIR, known_config_keys

    known = known_config_keys()
    groups = {g: sorted(p.stem for p in (CONFIG_DIR / g).glob("*.yaml")) for g in ("task", "preset")}
    for item in overrides:
        if item.startswith("-"):
            continue  # hydra's own flags (--help, --cfg job, ...)
        if "=" not in item:
            return f"override {item!r}: expected key=value"
        key, value = item.split("=", 1)
        key = key.lstrip("+~")
        if key in groups:
            if value not in groups[key]:
                return f"{key}={value!r}: no such {key}; expected one of {groups[key]}"
            continue
        if key.startswith("hydra.") or key.startswith("task.table_scale."):
            continue
        if key not in known:
            near = sorted(k for k in known if k.split(".")[0] == key.split(".")[0])
            hint = f"; keys of {key.split('.')[0]!r}: {near}" if near else ""
            return f"unknown config key {key!r} in override {item!r}{hint}"
    return None


def _import_genesis_first(overrides: list[str]) -> bool:
    """Import Genesis before the recipe's own imports when ``train``'s task runs on it; returns whether it did.

    Quadrants, Genesis's kernel compiler, inspects the calling frame of each of the ~1,000 kernels Genesis defines at
    import (``_inside_class``, through ``inspect.getframeinfo``). For a kernel defined at module level that frame is
    importlib's own, whose file does not exist, so every such call scans all of ``sys.modules``
    (``inspect.getmodule`` never finds it in its cache): the import's time grows with what was imported before it.
    After the recipe's imports (torchrl, hydra, wandb: about 4,600 modules) importing Genesis and building the first
    Pinch scene took longer than with Genesis imported first (``benchmarks/startup.py`` times both orders). A task
    that runs elsewhere (``synthetic_poke``, ``env.backend=maniskill2``) imports nothing here. An ImportError is left
    to the env, whose own import of Genesis then names what is missing.
    """
    for item in overrides:
        if item.startswith("env.backend=") and item.split("=", 1)[1] != "genesis":
            return False
    tasks = [item.split("=", 1)[1] for item in overrides if item.startswith("task=")]
    from deformnet_envs import TASKS  # the Genesis tasks: gymnasium and the task specs, no simulator

    if tasks:
        task = tasks[-1]
    else:  # config.yaml's default task (its defaults list)
        import yaml

        from deformnet_recipes.deformnet.config_keys import CONFIG_DIR

        defaults = yaml.safe_load((CONFIG_DIR / "config.yaml").read_text()).get("defaults", [])
        task = next((d["task"] for d in defaults if isinstance(d, dict) and "task" in d), None)
    if task is None or task.capitalize() not in TASKS:
        return False
    try:
        import genesis  # noqa: F401
    except ImportError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from deformnet_rl.allocator import retain_freed_memory

    retain_freed_memory()  # large temporaries reuse the heap instead of fresh page-faulted mmaps (1.3x a NeRF step)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    command, rest = argv[0], argv[1:]
    if command == "train":
        methods = [a.split("=", 1)[1] for a in rest if a.startswith("method=")]
        rest = [a for a in rest if not a.startswith("method=")]
        method = methods[-1] if methods else "deformnet"
        if method not in METHODS:
            return _fail("train", f"method={method!r}: expected one of {list(METHODS)}")
        problem = _override_problem(rest)
        if problem:
            return _fail("train", problem)
        _import_genesis_first(rest)  # before the recipe's imports (torchrl, hydra, wandb, ...)
        sys.argv = [sys.argv[0], *rest]
        # hydra's own errors and the recipe's config errors exit with one line
        import importlib

        importlib.import_module(f"deformnet_recipes.{method}.{method}").main()
        return 0
    if command == "evaluate":
        from deformnet_recipes.deformnet.evaluation import evaluate_checkpoint

        checkpoint = [a for a in rest if a.startswith("checkpoint=")]
        if len(checkpoint) != 1:
            print("evaluate: expected exactly one checkpoint=PATH argument\n" + USAGE, file=sys.stderr)
            return 2
        from deformnet_rl.checkpoint import CheckpointError

        overrides = [a for a in rest if not a.startswith("checkpoint=")]
        try:
            evaluate_checkpoint(checkpoint[0].split("=", 1)[1], overrides)
        except (CheckpointError, *_USER_ERRORS) as err:
            return _fail("evaluate", err)
        return 0
    if command == "table":
        from deformnet_recipes.table import main as table_main
        from deformnet_recipes.table import parse_arguments

        try:
            parse_arguments(rest)  # every argument checked before any cell runs
        except ValueError as err:
            return _fail("table", err)
        return table_main(rest)
    print(f"unknown command {command!r}; expected 'train', 'evaluate' or 'table'\n" + USAGE, file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())

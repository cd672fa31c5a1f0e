"""``deformnet-rl``: the console entry point of the recipes.

    deformnet-rl train task=pinch preset=cpu [key=value ...]
    deformnet-rl evaluate checkpoint=results/<run>/checkpoint.pt [evaluation.episodes=10 ...]

``train`` runs :mod:`deformnet_recipes.deformnet.deformnet` with hydra overrides; ``evaluate`` rebuilds the
models of a checkpoint and runs the closed-loop evaluation again (the checkpoint's config, overridable;
``task=<name>`` only checks that the checkpoint is of that task). Unknown keys are errors in both. The
results table has a No-op row (each episode's start state) and the fraction of its cost each method removes.
"""
from __future__ import annotations

import sys

USAGE = __doc__


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    command, rest = argv[0], argv[1:]
    if command == "train":
        from deformnet_recipes.deformnet import deformnet

        sys.argv = [sys.argv[0], *rest]
        deformnet.main()
        return 0
    if command == "evaluate":
        from deformnet_recipes.deformnet.evaluation import evaluate_checkpoint

        checkpoint = [a for a in rest if a.startswith("checkpoint=")]
        if len(checkpoint) != 1:
            print("evaluate: expected exactly one checkpoint=PATH argument\n" + USAGE, file=sys.stderr)
            return 2
        overrides = [a for a in rest if not a.startswith("checkpoint=")]
        evaluate_checkpoint(checkpoint[0].split("=", 1)[1], overrides)
        return 0
    print(f"unknown command {command!r}; expected 'train' or 'evaluate'\n" + USAGE, file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())

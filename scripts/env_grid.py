"""Write a PNG grid of every task's camera views and goals (in the style of the paper's Fig. 3).

One row per task: the V views of the initial state, then every goal seen from view 0 (test goals are
marked). Usage::

    .venv/bin/python scripts/env_grid.py [--out docs/figures/env_grid.png] [--resolution 96]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import deformnet_envs  # noqa: E402, F401 - registers the envs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/figures/env_grid.png")
    parser.add_argument("--resolution", type=int, default=96)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--goal-view", type=int, default=1, help="camera index the goals are shown from")
    parser.add_argument("--tasks", nargs="+", default=["Pinch", "Poke", "Write", "Push", "Pile", "Transport"])
    args = parser.parse_args()

    rows = []
    for name in args.tasks:
        env = gym.make(f"DeformNet/{name}-v0", resolution=args.resolution, num_views=args.views).unwrapped
        obs, _ = env.reset(seed=0)
        tiles = [(obs["rgb"][v], f"{name}: view {v}") for v in range(obs["rgb"].shape[0])]
        for goal in env.goals.values():
            split = "test" if goal.name in env.task.test_goals else "train"
            tiles.append((goal.rgb[args.goal_view], f"goal '{goal.name}' ({split})"))
        rows.append(tiles)
        env.close()

    cols = max(len(r) for r in rows)
    fig, axes = plt.subplots(len(rows), cols, figsize=(1.6 * cols, 1.75 * len(rows)), squeeze=False)
    for r, tiles in enumerate(rows):
        for c in range(cols):
            ax = axes[r][c]
            ax.axis("off")
            if c < len(tiles):
                ax.imshow(tiles[c][0])
                ax.set_title(tiles[c][1], fontsize=6)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    _shrink_png(out)
    print(f"wrote {out}")


def _shrink_png(path: Path, colors: int = 96) -> None:
    """Re-save as a palette PNG: a few times smaller, indistinguishable for these flat renders."""
    from PIL import Image

    with Image.open(path) as img:
        small = img.convert("RGB").quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)


if __name__ == "__main__":
    main()

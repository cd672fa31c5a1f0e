"""The scripts under examples/ run on a checkpoint the recipe wrote, and say what was wrong with bad arguments."""
import json
import runpy
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_module
from test_recipe import TINY

from deformnet_recipes.deformnet import deformnet
from deformnet_rl.checkpoint import CheckpointError

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _example(name: str) -> dict:
    return runpy.run_path(str(EXAMPLES / name), run_name="example")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("run")
    with initialize_config_module(config_module="deformnet_recipes.deformnet", version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*TINY, f"output_dir={run}", "collect.rounds=0",
                                                       "evaluation.episodes=1", "evaluation.compare_random=false",
                                                       "evaluation.compare_oracle=false", "diagnostics.enabled=false"])
    deformnet.main(cfg)
    return run / "checkpoint.pt"


def test_torchrl_planners_scores_cem_mppi_and_icem_on_the_same_episodes(checkpoint, tmp_path, capsys):
    out = tmp_path / "planners.json"
    results = _example("torchrl_planners.py")["main"]([str(checkpoint), "--episodes", "2", "--json", str(out)])
    names = ["iCEM (DeformNet)", "No-op", "CEM (TorchRL)", "MPPI (TorchRL)", "Random"]
    assert list(results) == names
    printed = capsys.readouterr().out
    assert all(f"| {name}" in printed for name in names)
    # every planner ran the No-op row's episodes: the same start states, one action at least
    starts = [ep["chamfer_distance"] for ep in results["No-op"]["episodes"]]
    for name in names:
        assert len(results[name]["episodes"]) == 2
        if name != "No-op":
            assert [ep["start_chamfer_distance"] for ep in results[name]["episodes"]] == starts
    saved = json.loads(out.read_text())
    assert set(saved) == set(names) and "mean" in saved["CEM (TorchRL)"]["reduction"]
    assert saved["No-op"]["costs"] == starts  # the task's cost (CD) of each episode, in order


def test_torchrl_planners_names_a_bad_checkpoint_split_and_count(tmp_path, checkpoint):
    main = _example("torchrl_planners.py")["main"]
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        main([str(bad)])
    with pytest.raises(ValueError, match="goal_split"):
        main([str(checkpoint), "--split", "nowhere", "--episodes", "1"])
    with pytest.raises(SystemExit):
        main([str(checkpoint), "--episodes", "0"])


def test_own_training_loop_runs_every_step_and_scores_against_no_op(capsys):
    main = _example("own_training_loop.py")["main"]
    results = main(["--trajectories", "6", "--nerf-updates", "2", "--rssm-updates", "3", "--episodes", "2"])
    assert list(results) == ["DeformNet (this loop)", "No-op", "Random"]
    assert results["No-op"]["ratio"] == 1.0 and results["No-op"]["mean"] == 0.0
    assert all(r["n"] == 2 and np.isfinite(r["cd"]) for r in results.values())
    assert "| No-op | " in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--episodes", "0"])


def test_the_readme_python_blocks_run_in_order():
    """The README's code (the parts wired by hand, then NeRF-dy's model on the same env) runs as printed."""
    import re

    text = (EXAMPLES.parent / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 2
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    assert namespace["rollout"]["action"].shape == (3, 2)
    assert namespace["policy"].__class__.__name__ == "LatentMPCPolicy"

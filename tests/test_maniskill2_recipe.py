"""The DeformNet recipe end to end on ManiSkill2 (``env.backend=maniskill2``), and the env features it uses.

Runs only where mani-skill2 imports, i.e. inside ``.venv-maniskill2`` (``bash scripts/maniskill2_venv.sh``,
plus the recipe's packages it installs); the main suite runs this file there as a subprocess
(``tests/test_maniskill2_backend.py::test_recipe_on_maniskill2_in_its_venv``). The recipe run is tiny
(2-step episodes, a handful of updates): about 3 minutes on a shared 2-core machine.
"""
import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest

SETUP = "bash scripts/maniskill2_venv.sh"
_HAVE = importlib.util.find_spec("mani_skill2") is not None and importlib.util.find_spec("sapien") is not None

pytestmark = [
    pytest.mark.maniskill2,
    pytest.mark.skipif(not _HAVE, reason=f"mani-skill2 is not importable here: run {SETUP}, then this file with "
                                         f".venv-maniskill2/bin/python -m pytest -m maniskill2"),
]

if _HAVE:
    from deformnet_envs import maniskill2_levels as levels
    from deformnet_envs.backends import maniskill2 as ms2

TINY = [
    "task=pinch", "env.backend=maniskill2", "preset=cpu", "logger.backend=csv", "collect.rotation_augmentation=false",
    "env.max_steps=2", "collect.random_trajectories=2", "collect.rounds=1", "collect.trajectories_per_round=1",
    "representation.updates=4", "representation.batch_size=2", "representation.num_rays=64",
    "representation.num_samples=8", "representation.nerf_hidden_dim=32", "representation.nerf_layers=2",
    "representation.deformation_dim=16", "representation.appearance_dim=8", "dynamics.updates=4", "train_block=2",
    "dynamics.batch_size=2", "dynamics.sequence_length=2", "dynamics.belief_dim=16", "dynamics.hidden_dim=16",
    "dynamics.num_categoricals=4", "dynamics.num_classes=4", "planning.num_candidates=8", "planning.top_k=2",
    "planning.optim_steps=2", "evaluation.episodes=1", "diagnostics.trajectories=1",
    "diagnostics.planner_episodes=1", "evaluation.video=false",
]


def test_splits_metrics_and_seeded_resets(tmp_path):
    levels.generate_pinch_levels(tmp_path)  # 5 levels: column, diagonal, side_notch, slab_x, top_ridge
    train = ms2.ManiSkill2Env("Pinch", tmp_path, num_views=1, resolution=32, goal_split="train", max_steps=3,
                              reward_mode="cost")
    try:
        assert train.split_goal_names("test") == ("diagonal.h5",)
        assert train.split_goal_names("train") == ("column.h5", "side_notch.h5", "slab_x.h5", "top_ridge.h5")
        assert train.max_steps == 3
        obs, info = train.reset(seed=3)
        assert info["level"] in train.split_goal_names("train") and info["goal"] == info["level"]
        for key in ("chamfer_distance", "earth_movers_distance", "soft_iou", "d2cd", "cost"):
            assert np.isfinite(info[key]), key
        assert info["unstable"] is False and isinstance(info["success"], bool)
        assert info["cost"] == pytest.approx(train.goal_cost(obs["particles"], info["level"]))
        again, info2 = train.reset(seed=3)
        assert info2["level"] == info["level"]
        np.testing.assert_array_equal(again["particles"], obs["particles"])
        np.testing.assert_array_equal(again["goal_particles"], obs["goal_particles"])
        qpos = train.maniskill2_env.agent.robot.get_qpos().copy()
        train.reset(seed=3)
        np.testing.assert_array_equal(train.maniskill2_env.agent.robot.get_qpos(), qpos)
        steps = 0
        truncated = False
        while not truncated:
            obs, reward, _, truncated, info = train.step(np.zeros(train.action_space.shape))
            steps += 1
            assert reward == pytest.approx(-info["chamfer_distance"])
        assert steps == 3
        views = train.goal_views("diagonal.h5")
        assert views["rgb"].shape == (1, 32, 32, 3) and views["particles"].shape == obs["particles"].shape
        with pytest.raises(RuntimeError, match="before reset"):  # rendering another level's goal ends the episode
            train.step(np.zeros(train.action_space.shape))
        train.close()
        obs, _ = train.reset(seed=3)  # a closed env builds its scene again
        assert obs["particles"].shape == (levels.PINCH_SIDE**3, 3)
    finally:
        train.close()
    with pytest.raises(ValueError, match=r"goal_split: expected one of \('train', 'test', 'all'\), got 'val'"):
        ms2.ManiSkill2Env("Pinch", tmp_path, goal_split="val")


def test_recipe_runs_end_to_end_on_maniskill2(tmp_path):
    cmd = [sys.executable, "-m", "deformnet_recipes.cli", "train", *TINY, f"output_dir={tmp_path}"]
    run = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "HYDRA_FULL_ERROR": "1"},
                         timeout=900)
    assert run.returncode == 0, (run.stdout + run.stderr)[-4000:]
    assert "| No-op |" in run.stdout and "| Random |" in run.stdout, run.stdout[-3000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert sorted((tmp_path / "maniskill2_levels" / "pinch").glob("*.h5"))
    text = json.dumps(metrics)
    assert "chamfer_distance" in text

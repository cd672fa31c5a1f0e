"""The analytic SyntheticPoke task keeps the suite's contract (it stands in for the simulated tasks in tests)."""
import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

import deformnet_envs  # noqa: F401
from deformnet_rl.metrics import chamfer_distance
from deformnet_rl.transforms import RGBDToPointCloud


@pytest.fixture(scope="module")
def env():
    return gym.make("DeformNet/SyntheticPoke-v0", num_views=2, resolution=24).unwrapped


def test_synthetic_poke_passes_torchrl_spec_checks_with_fused_clouds():
    env = TransformedEnv(GymEnv("DeformNet/SyntheticPoke-v0", num_views=2, resolution=24),
                         RGBDToPointCloud(128, bounds=([-0.06, -0.06, 0.001], [0.06, 0.06, 0.05])))
    check_env_specs(env, seed=0)
    td = env.rollout(2)
    assert td["point_cloud"].shape == (2, 128, 6) and td["goal_point_cloud"].shape == (2, 128, 6)


def test_a_poke_dents_the_slab_by_more_than_a_millimetre(env):
    obs, _ = env.reset(seed=0)
    after, *_ = env.step(np.array([0.0, 0.0], dtype=np.float32))
    cd = float(chamfer_distance(torch.from_numpy(obs["particles"]), torch.from_numpy(after["particles"])))
    assert cd > 1e-3
    assert after["particles"][:, 2].min() >= 0.0  # nothing pushed through the table


def test_each_goal_is_reached_by_its_own_script(env):
    from deformnet_envs.synthetic_poke import _GOALS

    for name, script in _GOALS.items():
        env.reset(seed=0, options={"goal": name})
        for action in script:
            _, reward, terminated, _, info = env.step(np.asarray(action, dtype=np.float32))
        assert info["chamfer_distance"] < 1e-6 and terminated


def test_synthetic_poke_is_deterministic_and_splits_goals(env):
    a = np.array([0.3, -0.2], dtype=np.float32)
    env.reset(seed=5)
    first = env.step(a)[0]
    env.reset(seed=5)
    second = env.step(a)[0]
    assert np.array_equal(first["rgb"], second["rgb"]) and np.array_equal(first["particles"], second["particles"])
    test = gym.make("DeformNet/SyntheticPoke-v0", goal_split="test", resolution=8).unwrapped
    train = gym.make("DeformNet/SyntheticPoke-v0", goal_split="train", resolution=8).unwrapped
    assert set(test._goal_names).isdisjoint(train._goal_names)


@pytest.mark.parametrize("action, message", [([np.nan, 0.0], "non-finite"), ([1.5, 0.0], "outside"),
                                             ([0.0, 0.0, 0.0], "shape")])
def test_bad_actions_are_named(env, action, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(np.asarray(action, dtype=np.float32))


def test_one_step_model_scores_pokes_from_the_current_state_as_a_step_would_and_leaves_it():
    env = gym.make("DeformNet/SyntheticPoke-v0", num_views=2, resolution=8).unwrapped
    with pytest.raises(RuntimeError, match="no episode"):
        env.one_step_model()
    with pytest.raises(RuntimeError, match="no episode"):
        env.current_cost()
    env.reset(seed=0)
    env.step(np.array([0.4, 0.1], dtype=np.float32))  # not the start state: the model must read the current one
    before = env._particles.copy()
    model = env.one_step_model()
    actions = torch.tensor([[0.0, 0.0], [-0.6, 0.5]])
    observation = torch.zeros(2, 3)
    out, reward = model(observation, actions)
    assert out is observation and reward.shape == (2, 1) and model.calls == 2
    np.testing.assert_array_equal(env._particles, before)  # the env is left as it was
    assert env.current_cost() == pytest.approx(env.goal_cost(before, env._goal_name))
    assert abs(float(reward[0] - reward[1])) > 1e-5  # two pokes, two costs
    _, r, *_ = env.step(actions[1].numpy())
    assert float(reward[1]) == pytest.approx(r, abs=1e-6) and env.current_cost() == pytest.approx(-r, abs=1e-6)
    with pytest.raises(ValueError, match="non-finite"):
        model(observation, torch.full((2, 2), float("nan")))
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 2\)"):
        model(observation, torch.zeros(2, 3))

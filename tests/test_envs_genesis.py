"""The Genesis task suite: contract, physics, goals, determinism, errors and TorchRL integration.

One env per task is built per module (a Genesis build takes seconds to minutes) and shared by the tests.
Goals come from the on-disk cache (``$DEFORMNET_ENVS_CACHE`` or ``~/.cache/deformnet_envs``), made on
first use.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from deformnet_envs.backends.genesis import genesis_available

_OK, _WHY = genesis_available()
pytestmark = [pytest.mark.genesis, pytest.mark.skipif(not _OK, reason=f"genesis unavailable: {_WHY}")]

if _OK:
    import gymnasium as gym

    import deformnet_envs  # noqa: F401 - registers the envs
    from deformnet_rl.metrics import chamfer_distance

CENTRAL_PINCH = np.array([0.0, 0.0, -1.0, 0.0, -0.5], dtype=np.float32)


def _cd(a, b) -> float:
    return float(chamfer_distance(torch.as_tensor(a), torch.as_tensor(b)))


@pytest.fixture(scope="module")
def pinch_gym():
    """``torchrl.envs.GymEnv("DeformNet/Pinch-v0")``; its gymnasium env is reached through ``._env``."""
    from torchrl.envs import GymEnv

    env = GymEnv("DeformNet/Pinch-v0")
    yield env
    env.close()


@pytest.fixture(scope="module")
def pinch(pinch_gym):
    return pinch_gym._env.unwrapped


@pytest.fixture(scope="module")
def poke():
    env = gym.make("DeformNet/Poke-v0").unwrapped
    yield env
    env.close()


@pytest.fixture(scope="module")
def write():
    env = gym.make("DeformNet/Write-v0").unwrapped
    yield env
    env.close()


def test_pinch_observation_follows_the_key_contract(pinch):
    obs, info = pinch.reset(seed=0)
    V, P = 4, pinch.sim.num_particles
    assert obs["rgb"].shape == (V, 64, 64, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (V, 64, 64, 1) and obs["depth"].dtype == np.float32
    assert obs["intrinsics"].shape == (V, 3, 3) and obs["extrinsics"].shape == (V, 4, 4)
    assert obs["particles"].shape == (P, 3) and obs["goal_particles"].shape == (P, 3)
    assert obs["goal_rgb"].shape == obs["rgb"].shape and obs["goal_depth"].shape == obs["depth"].shape
    assert pinch.observation_space.contains(obs)
    # Rotation part of camera-to-world is orthonormal; every camera looks down at the object.
    R = obs["extrinsics"][:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (V, 3, 3)), atol=1e-5)
    assert (R[:, 2, 2] < 0).all()  # the optical axis (camera z) points downward
    assert info["cost"] == pytest.approx(_cd(obs["particles"], obs["goal_particles"]), rel=1e-6)


def test_camera_matrices_project_particles_onto_the_rendered_depth(pinch):
    from deformnet_rl.cameras import project_points

    obs, _ = pinch.reset(seed=0)
    H, W = obs["depth"].shape[1:3]
    for v in range(obs["depth"].shape[0]):
        uv, z = project_points(
            torch.from_numpy(obs["particles"]), torch.from_numpy(obs["intrinsics"][v]),
            torch.from_numpy(obs["extrinsics"][v]),
        )
        u, r = uv[:, 0].round().long().numpy(), uv[:, 1].round().long().numpy()
        ok = (u >= 0) & (u < W) & (r >= 0) & (r < H)
        assert ok.mean() > 0.99, "the object must be in view"
        zbuf = np.full((H, W), np.inf)
        np.minimum.at(zbuf, (r[ok], u[ok]), z.numpy()[ok])
        hit = np.isfinite(zbuf)
        gap = obs["depth"][v, ..., 0][hit] - zbuf[hit]
        # The rendered surface is the particle spheres' front, a few mm before the nearest centre; a wrong
        # axis flip, transpose or inverse puts it centimetres away or out of the image.
        assert -0.008 < float(np.median(gap)) < 0.0, f"view {v}: median depth gap {np.median(gap)}"
        assert float(np.mean(np.abs(gap) < 0.01)) > 0.8


def test_pinch_primitive_visibly_deforms_the_cube(pinch):
    obs, _ = pinch.reset(seed=0)
    obs2, reward, terminated, truncated, info = pinch.step(CENTRAL_PINCH)
    moved = _cd(obs["particles"], obs2["particles"])
    assert moved > 0.003, f"CD before/after a central pinch = {moved:.4f} m, expected > 3 mm"
    assert not info["unstable"] and info["substeps"] > 50
    assert reward == pytest.approx(-info["chamfer_distance"])
    assert set(info) >= {"chamfer_distance", "earth_movers_distance", "soft_iou", "d2cd", "cost", "success"}
    # The rendered views change where the fingers squeezed.
    assert np.abs(obs2["rgb"].astype(int) - obs["rgb"].astype(int)).mean() > 2.0


def test_reset_restores_the_initial_state_and_reruns_agree(pinch):
    obs0, info0 = pinch.reset(seed=3)
    a, ra, _, _, _ = pinch.step(CENTRAL_PINCH)
    obs1, info1 = pinch.reset(seed=3)
    assert info1["goal"] == info0["goal"]  # same seed, same goal
    np.testing.assert_array_equal(obs1["particles"], obs0["particles"])  # the restore is exact
    np.testing.assert_array_equal(obs1["rgb"], obs0["rgb"])
    b, rb, _, _, _ = pinch.step(CENTRAL_PINCH)
    # Reruns agree to float32 round-off (measured up to 6e-8 m), not bit for bit.
    np.testing.assert_allclose(a["particles"], b["particles"], rtol=0, atol=1e-6)
    assert ra == pytest.approx(rb, abs=1e-6)
    assert np.abs(a["rgb"].astype(int) - b["rgb"].astype(int)).mean() < 0.5


def test_a_pinch_on_the_turned_scene_is_the_turned_pinch(pinch):
    # collect.rotation_augmentation rests on this: the rotated action from the (symmetric) start cube gives
    # the start result turned by 90 degrees, to the particle-sampling floor (the start cube against itself
    # turned: measured 2.9 mm CD), while the unturned results differ by several times that.
    from deformnet_rl.augmentation import turned_step_distances

    d = turned_step_distances(pinch, [0.6, 0.2, -1.0, 0.3, -0.6])
    assert d["turned"] < 1.3 * d["floor"]
    assert d["unturned"] > 4 * d["floor"]


def test_a_goal_script_replayed_reaches_its_goal(pinch):
    name = "slab_x"
    obs, _ = pinch.reset(options={"goal": name})
    info = None
    for action in pinch.get_goal(name).script:
        obs, _, _, _, info = pinch.step(action)
    assert info["chamfer_distance"] < 1e-4 and info["success"]
    assert info["earth_movers_distance"] < 1e-4
    # The initial state is far from the goal: reaching it is not trivial.
    assert _cd(pinch.get_goal(name).particles, pinch.reset(options={"goal": name})[0]["particles"]) > 0.003


@pytest.mark.parametrize(
    "action, error, match",
    [
        ([0.0, 0.0, float("nan"), 0.0, 0.0], ValueError, "non-finite"),
        ([0.0, 0.0, 0.0, 1.5, 0.0], ValueError, r"\['r_z'\] outside"),
        ([0.0, 0.0, 0.0, 0.0], ValueError, r"expected shape \(5,\)"),
        (["a", 0, 0, 0, 0], TypeError, "numeric"),
    ],
)
def test_bad_actions_raise_naming_the_problem(pinch, action, error, match):
    pinch.reset(seed=0)
    with pytest.raises(error, match=match):
        pinch.step(action)


def test_unstable_step_truncates_with_a_flag_and_the_env_stays_usable(pinch, monkeypatch):
    pinch.reset(seed=0)
    before = pinch.sim.particle_positions()
    original = type(pinch.task).execute

    def blow_up(task, sim, action):
        substeps = original(task, sim, action)
        # A non-finite particle velocity, the signature of an exploding explicit MPM step, then simulate on.
        vel = sim.particle_velocities()
        vel[0] = np.nan
        sim._body.set_particles_vel(torch.from_numpy(vel))
        return substeps + sim.move_tools({"finger_a": (0.0, 0.0, 0.002)}, 0.5)

    monkeypatch.setattr(type(pinch.task), "execute", blow_up)
    obs, _, terminated, truncated, info = pinch.step(CENTRAL_PINCH)
    assert info["unstable"] and truncated and not terminated
    np.testing.assert_array_equal(obs["particles"], before)  # the step was undone
    monkeypatch.undo()
    pinch.reset(seed=0)
    obs, _, _, truncated, info = pinch.step(CENTRAL_PINCH)
    assert not info["unstable"] and not truncated and np.isfinite(obs["particles"]).all()


def test_one_step_model_scores_each_candidate_as_a_step_would_and_restores_the_state(pinch):
    from torchrl.data import Bounded

    from deformnet_rl.planners.oracle import SimOraclePolicy

    obs, info = pinch.reset(seed=0)
    model = pinch.one_step_model()
    actions = torch.stack([torch.as_tensor(CENTRAL_PINCH), torch.tensor([0.9, 0.9, 1.0, 0.0, 1.0])])
    observation = torch.zeros(2, 3)
    out, reward = model(observation, actions)
    assert out is observation and reward.shape == (2, 1) and model.calls == 2
    np.testing.assert_array_equal(pinch.sim.particle_positions(), obs["particles"])  # the state is restored
    # the far, open, high pinch barely touches the cube; the central one deforms it: different costs
    assert abs(float(reward[0] - reward[1])) > 1e-4
    assert pinch.current_cost() == pytest.approx(info["chamfer_distance"], abs=1e-6)  # the start state's cost
    _, r, _, _, _ = pinch.step(CENTRAL_PINCH)
    assert float(reward[0]) == pytest.approx(r, abs=1e-6)  # what the env's step scores (reruns agree to 6e-8 m)
    assert pinch.current_cost() == pytest.approx(-r, abs=1e-6)
    with pytest.raises(ValueError, match="non-finite"):
        model(observation, torch.full((2, 5), float("nan")))
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 5\)"):
        model(observation, torch.zeros(2, 4))
    with pytest.raises(ValueError, match="at most 1 step"):
        SimOraclePolicy(model, Bounded(-1.0, 1.0, shape=(5,)), planning_horizon=2, optim_steps=1,
                        num_candidates=4, top_k=2)


def test_episode_truncates_at_max_steps(pinch):
    default, pinch.max_steps = pinch.max_steps, 2  # two primitives keep the test short
    try:
        pinch.reset(seed=0)
        truncations = [pinch.step(np.array([0.9, 0.9, 1.0, 0.0, 1.0], dtype=np.float32))[3] for _ in range(2)]
    finally:
        pinch.max_steps = default
    assert truncations == [False, True]


def test_goal_splits_are_disjoint_and_test_goals_are_never_drawn_in_training(pinch):
    train, test = set(pinch.task.split("train")), set(pinch.task.split("test"))
    assert train and test and not train & test and train | test == set(pinch.task.goal_names)
    drawn = {pinch.reset(seed=s)[1]["goal"] for s in range(6)}
    assert drawn <= train


def test_lighting_randomisation_changes_appearance_not_geometry(pinch):
    pinch.randomize_lighting = True
    try:
        a, ia = pinch.reset(seed=1)
        b, ib = pinch.reset(seed=2)
    finally:
        pinch.randomize_lighting = False
        pinch.reset(seed=0)
    assert ia["lights"] != ib["lights"]
    np.testing.assert_array_equal(a["particles"], b["particles"])
    np.testing.assert_allclose(a["depth"], b["depth"], atol=1e-5)
    assert np.abs(a["rgb"].astype(int) - b["rgb"].astype(int)).mean() > 3.0


def test_torchrl_gymenv_passes_check_env_specs_and_gives_point_clouds(pinch_gym):
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import check_env_specs

    from deformnet_rl.transforms import RGBDToPointCloud

    check_env_specs(pinch_gym, seed=0)
    env = TransformedEnv(pinch_gym, RGBDToPointCloud(num_points=512, bounds=([-0.1, -0.1, 0.004], [0.1, 0.1, 0.12])))
    td = env.reset()
    cloud = td["point_cloud"]
    assert cloud.shape == (512, 6)
    # Cropped above the table, the fused cloud lies on the cube: points within 1 cm of a particle.
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(td["particles"].numpy()).query(cloud[:, :3].numpy())
    assert float(np.quantile(dist, 0.95)) < 0.01


@pytest.mark.parametrize("task", ["poke", "write"])
def test_surface_task_primitive_deforms_and_reaches_a_goal(task, request):
    env = request.getfixturevalue(task)
    obs, _ = env.reset(seed=0)
    action = np.zeros(env.task.action_dim, dtype=np.float32)
    if task == "write":
        action[:] = [-0.6, 0.0, 0.6, 0.0]
    obs2, _, _, _, info = env.step(action)
    assert not info["unstable"]
    moved = _cd(obs["particles"], obs2["particles"])
    # A single dent / stroke changes a small part of the body: CD above 1 mm.
    assert moved > 0.001, f"{task}: CD before/after = {moved:.4f} m"
    name = env.task.split("train")[0]  # a one-primitive goal
    assert len(env.get_goal(name).script) == 1
    env.reset(options={"goal": name})
    for action in env.get_goal(name).script:
        _, _, _, _, info = env.step(action)
    assert info["chamfer_distance"] < 1e-4 and info["success"], (task, name, info)


def test_write_success_is_relative_to_the_start_so_the_untouched_slab_never_succeeds(write):
    for name in write.task.split("test"):
        _, info = write.reset(options={"goal": name})
        assert info["soft_iou"] == pytest.approx(info["soft_iou_start"])
        # the cost ranks the goal itself above doing nothing (at 20^3 cells it did not, for V) ...
        assert info["soft_iou_goal_self"] > info["soft_iou_start"], (name, info)
        # ... and the untouched slab overlaps the goal by most of the goal's own score (why success is relative)
        assert info["soft_iou_start"] >= 0.5 * info["soft_iou_goal_self"]
        assert not info["success"], (name, info)


@pytest.mark.slow
@pytest.mark.parametrize("task", ["pinch", "poke", "write"])
def test_every_goal_script_reaches_its_goal(task, request):
    env = request.getfixturevalue(task)
    for name, goal in env.goals.items():
        env.reset(options={"goal": name})
        for action in goal.script:
            _, _, _, _, info = env.step(action)
        assert info["chamfer_distance"] < 1e-4 and info["success"], (task, name, info)
        if task == "write":  # every goal scores itself above the untouched start
            assert info["soft_iou_goal_self"] > info["soft_iou_start"], (name, info)

"""Push (PBD towel), Pile and Transport (MPM grains) on Genesis: physics, goals, rewards, TorchRL.

One env per task per module, each driven through ``torchrl.envs.GymEnv`` (its gymnasium env is reached
through ``._env.unwrapped`` for the physics checks). Goals come from the on-disk cache, made on first use.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from deformnet_envs.backends.genesis import genesis_available

_OK, _WHY = genesis_available()
pytestmark = [pytest.mark.genesis, pytest.mark.skipif(not _OK, reason=f"genesis unavailable: {_WHY}")]

if _OK:
    import deformnet_envs  # noqa: F401 - registers the envs
    from deformnet_rl.metrics import chamfer_distance, d2cd


def _cd(a, b) -> float:
    return float(chamfer_distance(torch.as_tensor(a), torch.as_tensor(b)))


def _gym(task: str):
    from torchrl.envs import GymEnv

    env = GymEnv(f"DeformNet/{task}-v0")
    return env


@pytest.fixture(scope="module")
def push_gym():
    env = _gym("Push")
    yield env
    env.close()


@pytest.fixture(scope="module")
def pile_gym():
    env = _gym("Pile")
    yield env
    env.close()


@pytest.fixture(scope="module")
def transport_gym():
    env = _gym("Transport")
    yield env
    env.close()


@pytest.fixture(scope="module")
def push(push_gym):
    return push_gym._env.unwrapped


@pytest.fixture(scope="module")
def pile(pile_gym):
    return pile_gym._env.unwrapped


@pytest.fixture(scope="module")
def transport(transport_gym):
    return transport_gym._env.unwrapped


# -- Push ------------------------------------------------------------------------------------------------
def test_push_towel_slides_where_pushed_and_wrinkles(push):
    obs, info = push.reset(seed=0)
    p0 = obs["particles"]
    res = push.task.preset.cloth_resolution
    assert push.action_space.shape == (4,) and p0.shape[0] >= res * res
    # The towel starts flat on the table, 12 cm square.
    assert float(np.ptp(p0[:, 2])) < 1e-4 and float(p0[:, 2].max()) < 0.005
    np.testing.assert_allclose(np.ptp(p0[:, :2], axis=0), [0.12, 0.12], atol=1e-3)
    # Push the left edge 4 cm towards +x (from 2 cm beside the towel, in normalised units of 8 cm).
    obs1, reward, _, _, info1 = push.step(np.array([-1.0, 0.0, -0.25, 0.0], dtype=np.float32))
    p1 = obs1["particles"]
    assert not info1["unstable"] and reward == pytest.approx(-info1["chamfer_distance"])
    left = p0[:, 0] < -0.05
    assert float((p1[left, 0] - p0[left, 0]).mean()) > 0.01, "the pushed edge must move with the stick"
    right = p0[:, 0] > 0.05
    assert float(np.abs(p1[right] - p0[right]).max()) < 0.01, "the far edge must stay (table friction)"
    # Compressed between the stick and the gripped far side, the cloth rises into a wrinkle.
    assert float(p1[:, 2].max()) > 0.006, f"no wrinkle: max height {p1[:, 2].max():.4f} m"
    assert _cd(p0, p1) > 0.001
    assert np.abs(obs1["rgb"].astype(int) - obs["rgb"].astype(int)).mean() > 1.0


def test_push_goal_replays_exactly_and_is_far_from_the_start(push):
    name = push.task.split("train")[0]
    obs, info0 = push.reset(options={"goal": name})
    assert info0["chamfer_distance"] > push.task.success_threshold and not info0["success"]
    for action in push.get_goal(name).script:
        obs, _, terminated, _, info = push.step(action)
    assert info["chamfer_distance"] < 1e-4 and info["success"] and terminated


# -- Pile ------------------------------------------------------------------------------------------------
def test_pile_board_sweeps_grains_towards_the_centre(pile):
    obs, _ = pile.reset(seed=0)
    p0 = obs["particles"]
    assert pile.action_space.shape == (3,)
    assert float(p0[:, 0].max()) == pytest.approx(0.04, abs=0.005)
    # Board from x = 7 cm towards the centre by 5 cm: its face ends at x = 1 cm.
    obs1, _, _, _, info = pile.step(np.array([0.875, 0.0, 2.0 / 3.0], dtype=np.float32))
    p1 = obs1["particles"]
    assert not info["unstable"]
    # The grains were bulldozed ahead of the board's face (x = 1 cm); when it lifts, the mound's back slope
    # slumps a little into the space it left, but the swept strip stays nearly clear.
    q = np.quantile(p1[:, 0], [0.95, 0.999])
    assert q[0] < 0.015 and q[1] < 0.03, f"x quantiles 95% / 99.9%: {q}"
    # The grains piled up in front of the board: the layer got taller; grains are conserved.
    assert float(p1[:, 2].max()) > float(p0[:, 2].max()) + 0.002
    assert p1.shape == p0.shape and np.isfinite(p1).all() and float(p1[:, 2].min()) > -0.001
    # The grains are (nearly) at rest when observed.
    assert float(np.linalg.norm(pile.sim.particle_velocities(), axis=1).max()) < 0.1


def test_pile_delta_d_zero_barely_moves_grains(pile):
    obs, _ = pile.reset(seed=0)
    # From 7 cm out and moving 0 cm, the board is lowered beside the layer and raised again.
    obs1, _, _, _, _ = pile.step(np.array([0.875, 0.0, -1.0], dtype=np.float32))
    assert _cd(obs["particles"], obs1["particles"]) < 5e-4


def test_pile_goal_replays_exactly(pile):
    name = "one_side"  # one primitive
    _, info0 = pile.reset(options={"goal": name})
    assert info0["chamfer_distance"] > pile.task.success_threshold
    for action in pile.get_goal(name).script:
        _, _, _, _, info = pile.step(action)
    assert info["chamfer_distance"] < 1e-4 and info["success"]


# -- Transport -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("task, action, floor_factor", [
    # a long push that folds the towel's edge: the cloth is sensitive (the same push moved by 0.01 lands 2.4 mm
    # away), so the turned result is within twice the floor, not at it (measured 4.0 mm, floor 2.5 mm)
    ("push", [0.1, -0.94, 0.51, 0.08], 2.0),
    ("pile", [0.21, 0.46, 0.09], 1.3),  # grains: at the floor (measured 3.1 mm, floor 2.7 mm)
])
def test_the_turned_primitive_on_the_start_gives_the_turned_result(task, action, floor_factor, request):
    # collect.rotation_augmentation rests on this: from the (symmetric) start state, the task's rotated action
    # gives the first result turned by 90 degrees, to the particle-sampling floor (the start against itself
    # turned), while the unturned results differ by several times that.
    from deformnet_rl.augmentation import turned_step_distances

    d = turned_step_distances(request.getfixturevalue(task), action)
    assert d["turned"] < floor_factor * d["floor"]
    assert d["unturned"] > 4 * d["floor"]


def test_transport_reward_is_d2cd_to_the_goal_region(transport):
    from deformnet_envs.tasks.transport import REGIONS, DiscRegion

    obs, info = transport.reset(options={"goal": "right"})
    region = transport.task.goal_region("right")
    assert isinstance(region, DiscRegion) and region.center_xy == REGIONS["right"][0]
    p = torch.from_numpy(obs["particles"])
    # Independent of the SDF code: the distance of each grain to the disc, in numpy.
    c, r = np.asarray(REGIONS["right"][0]), REGIONS["right"][1]
    by_hand = np.maximum(np.linalg.norm(obs["particles"][:, :2] - c, axis=1) - r, 0.0).mean()
    assert info["d2cd"] == pytest.approx(by_hand, rel=1e-5)
    assert info["cost"] == info["d2cd"] == pytest.approx(float(d2cd(p, region)), rel=1e-6)
    assert info["d2cd"] > 0.01 and not info["success"]  # the heap's centre starts 9 cm from the region's


def test_transport_sweep_carries_the_heap_and_its_goal_lands_in_the_region(transport):
    name = "up"
    obs, info0 = transport.reset(options={"goal": name})
    c0 = obs["particles"][:, :2].mean(0)
    script = transport.get_goal(name).script
    obs1, reward, terminated, _, info = transport.step(script[0])
    c1 = obs1["particles"][:, :2].mean(0)
    # The board swept along +y: the heap's centre moved 4-6 cm in y and under 5 mm in x.
    assert 0.04 < c1[1] - c0[1] < 0.06 and abs(c1[0] - c0[0]) < 0.005
    assert info["d2cd"] < transport.task.success_threshold and info["success"] and terminated
    assert reward == pytest.approx(-info["d2cd"]) and info["d2cd"] < 0.2 * info0["d2cd"]


def test_transport_regions_and_scripts_cover_every_goal(transport):
    names = transport.task.goal_names
    assert set(transport.task.test_goals) <= set(names) and len(names) == 6
    for name in names:
        sdf = transport.task.goal_region(name)
        center = torch.tensor([[*sdf.center_xy, 0.01]], dtype=torch.float64)
        assert float(sdf(center)) == pytest.approx(-sdf.radius)
    with pytest.raises(ValueError, match="goal: expected one of"):
        transport.task.goal_region("nowhere")


# -- every new task ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["push", "pile", "transport"])
def test_torchrl_rollout_with_my_own_actions_and_check_env_specs(task, request):
    from torchrl.envs.utils import check_env_specs

    env = request.getfixturevalue(f"{task}_gym")
    check_env_specs(env, seed=0)
    td = env.reset()
    start = td["particles"].clone()
    dim = env.action_spec.shape[-1]
    actions = [np.linspace(-0.8, 0.8, dim), -np.linspace(-0.6, 0.6, dim)]
    for a in actions:
        td["action"] = torch.as_tensor(a, dtype=torch.float32)
        td = env.step(td)["next"]
        assert torch.isfinite(td["particles"]).all() and td["rgb"].dtype == torch.uint8
        assert td["reward"].shape == (1,) and float(td["reward"]) <= 0.0
    assert (td["particles"] - start).abs().max() > 1e-3  # the actions changed the body
    # reset restores the initial state exactly, whatever ran before.
    torch.testing.assert_close(env.reset()["particles"], start, rtol=0, atol=0)


@pytest.mark.parametrize("task", ["push", "pile", "transport"])
def test_out_of_range_and_misshaped_actions_raise(task, request):
    env = request.getfixturevalue(task)
    env.reset(seed=0)
    dim = env.task.action_dim
    with pytest.raises(ValueError, match="outside the normalised range"):
        env.step(np.full(dim, 1.5, dtype=np.float32))
    with pytest.raises(ValueError, match=rf"expected shape \({dim},\)"):
        env.step(np.zeros(dim + 1, dtype=np.float32))


@pytest.mark.slow
@pytest.mark.parametrize("task", ["push", "pile", "transport"])
def test_every_goal_script_reaches_its_goal(task, request):
    env = request.getfixturevalue(task)
    for name, goal in env.goals.items():
        env.reset(options={"goal": name})
        for action in goal.script:
            _, _, _, _, info = env.step(action)
        assert info["chamfer_distance"] < 1e-4 and info["success"], (task, name, info)


def test_backend_rejects_an_unknown_body_and_a_negative_wait(push):
    from deformnet_envs.backends.base import SceneSpec
    from deformnet_envs.backends.genesis import GenesisBackend

    with pytest.raises(TypeError, match="spec.material: expected a MaterialSpec or a ClothSpec, got str"):
        GenesisBackend(SceneSpec(material="clay", tools=(), cameras=push.scene.cameras))
    with pytest.raises(ValueError, match="duration: expected >= 0 s"):
        push.sim.wait(-0.1)

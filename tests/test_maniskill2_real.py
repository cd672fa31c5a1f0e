"""ManiSkill2 backend stepped for real on the CPU path (mani-skill2 0.5.3, warp on the host, lavapipe).

These run only where mani-skill2 imports, i.e. inside ``.venv-maniskill2`` (``bash
scripts/maniskill2_venv.sh``); the main suite runs this file there as a subprocess
(``tests/test_maniskill2_backend.py::test_real_stepping_in_the_maniskill2_venv``). Each test takes a few
steps only: one Pinch step is about 1.5 s and one Write step about 4 s on a shared 2-core machine.
"""
import importlib.util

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
    from deformnet_envs.maniskill2_check import distance_mm, fused_particle_points, particle_pixel_mask


@pytest.fixture(scope="module")
def level_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ms2_levels")
    levels.generate_pinch_levels(root / "pinch", goals={k: levels.PINCH_GOALS[k] for k in ("slab_x", "column")})
    levels.generate_write_levels(root / "write", goals={"I": levels.WRITE_GOALS["I"]})
    return {"Pinch": root / "pinch", "Write": root / "write"}


@pytest.fixture(scope="module")
def pinch(level_dirs):
    env = ms2.ManiSkill2Env("Pinch", level_dirs["Pinch"], cameras=ms2._default_cameras("Pinch", 2, 64))
    yield env
    env.close()


def _check_contract(env, obs, V, H, W):
    from deformnet_rl.cameras import look_at

    P = obs["particles"].shape[0]
    assert set(obs) == {"rgb", "depth", "intrinsics", "extrinsics", "particles", "goal_rgb", "goal_depth",
                        "goal_particles"}
    assert obs["rgb"].shape == (V, H, W, 3) and obs["rgb"].dtype == np.uint8
    assert obs["goal_rgb"].shape == (V, H, W, 3) and obs["goal_rgb"].dtype == np.uint8
    for key in ("depth", "goal_depth"):
        assert obs[key].shape == (V, H, W, 1) and obs[key].dtype == np.float32 and (obs[key] >= 0).all()
        assert (obs[key] > 0).mean() > 0.5  # the scene's background is drawn too
    assert obs["goal_particles"].shape == (P, 3) and np.isfinite(obs["particles"]).all()
    expected = np.stack([look_at(c.eye, c.target).numpy() for c in env.cameras])
    np.testing.assert_allclose(obs["extrinsics"], expected, atol=1e-4)
    K = obs["intrinsics"]
    assert K.shape == (V, 3, 3)
    np.testing.assert_allclose(K[:, :2, 2], np.broadcast_to([(W - 1) / 2, (H - 1) / 2], (V, 2)), atol=1e-4)
    assert env.observation_space.contains(obs)


def test_pinch_resets_and_steps_through_the_contract(pinch):
    obs, info = pinch.reset(seed=0, options={"level": "slab_x.h5"})
    _check_contract(pinch, obs, 2, 64, 64)
    assert obs["particles"].shape == (levels.PINCH_SIDE**3, 3) and info["level"] == "slab_x.h5"
    # The goal twin is the level's goal, not the start.
    assert np.abs(obs["goal_particles"] - obs["particles"]).max() > 5e-3
    start = obs["particles"].copy()
    a = np.zeros(pinch.action_space.shape, np.float32)
    a[2] = -1.0  # the hand moves down
    for _ in range(3):
        obs, reward, terminated, truncated, info = pinch.step(a)
    _check_contract(pinch, obs, 2, 64, 64)
    assert np.isfinite(reward) and not info["crashed"] and {"success", "progress"} <= set(info)
    # The MPM ran: gravity settles the body (particles moved, still above the ground).
    assert np.abs(obs["particles"] - start).max() > 1e-5
    assert obs["particles"][:, 2].min() > -1e-3


def test_pinch_fused_views_land_on_the_particles(pinch):
    obs, _ = pinch.reset(seed=1, options={"level": "column.h5"})
    obs, *_ = pinch.step(np.zeros(pinch.action_space.shape, np.float32))
    mask = particle_pixel_mask(pinch)
    assert mask.sum() > 2 * 100
    d = distance_mm(fused_particle_points(obs, mask), obs["particles"])
    # Surface points of 5 mm spheres lie up to 5 mm from their centres; a camera off by a pixel at 64 px
    # would add about 4 mm (0.45 m away, focal length 119 px at 64 px).
    assert d["median_mm"] < 6.0 and d["mean_mm"] < 6.0, d
    # The goal twins through the same cameras, cropped to the goal's box.
    g = obs["goal_particles"]
    goal = {"rgb": obs["goal_rgb"], "depth": obs["goal_depth"], "intrinsics": obs["intrinsics"],
            "extrinsics": obs["extrinsics"]}
    dg = distance_mm(fused_particle_points(goal, bounds=(g.min(0) - 0.005, g.max(0) + 0.005)), g)
    assert dg["median_mm"] < 6.0, dg


def test_bad_input_is_rejected_as_the_genesis_envs_reject_it(pinch, level_dirs):
    n = pinch.action_space.shape[0]
    with pytest.raises(RuntimeError, match=r"step\(\) called before reset\(\)"):
        ms2.ManiSkill2Env("Pinch", level_dirs["Pinch"], cameras=ms2._default_cameras("Pinch", 1, 16),
                          check_device=False).step(np.zeros(n))
    pinch.reset(seed=0)
    with pytest.raises(ValueError, match=r"action: non-finite entries \(NaN/inf\)"):
        pinch.step(np.full(n, np.nan))
    with pytest.raises(ValueError, match=rf"action: expected shape \({n},\)"):
        pinch.step(np.zeros(n + 1))
    with pytest.raises(ValueError, match=r"action: entries \[0\] outside the action space's range \[-1, 1\]"):
        pinch.step(np.r_[2.0, np.zeros(n - 1)])
    with pytest.raises(TypeError, match="action: expected a numeric array, got str"):
        pinch.step("up")
    import torch

    obs, reward, *_ = pinch.step(torch.zeros(n))  # a tensor is accepted, as the Genesis envs accept it
    assert np.isfinite(reward)
    with pytest.raises(ValueError, match=r"options\['level'\]: expected one of"):
        pinch.reset(options={"level": "nope.h5"})
    with pytest.raises(ValueError, match=r"options: unknown key\(s\) \['goal'\]"):
        pinch.reset(options={"goal": "slab_x"})


def test_cuda_path_is_refused_here_naming_what_is_missing(level_dirs):
    # No fallback to the CPU: without a GPU the CUDA path names the missing driver.
    if not ms2._probe_cuda_gpu().ok:
        with pytest.raises(ImportError, match=r"ManiSkill2 backend \(cuda\) cannot run here: .*no CUDA GPU"):
            ms2.ManiSkill2Env("Pinch", level_dirs["Pinch"], device="cuda")
    with pytest.raises(ValueError, match="device: expected one of"):
        ms2.ManiSkill2Env("Pinch", level_dirs["Pinch"], device="gpu")


def test_cpu_requirements_name_a_missing_vulkan_layer_and_the_setup(tmp_path, monkeypatch):
    from deformnet_envs.backends import maniskill2_cpu

    monkeypatch.setattr(maniskill2_cpu, "layer_dir", lambda: tmp_path)
    missing = {r.name: r.detail for r in ms2.missing_requirements(device="cpu")}
    assert set(missing) == {"vulkan-layer"}
    assert "VK_LAYER_DEFORMNET_hide_semaphore_fd is not built" in missing["vulkan-layer"]
    assert missing["vulkan-layer"].endswith(f"run {SETUP}")


def test_write_stick_presses_into_the_clay_and_nothing_moves_without_contact(level_dirs):
    env = ms2.ManiSkill2Env("Write", level_dirs["Write"], cameras=ms2._default_cameras("Write", 2, 48))
    try:
        obs, info = env.reset(seed=0)
        _check_contract(env, obs, 2, 48, 48)
        assert obs["particles"].shape == (42 * 42 * 11, 3)
        hand = [link for link in env.maniskill2_env.agent.robot.get_links() if link.name == "panda_hand"][0]
        start_hand = hand.pose.p.copy()
        # Zero action: the arm holds still, 13 cm above the clay, and the clay only settles (before the
        # CPU dense-volume fix the hand read as in contact from there and was thrown across the scene).
        obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, np.float32))
        assert np.abs(hand.pose.p - start_hand).max() < 5e-3 and not info["crashed"]
        settled = obs["particles"].copy()
        assert settled[:, 2].max() < 0.055 and np.abs(settled[:, :2]).max() < 0.106
        # Down (+z in the end-effector frame, 4 cm a step): the stick tip reaches the clay top (5 cm)
        # in the 4th step and then pushes particles aside and up.
        down = np.zeros(env.action_space.shape, np.float32)
        down[2] = 1.0
        for _ in range(5):
            obs, reward, terminated, truncated, info = env.step(down)
        _check_contract(env, obs, 2, 48, 48)
        moved = np.linalg.norm(obs["particles"] - settled, axis=1) > 2e-3
        assert moved.sum() > 500 and obs["particles"][:, 2].max() > settled[:, 2].max() + 1e-3
        assert np.isfinite(reward) and 0.0 <= info["iou"] <= 1.0 and not info["crashed"]
    finally:
        env.close()


def test_torchrl_gymenv_passes_check_env_specs(level_dirs):
    torchrl = pytest.importorskip("torchrl", reason=f"torchrl not installed in this venv ({SETUP} installs it)")
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    import deformnet_envs  # noqa: F401 - registers DeformNet/ManiSkill2-*-v0

    env = GymEnv("DeformNet/ManiSkill2-Pinch-v0", level_dir=str(level_dirs["Pinch"]),
                 cameras=ms2._default_cameras("Pinch", 2, 32))
    try:
        check_env_specs(env, seed=0)
        td = env.rollout(2)
        assert td["rgb"].shape == (2, 2, 32, 32, 3) and td["next", "particles"].shape[-2:] == (1331, 3)
        assert torchrl.__version__.startswith("0.15")
    finally:
        env.close()

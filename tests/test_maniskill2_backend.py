"""ManiSkill2 backend: camera conventions, generated levels, the import guard, and the envs stepped for real.

The real stepping lives in tests/test_maniskill2_real.py, which needs mani-skill2 (its own venv);
:func:`test_real_stepping_in_the_maniskill2_venv` runs it there as a subprocess when the venv exists.
"""
import importlib.util
import math
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from deformnet_envs import maniskill2_levels as levels
from deformnet_envs.backends import maniskill2 as ms2
from deformnet_envs.backends.base import CameraSpec
from deformnet_rl.cameras import intrinsics_from_fov, look_at, unproject_depth

# The level format is HDF5: saving and loading levels needs h5py, the rest of this file does not.
needs_h5py = pytest.mark.skipif(importlib.util.find_spec("h5py") is None,
                                reason="h5py not installed (ManiSkill2 levels are HDF5 files)")

# SAPIEN's camera-pose frame is x forward, y left, z up; these are the OpenGL camera axes in it.
_GL_AXES_IN_POSE = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return rng.uniform(-1, 1, size=(n, 3)), q


def _rotation(q):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.roll(q, -1, axis=-1)).as_matrix()


# -- camera conventions -------------------------------------------------------------------------------
def test_sapien_pose_forward_left_up_map_to_opencv_z_minus_x_minus_y():
    p, q = _random_poses(5)
    T = ms2.sapien_pose_to_opencv(p, q)
    R = _rotation(q)
    for axis, expected in ((0, (0, 0, 0.7)), (1, (-0.7, 0, 0)), (2, (0, -0.7, 0))):
        world = p + 0.7 * R[:, :, axis]
        cam = np.einsum("nji,nj->ni", T[:, :3, :3], world - T[:, :3, 3])
        np.testing.assert_allclose(cam, np.broadcast_to(expected, cam.shape), atol=1e-12)


def test_opengl_model_matrix_gives_the_same_extrinsics_as_the_pose():
    p, q = _random_poses(6, seed=1)
    model = np.zeros((6, 4, 4))
    model[:, :3, :3] = _rotation(q) @ _GL_AXES_IN_POSE
    model[:, :3, 3] = p
    model[:, 3, 3] = 1
    np.testing.assert_allclose(ms2.opengl_model_to_opencv(model), ms2.sapien_pose_to_opencv(p, q), atol=1e-12)


def test_opencv_to_sapien_pose_round_trips():
    p, q = _random_poses(8, seed=2)
    p2, q2 = ms2.opencv_to_sapien_pose(ms2.sapien_pose_to_opencv(p, q))
    np.testing.assert_allclose(p2, p, atol=1e-12)
    # q and -q are the same rotation; the inverse returns w >= 0.
    np.testing.assert_allclose(q2, q * np.sign(q[:, :1]), atol=1e-9)


def test_camera_spec_becomes_a_sapien_pose_looking_at_the_target():
    spec = CameraSpec(eye=(0.3, -0.2, 0.25), target=(0.0, 0.01, 0.02), fov_y=35.0, width=96, height=64)
    cfg = ms2.camera_spec_to_sapien(spec)
    forward = _rotation(np.asarray(cfg["q"]))[:, 0]
    to_target = np.subtract(spec.target, spec.eye)
    assert np.dot(forward, to_target / np.linalg.norm(to_target)) == pytest.approx(1.0, abs=1e-9)
    T = ms2.sapien_pose_to_opencv(cfg["p"], cfg["q"])
    np.testing.assert_allclose(T, look_at(spec.eye, spec.target).numpy(), atol=1e-6)
    assert (cfg["width"], cfg["height"], cfg["fov"]) == (96, 64, pytest.approx(math.radians(35.0)))


def test_sapien_pixel_edge_intrinsics_shift_half_a_pixel_to_integer_centres():
    fov, W, H = 0.9, 80, 60
    K_s = ms2.sapien_intrinsics(fov, W, H)
    K = ms2.sapien_intrinsics_to_opencv(K_s)
    assert (K_s[0, 2], K_s[1, 2]) == (40.0, 30.0)
    np.testing.assert_allclose(K, intrinsics_from_fov(fov, W, H, dtype=torch.float64).numpy(), atol=1e-12)
    i, j = np.meshgrid(np.arange(W), np.arange(H))
    edge = np.stack([i + 0.5, j + 0.5, np.ones_like(i)], -1).reshape(-1, 3).T
    centre = np.stack([i, j, np.ones_like(i)], -1).reshape(-1, 3).T
    np.testing.assert_allclose(np.linalg.solve(K_s, edge), np.linalg.solve(K, centre), atol=1e-12)


def test_maniskill_goal_back_projection_matches_our_unprojection():
    # ManiSkill2's own recipe: pixel centres at +0.5, K^-1 * depth, OpenCV -> OpenGL -> SAPIEN pose frame.
    rng = np.random.default_rng(3)
    W, H = 12, 9
    K_s = ms2.sapien_intrinsics(1.1, W, H)
    p, q = _random_poses(1, seed=4)
    depth = rng.uniform(0.2, 1.0, size=(H, W))
    pix = np.stack([*np.meshgrid(np.arange(0.5, W + 0.5), np.arange(0.5, H + 0.5)), np.ones((H, W))], -1)
    cam = np.linalg.solve(K_s, (pix * depth[..., None]).reshape(-1, 3).T).T * [1, -1, -1]
    cam = cam @ np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]]).T
    theirs = cam @ _rotation(q[0]).T + p[0]
    K = torch.from_numpy(ms2.sapien_intrinsics_to_opencv(K_s))
    T = torch.from_numpy(ms2.sapien_pose_to_opencv(p[0], q[0]))
    ours = unproject_depth(torch.from_numpy(depth), K, T).reshape(-1, 3).numpy()
    np.testing.assert_allclose(ours, theirs, atol=1e-9)


def test_position_texture_becomes_positive_depth_and_zero_where_nothing_drawn():
    pos = np.zeros((2, 3, 4, 4), dtype=np.float32)
    pos[..., 2] = -0.42
    pos[..., 3] = 0.5
    pos[1, 0, 0, 3] = 1.0
    depth = ms2.position_to_depth(pos)
    assert depth.shape == (2, 3, 4, 1) and depth.dtype == np.float32
    assert depth[0].min() == pytest.approx(0.42) and depth[1, 0, 0, 0] == 0.0
    assert float(depth[1].max()) == pytest.approx(0.42)


def test_color_texture_becomes_uint8_rgb():
    c = np.array([[[0.0, 0.5, 1.0, 1.0], [1.2, -0.1, 0.25, 1.0]]], dtype=np.float32)
    out = ms2.color_to_uint8(c)
    assert out.dtype == np.uint8 and out.tolist() == [[[0, 128, 255], [255, 0, 64]]]


def test_camera_conversions_reject_bad_input_naming_the_argument():
    with pytest.raises(ValueError, match="p: 1 non-finite"):
        ms2.sapien_pose_to_opencv([0.0, np.nan, 0.0], [1.0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"q: expected shape \(\.\.\., 4\), got \(3,\)"):
        ms2.sapien_pose_to_opencv([0.0, 0.0, 0.0], [1.0, 0, 0])
    with pytest.raises(ValueError, match="q: expected a non-zero quaternion"):
        ms2.sapien_pose_to_opencv([0.0, 0.0, 0.0], [0.0, 0, 0, 0])
    with pytest.raises(ValueError, match="extrinsics: the 3x3 block is not a rotation"):
        ms2.opencv_to_sapien_pose(np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match=r"position: expected shape \(\.\.\., H, W, 4\)"):
        ms2.position_to_depth(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(TypeError, match="position: expected a float texture, got dtype int32"):
        ms2.position_to_depth(np.zeros((4, 4, 4), np.int32))
    with pytest.raises(ValueError, match="fov_y: expected radians"):
        ms2.sapien_intrinsics(math.pi, 8, 8)


# -- generated levels ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pinch_level(tmp_path_factory):
    goals = {"slab_x": levels.PINCH_GOALS["slab_x"]}
    (path,) = levels.generate_pinch_levels(tmp_path_factory.mktemp("pinch"), goals=goals, seed=0)
    return path


@needs_h5py
def test_pinch_level_has_every_key_pinch_v0_reads(pinch_level):
    lv = levels.load_level(pinch_level)
    n = levels.PINCH_SIDE**3
    shapes = {
        ("init_state", "mpm", "x"): (n, 3), ("init_state", "mpm", "v"): (n, 3),
        ("init_state", "mpm", "F"): (n, 3, 3), ("init_state", "mpm", "C"): (n, 3, 3),
        ("init_state", "mpm", "vc"): (n,), ("init_state", "sapien"): (57,), ("end_state", "mpm", "x"): (n, 3),
        ("model", "particle_mass"): (n,), ("model", "particle_vol"): (n,),
        ("model", "particle_mu_lam_ys"): (n, 3), ("deformed_distance",): (2,),
        ("goal_rgbs",): (4, 128, 128, 3), ("goal_depths",): (4, 128, 128), ("goal_cam_pos",): (4, 3),
        ("goal_cam_rot",): (4, 4), ("goal_cam_intrinsic",): (3, 3),
    }
    for keys, shape in shapes.items():
        node = lv
        for k in keys:
            node = node[k]
        assert node.shape == shape, (keys, node.shape)
    assert lv["goal_rgbs"].dtype == np.uint8
    np.testing.assert_array_equal(lv["init_state"]["mpm"]["F"][7], np.eye(3))
    # The Panda's root pose sits after the two actors' 13 values each.
    np.testing.assert_allclose(lv["init_state"]["sapien"][26:33], [-0.56, 0, 0, 1, 0, 0, 0])
    import h5py

    with h5py.File(pinch_level, "r") as f:
        assert f.attrs["env_id"] == "Pinch-v0" and f.attrs["goal"] == "slab_x"


@needs_h5py
def test_pinch_level_deformed_distance_is_the_chamfer4_of_init_and_goal(pinch_level):
    from scipy.spatial import cKDTree

    lv = levels.load_level(pinch_level)
    a, b = lv["init_state"]["mpm"]["x"].astype(np.float64), lv["end_state"]["mpm"]["x"].astype(np.float64)
    d_ab, d_ba = cKDTree(b).query(a)[0], cKDTree(a).query(b)[0]
    expected = [np.mean(d_ab**4) ** 0.25, np.mean(d_ba**4) ** 0.25]
    np.testing.assert_allclose(lv["deformed_distance"], expected, rtol=1e-9)
    assert min(expected) > 1e-3  # the goal really differs from the start


@needs_h5py
def test_pinch_goal_views_unproject_onto_the_goal_particles(pinch_level):
    from scipy.spatial import cKDTree

    lv = levels.load_level(pinch_level)
    K = torch.from_numpy(ms2.sapien_intrinsics_to_opencv(lv["goal_cam_intrinsic"]))
    T = torch.from_numpy(ms2.sapien_pose_to_opencv(lv["goal_cam_pos"], lv["goal_cam_rot"]))
    depth = torch.from_numpy(lv["goal_depths"].astype(np.float64))
    points = unproject_depth(depth, K.expand(4, 3, 3), T).numpy()[lv["goal_depths"] > 0]
    assert len(points) > 4 * 200
    dist = cKDTree(lv["end_state"]["mpm"]["x"]).query(points)[0]
    # Every drawn pixel lies on a 5 mm particle sphere (up to the splat's flat-disc depth, < 10 %); half a
    # pixel of camera error would move surface points about 1 mm, 20 % of a radius.
    assert float(dist.max()) < levels.PARTICLE_RADIUS * 1.1


def test_pinch_goal_squeezes_the_slab_to_the_gap_and_keeps_its_volume():
    init = levels.pinch_initial_particles(seed=1)
    gap = 0.035
    goal = levels.pinch_goal_particles(init, [(0.0, 0.0, 0.005, 0.0, gap)])
    slab = (np.abs(init[:, 1]) <= levels.PINCH_FINGER_WIDTH / 2) & (init[:, 2] >= 0.005)
    half_before, half_after = np.abs(init[slab, 0]).max(), np.abs(goal[slab, 0]).max()
    # The finger faces at +-gap/2 touch the outermost particle spheres.
    assert 2 * (half_after + levels.PARTICLE_RADIUS) == pytest.approx(gap, rel=1e-5)
    height_before = init[slab, 2].max() - 0.005
    height_after = goal[slab, 2].max() - 0.005
    assert height_after > 1.2 * height_before
    assert half_after * height_after == pytest.approx(half_before * height_before, rel=1e-5)
    np.testing.assert_array_equal(goal[~slab], init[~slab])


def test_write_initial_particles_match_write_v0_slab():
    pts = levels.write_initial_particles()
    assert pts.shape == (42 * 42 * 11, 3)
    np.testing.assert_allclose(pts.min(0), [-0.1025, -0.1025, 0.0], atol=1e-6)
    np.testing.assert_allclose(pts.max(0), [0.1025, 0.1025, 0.05], atol=1e-6)


@needs_h5py
def test_write_level_round_trip_carves_strokes_below_write_v0s_40mm(tmp_path):
    (path,) = levels.generate_write_levels(tmp_path, goals={"I": levels.WRITE_GOALS["I"]})
    lv = levels.load_level(path)
    assert set(lv) == {"goal"}
    goal, init = lv["goal"], levels.write_initial_particles()
    assert goal.shape == init.shape and goal.dtype == np.float32
    # The stroke "I" runs from (0, -0.06) to (0, 0.06); the stick's footprint is a 1 cm capsule round it.
    along = np.clip(init[:, 1], -0.06, 0.06)
    on_stroke = np.hypot(init[:, 0], init[:, 1] - along) <= levels.WRITE_STICK_HALF
    # Write-v0 rasterises sphere tops (radius 2 px of 0.21 m / 64) and calls < 40 mm written.
    top = goal[on_stroke, 2].max() + 2 * 0.21 / 64
    assert top < 0.040
    np.testing.assert_array_equal(goal[~on_stroke], init[~on_stroke])


@needs_h5py
def test_levels_reject_mis_shaped_particles(tmp_path):
    with pytest.raises(ValueError, match=r"goal_x: expected shape \(19404, 3\)"):
        levels.save_write_level(tmp_path / "bad.h5", np.zeros((100, 3)))
    init = levels.pinch_initial_particles()
    with pytest.raises(ValueError, match=r"goal_x: expected shape \(1331, 3\)"):
        levels.save_pinch_level(tmp_path / "bad.h5", init, init[:-1])
    with pytest.raises(ValueError, match="init_x: non-finite"):
        levels.save_pinch_level(tmp_path / "bad.h5", np.full((4, 3), np.nan), np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"pinches\[0\]: d_g must be > 0.01 m"):
        levels.pinch_goal_particles(init, [(0, 0, 0, 0, 0.0)])
    assert not list(tmp_path.glob("*.h5"))


# -- import guard -------------------------------------------------------------------------------------
def test_backend_module_imports_and_names_missing_maniskill2():
    if importlib.util.find_spec("mani_skill2") is not None:
        pytest.skip("mani-skill2 is importable here")
    missing = {r.name: r.detail for r in ms2.missing_requirements(check_device=False)}
    assert missing["mani-skill2"].startswith("mani-skill2 not importable: No module named 'mani_skill2'")
    with pytest.raises(ImportError, match="mani-skill2 not importable: No module named 'mani_skill2'"):
        ms2.ManiSkill2Env("Pinch", level_dir=".")


def test_backend_rejects_unknown_task_before_probing():
    with pytest.raises(ValueError, match="task: expected one of"):
        ms2.ManiSkill2Env("Poke", level_dir=".")


def _fake_cuda(tmp_path, release: str):
    home = tmp_path / f"cuda-{release}"
    (home / "bin").mkdir(parents=True)
    (home / "lib64").mkdir()
    (home / "lib64" / "libcudart.so").write_bytes(b"")
    nvcc = home / "bin" / "nvcc"
    nvcc.write_text(f"#!/bin/sh\necho 'Cuda compilation tools, release {release}, V{release}.1'\n")
    nvcc.chmod(nvcc.stat().st_mode | stat.S_IEXEC)
    return home


def test_guard_rejects_nvcc_13_and_accepts_nvcc_12(tmp_path, monkeypatch):
    monkeypatch.setattr(ms2, "_warp_library", lambda: None)  # warp.so not built yet: nvcc is needed
    monkeypatch.delenv("CUDA_PATH", raising=False)
    monkeypatch.setenv("CUDA_HOME", str(_fake_cuda(tmp_path, "13.0")))
    req = ms2._probe_nvcc()
    assert not req.ok and "nvcc 13.0" in req.detail and "too new" in req.detail
    monkeypatch.setenv("CUDA_HOME", str(_fake_cuda(tmp_path, "12.4")))
    assert ms2._probe_nvcc().ok


def test_guard_skips_nvcc_once_warp_is_built(tmp_path, monkeypatch):
    lib = tmp_path / "warp.so"
    lib.write_bytes(b"")
    monkeypatch.setattr(ms2, "_warp_library", lambda: lib)
    monkeypatch.setenv("CUDA_HOME", str(_fake_cuda(tmp_path, "13.0")))
    assert ms2._probe_nvcc().ok


# -- against mani-skill2's own code (its venv; no GPU needed) ------------------------------------------
def _maniskill2_import_error():
    try:
        import mani_skill2.envs.mpm.pinch_env  # noqa: F401
    except Exception as err:  # noqa: BLE001 - the reason becomes the skip message
        return f"mani-skill2 not importable: {err}"
    return None


_MS2_ERROR = _maniskill2_import_error()


@pytest.mark.skipif(_MS2_ERROR is not None, reason=str(_MS2_ERROR))
def test_write_slab_matches_maniskill2s_height_map_builder():
    from warp_maniskill.mpm.mpm_model import MPMModelBuilder

    builder = MPMModelBuilder()
    # write_env.py's call, without the jitter.
    builder.add_mpm_from_height_map(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), dx=0.005,
                                    height_map=np.ones((42, 42), dtype=np.float32) * 0.05, density=3.0e3,
                                    mu_lambda_ys=(1.0, 1.0, 1.0), friction_cohesion=(0.0, 0.0, 0.0), type=0)
    np.testing.assert_array_equal(np.asarray(builder.mpm_particle_q, np.float32), levels.write_initial_particles())


@pytest.mark.skipif(_MS2_ERROR is not None, reason=str(_MS2_ERROR))
def test_pinch_v0_reads_our_level_and_back_projects_its_goal_views_onto_the_goal(pinch_level):
    from types import SimpleNamespace

    import h5py
    from mani_skill2.envs.mpm.pinch_env import PinchEnv
    from mani_skill2.envs.mpm.utils import load_h5_as_dict
    from scipy.spatial import cKDTree

    with h5py.File(pinch_level, "r") as f:
        info = load_h5_as_dict(f)
    # PinchEnv._initialize_mpm's reshapes, then its own goal_points (needs no simulator).
    env = SimpleNamespace(info=info, goal_depths=info["goal_depths"].reshape((4, 128, 128)),
                          goal_rgbs=info["goal_rgbs"].reshape((4, 128, 128, 3)))
    points = PinchEnv.get_goal_points(env)
    points = points[points[:, 3] > 0, :3]
    assert len(points) > 4 * 200
    dist = cKDTree(info["end_state"]["mpm"]["x"]).query(points)[0]
    assert float(dist.max()) < levels.PARTICLE_RADIUS * 1.1


# -- CPU path: version pin and guard (no mani-skill2 needed) -------------------------------------------
def test_cpu_path_refuses_another_maniskill2_version(monkeypatch):
    from deformnet_envs.backends import maniskill2_cpu

    monkeypatch.setattr(maniskill2_cpu, "_APPLIED", False)
    monkeypatch.setattr(maniskill2_cpu.importlib.metadata, "version", lambda dist: "0.5.2")
    with pytest.raises(maniskill2_cpu.UnsupportedVersion, match=r"mani-skill2==0\.5\.3 only, found 0\.5\.2"):
        maniskill2_cpu.apply_cpu_patches()


def test_cpu_path_names_the_missing_vulkan_layer_and_its_setup(tmp_path, monkeypatch):
    from deformnet_envs.backends import maniskill2_cpu

    monkeypatch.setattr(maniskill2_cpu, "layer_dir", lambda: tmp_path)
    with pytest.raises(FileNotFoundError, match=r"VK_LAYER_DEFORMNET_hide_semaphore_fd is not built .*"
                                                r"bash scripts/maniskill2_venv\.sh"):
        maniskill2_cpu.enable_vulkan_layer()


def test_backend_rejects_unknown_device_before_probing():
    with pytest.raises(ValueError, match="device: expected one of"):
        ms2.ManiSkill2Env("Pinch", level_dir=".", device="gpu")
    with pytest.raises(ValueError, match="device: expected one of"):
        ms2.missing_requirements(device="gpu")


def test_vulkan_layer_source_builds_and_its_manifest_names_it(tmp_path):
    import json
    import shutil

    src = Path(__file__).resolve().parents[1] / "scripts" / "vk_hide_semaphore_fd"
    manifest = json.loads((src / "VkLayer_DEFORMNET_hide_semaphore_fd.json").read_text())["layer"]
    assert manifest["name"] == "VK_LAYER_DEFORMNET_hide_semaphore_fd"
    assert manifest["library_path"] == "./libVkLayer_DEFORMNET_hide_semaphore_fd.so"
    # The loader checks vkCreateDevice's extensions against the layer's before the layer can drop them.
    assert [e["name"] for e in manifest["device_extensions"]] == ["VK_KHR_external_semaphore_fd"]
    if shutil.which("gcc") is None or not Path("/usr/include/vulkan/vk_layer.h").is_file():
        pytest.skip("gcc or the Vulkan headers (libvulkan-dev) are missing: bash scripts/maniskill2_venv.sh installs them")
    out = tmp_path / "layer.so"
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-Wall", "-Werror", "-o", str(out),
                    str(src / "vk_hide_semaphore_fd.c")], check=True, capture_output=True)
    nm = subprocess.run(["nm", "-D", "--defined-only", str(out)], capture_output=True, text=True, check=True).stdout
    for symbol in ("vkGetInstanceProcAddr", "vkGetDeviceProcAddr", "vkNegotiateLoaderLayerInterfaceVersion"):
        assert symbol in nm


# -- the simulator, stepped for real (in .venv-maniskill2) --------------------------------------------
_ROOT = Path(__file__).resolve().parents[1]
_MS2_PYTHON = _ROOT / ".venv-maniskill2" / "bin" / "python"


def _run_in_maniskill2_venv(test_file: str, timeout: int) -> None:
    """Run ``tests/<test_file>`` (marker maniskill2) with the interpreter that imports mani-skill2 and assert
    that its tests passed: mani-skill2 is not importable in the main venv (numpy < 1.24)."""
    python = sys.executable if importlib.util.find_spec("mani_skill2") is not None else str(_MS2_PYTHON)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST_", "VIRTUAL_ENV"))}
    run = subprocess.run([python, "-W", "ignore", "-m", "pytest", "-q", "-m", "maniskill2", "-p", "no:cacheprovider",
                          str(_ROOT / "tests" / test_file)],
                         cwd=_ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    tail = (run.stdout + run.stderr)[-3000:]
    assert run.returncode == 0, tail
    assert " passed" in run.stdout and "skipped" not in run.stdout.splitlines()[-1], tail


_NEEDS_MS2_VENV = pytest.mark.skipif(not _MS2_PYTHON.is_file() and importlib.util.find_spec("mani_skill2") is None,
                                     reason="no .venv-maniskill2: create it with bash scripts/maniskill2_venv.sh")


@pytest.mark.maniskill2
@_NEEDS_MS2_VENV
def test_real_stepping_in_the_maniskill2_venv():
    _run_in_maniskill2_venv("test_maniskill2_real.py", timeout=900)


@pytest.mark.maniskill2
@_NEEDS_MS2_VENV
def test_recipe_on_maniskill2_in_its_venv():
    # env.backend=maniskill2 end to end (tests/test_maniskill2_recipe.py), in the ManiSkill2 venv.
    _run_in_maniskill2_venv("test_maniskill2_recipe.py", timeout=1200)


_OK_CUDA, _WHY_CUDA = ms2.maniskill2_available(check_device=bool(importlib.util.find_spec("sapien")), device="cuda")


@pytest.mark.skipif(not _OK_CUDA, reason=_WHY_CUDA)
@pytest.mark.parametrize("task,make", [("Pinch", levels.generate_pinch_levels), ("Write", levels.generate_write_levels)])
def test_maniskill2_env_observes_our_contract_on_cuda(task, make, tmp_path):
    make(tmp_path)
    cams = ms2._default_cameras(task, 2, 64)
    env = ms2.ManiSkill2Env(task, tmp_path, cameras=cams, device="cuda")
    obs, info = env.reset(seed=0)
    P = obs["particles"].shape[0]
    assert obs["rgb"].shape == (2, 64, 64, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (2, 64, 64, 1) and obs["goal_particles"].shape == (P, 3)
    expected = np.stack([look_at(c.eye, c.target).numpy() for c in cams])
    np.testing.assert_allclose(obs["extrinsics"], expected, atol=1e-4)
    obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
    assert np.isfinite(reward) and np.isfinite(obs["particles"]).all()
    env.close()

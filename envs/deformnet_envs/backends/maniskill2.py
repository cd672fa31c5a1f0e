"""ManiSkill2 (mani-skill2 0.5.3) backend: its soft-body ``Pinch-v0`` and ``Write-v0`` under our key contract.

ManiSkill2's soft-body tasks are the seed paper's engine: a Panda arm (under one of ManiSkill2's
controllers) deforms an MPM body simulated by ManiSkill2's warp fork, rendered by SAPIEN 2.2.2.
:class:`ManiSkill2Env` runs them unchanged and re-expresses what they observe in this project's
observation dict: ``rgb (V, H, W, 3) uint8``, ``depth (V, H, W, 1)`` metres (OpenCV camera z, 0 where no
surface), ``intrinsics (V, 3, 3)`` (integer pixel centres), ``extrinsics (V, 4, 4)`` camera-to-world with
OpenCV axes, ``particles (P, 3)``, and the goal twins ``goal_rgb``, ``goal_depth``, ``goal_particles``
rendered through the same cameras. The views are our :class:`~deformnet_envs.backends.base.CameraSpec`
ring, registered as ManiSkill2 cameras; levels come from :mod:`deformnet_envs.maniskill2_levels`, so
nothing is downloaded.

This is an env adapter, not a :class:`~deformnet_envs.backends.base.SimBackend`: ManiSkill2's tools are a
Panda's links under a controller (the action is ManiSkill2's, e.g. ``pd_ee_delta_pose``), not the
kinematic boxes that interface teleports.

Two paths, picked by ``device`` (no fallback from one to the other):

* ``device="cpu"`` (the default; measured on a 2-core Debian 12 machine without a GPU): the run-time
  patches of :mod:`deformnet_envs.backends.maniskill2_cpu` (each listed there with its reason) run the MPM
  kernels on the CPU through warp's host (g++) path, and SAPIEN renders on Mesa's lavapipe through the
  Vulkan layer ``VK_LAYER_DEFORMNET_hide_semaphore_fd`` (``scripts/vk_hide_semaphore_fd``). It needs
  ``mani_skill2 == 0.5.3`` and ``sapien == 2.2.2`` in their own venv, the Vulkan loader, lavapipe (Mesa
  25.0.7 from Debian ``bookworm-backports`` was used; Debian 12's own Mesa 22.3 was reported insufficient and
  not re-tested), the layer built in the
  venv, and g++: ``bash scripts/maniskill2_venv.sh`` installs all of it.
* ``device="cuda"``: mani-skill2 unchanged, as its authors run it (never run here). It needs an NVIDIA
  GPU with a CUDA driver, a Vulkan device SAPIEN accepts, and, on first use only, while
  ``warp_maniskill/warp/bin/warp.so`` is not built yet, CUDA <= 12's ``nvcc`` found the way warp does
  (``$CUDA_HOME`` / ``$CUDA_PATH``, else ``nvcc`` on ``PATH`` with ``../lib64/libcudart.so``); its build
  passes ``-gencode=arch=compute_52`` and ``compute_70``, which CUDA 13.0's nvcc rejects.
  One process holds one path: the CPU patches are process-wide, so a ``"cuda"`` env after a ``"cpu"``
  one is refused.

:func:`missing_requirements` probes each requirement of a path for real; nothing is guessed.

Camera conventions (all 4x4 homogeneous, world z up). A SAPIEN camera *pose* ``P`` (what
``CameraConfig(p, q)`` sets; ``q`` is ``(w, x, y, z)``) has x forward, y left, z up. With columns giving
the camera axes in the pose frame (matrices written row by row)::

    P_gl = P @ M_gl,  M_gl = [[0, 0, -1], [-1, 0, 0], [0, 1, 0]]   # OpenGL: x = -y_P, y = z_P, z = -x_P
    P_cv = P @ M_cv,  M_cv = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]   # OpenCV: x = -y_P, y = -z_P, z = x_P

so ``P_cv = P_gl @ diag(1, -1, -1)``: ``get_model_matrix()`` (``cam2world_gl``) becomes our extrinsics by
negating its y and z columns, and ``get_extrinsic_matrix()`` is ``inv(P_cv)``. SAPIEN's
``get_intrinsic_matrix()`` puts the principal point at ``(W / 2, H / 2)`` in a pixel-*edge* frame (pixel
``(i, j)`` covers ``[i, i + 1)``; ManiSkill2 itself back-projects at ``arange(0.5, W + 0.5)``); ours has
integer pixel centres, so ``c_ours = c_sapien - 0.5``. The ``Position`` texture holds OpenGL camera-frame
points (``z < 0`` in front) and, in its 4th channel, the depth-buffer value, 1 where nothing was drawn:
``depth = -Position[..., 2]`` where ``Position[..., 3] < 1``, else 0.
"""
from __future__ import annotations

import ctypes
import importlib.metadata
import importlib.util
import math
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from deformnet_envs.backends.base import CameraSpec

__all__ = [
    "ManiSkill2Env",
    "Requirement",
    "camera_spec_to_sapien",
    "color_to_uint8",
    "maniskill2_available",
    "missing_requirements",
    "opencv_to_sapien_pose",
    "opengl_model_to_opencv",
    "position_to_depth",
    "require_maniskill2",
    "sapien_intrinsics",
    "sapien_intrinsics_to_opencv",
    "sapien_pose_to_opencv",
    "split_levels",
]

MANISKILL2_VERSION = "0.5.3"
SAPIEN_VERSION = "2.2.2"
DEVICES = ("cpu", "cuda")
SETUP = "bash scripts/maniskill2_venv.sh"
MAX_NVCC_MAJOR = 12
TASKS = ("Pinch", "Write")
GOAL_SPLITS = ("train", "test", "all")
# Our reward modes: ManiSkill2's own ("dense", "normalized_dense", "sparse") or "cost": -(the task's cost),
# the Genesis envs' reward (Chamfer distance to the goal in metres for Pinch, 1 - SIoU for Write).
REWARD_MODES = ("dense", "normalized_dense", "sparse", "cost")
# Metrics put in ``info`` as the Genesis envs do (deformnet_envs.env.DeformableEnv).
_EMD_POINTS = 1024
_SIOU_RESOLUTION = 32
_SIOU_PAD = 0.01  # metres around every level's start and goal particles
# mani-skill2's registrations (pinch_env.py, write_env.py); the env is built directly, not by gym.make.
_MAX_EPISODE_STEPS = {"Pinch": 300, "Write": 200}

# Columns: the OpenCV / OpenGL camera axes written in SAPIEN's camera-pose frame (x fwd, y left, z up).
_M_CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_M_GL = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


# -- camera maths (numpy only: runs without the simulator) ----------------------------------------------
def _as_matrix(x, name: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name}: expected a numeric array, got {type(x).__name__}") from err
    if a.shape[-len(shape):] != shape:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, shape))}), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: {int((~np.isfinite(a)).sum())} non-finite value(s) in shape {a.shape}")
    return a


def _quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    norm = np.linalg.norm(q, axis=-1)
    if (norm < 1e-9).any():
        raise ValueError(f"q: expected a non-zero quaternion (w, x, y, z), got {q.tolist()}")
    return Rotation.from_quat(np.roll(q, -1, axis=-1)).as_matrix()


def sapien_pose_to_opencv(p, q) -> np.ndarray:
    """SAPIEN camera pose -> OpenCV camera-to-world extrinsics.

    Args:
        p: ``(..., 3)`` camera position, metres.
        q: ``(..., 4)`` orientation quaternion ``(w, x, y, z)`` of the SAPIEN camera frame (x forward,
            y left, z up); it need not be unit.

    Returns:
        ``(..., 4, 4)`` float64 ``P @ M_cv`` (see the module docstring).
    """
    p = _as_matrix(p, "p", (3,))
    q = _as_matrix(q, "q", (4,))
    T = np.zeros(np.broadcast_shapes(p.shape[:-1], q.shape[:-1]) + (4, 4))
    T[..., :3, :3] = _quat_wxyz_to_matrix(q) @ _M_CV
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def opencv_to_sapien_pose(extrinsics) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV camera-to-world ``(..., 4, 4)`` -> SAPIEN camera pose ``(p (..., 3), q (..., 4) wxyz)``.

    The inverse of :func:`sapien_pose_to_opencv` (``q`` with ``w >= 0``). The rotation must be proper.
    """
    from scipy.spatial.transform import Rotation

    T = _as_matrix(extrinsics, "extrinsics", (4, 4))
    R = T[..., :3, :3]
    if not np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-5) or not np.allclose(
        np.linalg.det(R), 1.0, atol=1e-5
    ):
        raise ValueError("extrinsics: the 3x3 block is not a rotation (orthonormal, det +1)")
    # P = P_cv @ M_cv^T, M_cv orthonormal.
    xyzw = Rotation.from_matrix(R @ _M_CV.T).as_quat()
    q = np.roll(xyzw, 1, axis=-1)
    q = np.where(q[..., :1] < 0, -q, q)
    return T[..., :3, 3].copy(), q


def opengl_model_to_opencv(model) -> np.ndarray:
    """SAPIEN ``get_model_matrix()`` (camera-to-world, OpenGL axes) -> OpenCV camera-to-world.

    Args:
        model: ``(..., 4, 4)``.

    Returns:
        ``(..., 4, 4)`` float64 with the y and z columns negated (``P_gl @ diag(1, -1, -1, 1)``).
    """
    out = _as_matrix(model, "model", (4, 4)).copy()
    out[..., :3, 1:3] *= -1.0
    return out


def sapien_intrinsics(fov_y: float, width: int, height: int) -> np.ndarray:
    """The ``(3, 3)`` matrix SAPIEN's ``get_intrinsic_matrix()`` reports for ``add_camera(fovy=fov_y)``.

    ``fov_y`` in radians, square pixels, principal point ``(W / 2, H / 2)`` in the pixel-edge frame.
    """
    if not 0.0 < float(fov_y) < math.pi:
        raise ValueError(f"fov_y: expected radians in (0, pi), got {fov_y}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"width, height: expected >= 1 pixel, got {width} x {height}")
    f = 0.5 * int(height) / math.tan(0.5 * float(fov_y))
    return np.array([[f, 0.0, int(width) / 2], [0.0, f, int(height) / 2], [0.0, 0.0, 1.0]])


def sapien_intrinsics_to_opencv(intrinsics) -> np.ndarray:
    """Pixel-edge principal point (SAPIEN, ManiSkill2 levels) -> integer-pixel-centre (ours): ``c - 0.5``.

    Args:
        intrinsics: ``(..., 3, 3)``.
    """
    K = _as_matrix(intrinsics, "intrinsics", (3, 3)).copy()
    K[..., 0, 2] -= 0.5
    K[..., 1, 2] -= 0.5
    return K


def position_to_depth(position) -> np.ndarray:
    """SAPIEN ``Position`` texture ``(..., H, W, 4)`` -> depth ``(..., H, W, 1)`` float32 metres.

    Depth is the OpenCV camera z, ``-Position[..., 2]``, and 0 where the depth buffer is 1 (no surface).
    """
    pos = np.asarray(position)
    if pos.ndim < 3 or pos.shape[-1] != 4:
        raise ValueError(f"position: expected shape (..., H, W, 4), got {pos.shape}")
    if not np.issubdtype(pos.dtype, np.floating):
        raise TypeError(f"position: expected a float texture, got dtype {pos.dtype}")
    hit = pos[..., 3] < 1.0
    depth = np.where(hit, -pos[..., 2], 0.0).astype(np.float32)[..., None]
    if not np.isfinite(depth).all():
        raise ValueError("position: non-finite camera-frame z on drawn pixels")
    return depth


def color_to_uint8(color) -> np.ndarray:
    """SAPIEN ``Color`` texture ``(..., H, W, 4)`` float in ``[0, 1]`` -> ``(..., H, W, 3)`` uint8."""
    c = np.asarray(color)
    if c.ndim < 3 or c.shape[-1] not in (3, 4):
        raise ValueError(f"color: expected shape (..., H, W, 3 or 4), got {c.shape}")
    return np.clip(np.rint(c[..., :3] * 255.0), 0, 255).astype(np.uint8)


def camera_spec_to_sapien(spec: CameraSpec) -> dict[str, Any]:
    """ManiSkill2 ``CameraConfig`` arguments (``p``, ``q``, ``width``, ``height``, ``fov``) for a spec.

    The OpenCV look-at frame is the one ``deformnet_rl.cameras.look_at`` builds (image up = world z).
    """
    from deformnet_rl.cameras import look_at

    T = look_at(np.asarray(spec.eye, dtype=np.float64), np.asarray(spec.target, dtype=np.float64)).numpy()
    p, q = opencv_to_sapien_pose(T)
    return {"p": p.tolist(), "q": q.tolist(), "width": int(spec.width), "height": int(spec.height),
            "fov": math.radians(float(spec.fov_y))}


# -- what is installed (real probes) --------------------------------------------------------------------
@dataclass(frozen=True)
class Requirement:
    """One probed requirement: ``ok`` and, when not, ``detail`` says what was found and what to do."""

    name: str
    ok: bool
    detail: str = ""


def _probe_package(module: str, dist: str, version: str) -> Requirement:
    if importlib.util.find_spec(module) is None:
        return Requirement(dist, False, f"{dist} not importable: No module named {module!r} "
                                        f"(create its venv: bash scripts/maniskill2_venv.sh)")
    try:
        found = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return Requirement(dist, False, f"{module} importable but the {dist} distribution is not installed")
    if found != version:
        return Requirement(dist, False, f"{dist}=={version} needed, found {found}")
    return Requirement(dist, True)


def _probe_vulkan_loader() -> Requirement:
    try:
        ctypes.CDLL("libvulkan.so.1")
    except OSError as err:
        return Requirement("vulkan", False, f"no Vulkan loader: {err} (Debian: apt-get install libvulkan1; "
                                            f"{SETUP} installs it with lavapipe)")
    return Requirement("vulkan", True)


def _probe_vulkan_device(device: str = "cpu") -> Requirement:
    # In a child process: a broken Vulkan ICD can abort the process that creates the renderer.
    env = dict(os.environ)
    if device == "cpu":
        from deformnet_envs.backends import maniskill2_cpu

        d = maniskill2_cpu.layer_dir()
        if not (d / "libVkLayer_DEFORMNET_hide_semaphore_fd.so").is_file():
            return Requirement("vulkan-layer", False, f"the Vulkan layer {maniskill2_cpu.LAYER_NAME} is not built in "
                                                      f"{d} (SAPIEN cannot start on lavapipe without it): run {SETUP}")
        env["VK_LAYER_PATH"] = os.pathsep.join([str(d), env.get("VK_LAYER_PATH", "")]).rstrip(os.pathsep)
        env["VK_INSTANCE_LAYERS"] = os.pathsep.join(
            [env.get("VK_INSTANCE_LAYERS", ""), maniskill2_cpu.LAYER_NAME]).lstrip(os.pathsep)
    code = "import sapien.core as s; s.SapienRenderer(offscreen_only=True)"
    try:
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    except subprocess.TimeoutExpired:
        return Requirement("vulkan-device", False, "SAPIEN's renderer did not start within 120 s")
    if run.returncode != 0:
        last = (run.stderr.strip().splitlines() or [f"exit code {run.returncode}"])[-1]
        hint = (f" (the CPU path needs Mesa >= 25's lavapipe: {SETUP} installs it from bookworm-backports)"
                if device == "cpu" else "")
        return Requirement("vulkan-device", False,
                           f"no Vulkan device SAPIEN {SAPIEN_VERSION} accepts: {last}{hint}")
    return Requirement("vulkan-device", True)


def _probe_host_compiler() -> Requirement:
    if shutil.which("g++") is None:
        return Requirement("g++", False, "no g++: warp_maniskill compiles its CPU kernels (and the CPU warp.so) "
                                         "with it (apt-get install g++)")
    return Requirement("g++", True)


def _probe_cuda_gpu() -> Requirement:
    try:
        cuda = ctypes.CDLL("libcuda.so.1")
    except OSError as err:
        return Requirement("cuda", False, f"no CUDA GPU: the NVIDIA driver library is missing ({err})")
    rc = cuda.cuInit(0)
    if rc != 0:
        return Requirement("cuda", False, f"no CUDA GPU: cuInit failed with CUresult {rc}")
    count = ctypes.c_int(0)
    rc = cuda.cuDeviceGetCount(ctypes.byref(count))
    if rc != 0 or count.value < 1:
        return Requirement("cuda", False, f"no CUDA GPU: cuDeviceGetCount -> {count.value} (CUresult {rc})")
    return Requirement("cuda", True, f"{count.value} CUDA device(s)")


def _warp_library() -> Path | None:
    spec = importlib.util.find_spec("warp_maniskill")
    if spec is None or spec.origin is None:
        return None
    return Path(spec.origin).parent / "warp" / "bin" / "warp.so"


def _find_cuda_like_warp() -> tuple[Path | None, str]:
    """The CUDA toolkit warp_maniskill's ``find_cuda`` would pick, and why not when it picks none."""
    for var in ("CUDA_HOME", "CUDA_PATH"):
        home = os.environ.get(var)
        if home and (Path(home) / "bin" / "nvcc").is_file():
            return Path(home), ""
    nvcc = shutil.which("nvcc")
    if nvcc is None:
        return None, "no nvcc: set CUDA_HOME to a CUDA <= 12 toolkit"
    home = Path(nvcc).parent.parent
    if (home / "lib64" / "libcudart.so").is_file() or (home / "lib" / "libcudart.so").is_file():
        return home, ""
    return None, (f"nvcc at {nvcc} has no ../lib64/libcudart.so, so warp's find_cuda rejects it: "
                  f"set CUDA_HOME to a CUDA <= 12 toolkit")


def nvcc_release(nvcc: str | os.PathLike) -> tuple[int, int]:
    """``(major, minor)`` from ``nvcc --version`` ("Cuda compilation tools, release 12.4, ...")."""
    out = subprocess.run([str(nvcc), "--version"], capture_output=True, text=True, timeout=60).stdout
    match = re.search(r"release (\d+)\.(\d+)", out)
    if match is None:
        raise RuntimeError(f"nvcc --version: no 'release X.Y' in {out!r}")
    return int(match.group(1)), int(match.group(2))


def _probe_nvcc() -> Requirement:
    lib = _warp_library()
    if lib is not None and lib.is_file():
        return Requirement("nvcc", True, f"warp already built at {lib}")
    home, why = _find_cuda_like_warp()
    if home is None:
        return Requirement("nvcc", False, f"warp_maniskill must build warp.so on first use: {why}")
    major, minor = nvcc_release(home / "bin" / "nvcc")
    if major > MAX_NVCC_MAJOR:
        return Requirement("nvcc", False, (
            f"nvcc {major}.{minor} at {home / 'bin' / 'nvcc'} is too new: warp_maniskill's build passes "
            f"-gencode=arch=compute_52 and compute_70, which nvcc 13 rejects ('Unsupported gpu architecture'); "
            f"set CUDA_HOME to a CUDA <= {MAX_NVCC_MAJOR} toolkit"))
    return Requirement("nvcc", True, f"nvcc {major}.{minor} at {home}")


def missing_requirements(check_device: bool = True, device: str = "cpu") -> list[Requirement]:
    """Probe every requirement of the ``device`` path and return the unmet ones (empty when it can run).

    Args:
        check_device: also start SAPIEN's renderer (a child process, about a second) and, for ``"cuda"``,
            probe the CUDA toolchain; the renderer only when the packages and the Vulkan loader are present.
        device: ``"cpu"`` (warp on the host, lavapipe) or ``"cuda"`` (mani-skill2 unchanged).
    """
    if device not in DEVICES:
        raise ValueError(f"device: expected one of {DEVICES}, got {device!r}")
    found = [
        _probe_package("mani_skill2", "mani-skill2", MANISKILL2_VERSION),
        _probe_package("sapien", "sapien", SAPIEN_VERSION),
        _probe_vulkan_loader(),
    ]
    found.append(_probe_host_compiler() if device == "cpu" else _probe_cuda_gpu())
    if check_device:
        if found[1].ok and found[2].ok:
            found.append(_probe_vulkan_device(device))
        if device == "cuda":
            found.append(_probe_nvcc())
    return [r for r in found if not r.ok]


def maniskill2_available(check_device: bool = True, device: str = "cpu") -> tuple[bool, str]:
    """``(True, "")`` when the ``device`` path can run here, else ``(False, reason)`` naming every missing part."""
    missing = missing_requirements(check_device, device)
    return (not missing), "; ".join(r.detail for r in missing)


def require_maniskill2(check_device: bool = True, device: str = "cpu") -> None:
    """Raise ``ImportError`` naming every missing requirement of the ManiSkill2 backend's ``device`` path."""
    ok, reason = maniskill2_available(check_device, device)
    if not ok:
        raise ImportError(f"the ManiSkill2 backend ({device}) cannot run here: {reason}")


# -- the env adapter ------------------------------------------------------------------------------------
def _default_cameras(task: str, num_views: int, resolution: int) -> tuple[CameraSpec, ...]:
    from deformnet_envs.rig import camera_ring

    # Both ManiSkill2 tasks centre their body on the world origin; Write's slab is 21 cm wide.
    target, radius = ((0.0, 0.0, 0.03), 0.45) if task == "Pinch" else ((0.0, 0.0, 0.025), 0.6)
    return camera_ring(num_views, resolution, target=target, radius=radius, elevation_deg=50.0)


def _adapted_class(task: str, cameras: Sequence[CameraSpec]):
    """ManiSkill2's task class with our cameras (``_register_cameras``) and a level-state check."""
    from mani_skill2.envs.mpm.pinch_env import PinchEnv
    from mani_skill2.envs.mpm.write_env import WriteEnv
    from mani_skill2.sensors.camera import CameraConfig

    base = PinchEnv if task == "Pinch" else WriteEnv
    configs = [(f"view_{i}", camera_spec_to_sapien(c)) for i, c in enumerate(cameras)]

    class Adapted(base):
        def _register_cameras(self):
            # near 1 mm, far 10 m: ManiSkill2's own soft-body cameras.
            return [CameraConfig(uid, c["p"], c["q"], c["width"], c["height"], c["fov"], 0.001, 10.0)
                    for uid, c in configs]

        def set_sim_state(self, state):
            expected = len(self.get_sim_state()["sapien"])
            got = len(np.asarray(state["sapien"]).reshape(-1))
            if got != expected:
                raise ValueError(f"level init_state/sapien: expected {expected} values for this scene's actors "
                                 f"and articulations, got {got}")
            super().set_sim_state(state)

    Adapted.__name__ = f"Adapted{base.__name__}"
    return Adapted


def _level_particle_count(path: Path, task: str) -> int:
    return int(_level_goal_particles(path, task).shape[0])


def _level_goal_particles(path: Path, task: str) -> np.ndarray:
    import h5py

    with h5py.File(path, "r") as f:
        return np.asarray(f["end_state/mpm/x"] if task == "Pinch" else f["goal"], dtype=np.float32).reshape(-1, 3)


def _level_initial_particles(path: Path) -> np.ndarray | None:
    import h5py

    with h5py.File(path, "r") as f:
        return np.asarray(f["init_state/mpm/x"], dtype=np.float32).reshape(-1, 3) if "init_state/mpm/x" in f else None


def split_levels(levels: Sequence[str], split: str) -> tuple[str, ...]:
    """The goal split of a level folder: ``"test"`` is every fourth level from the second (names sorted),
    ``"train"`` the rest, ``"all"`` every level (the Genesis tasks' ``split_goal_names`` contract)."""
    if split not in GOAL_SPLITS:
        raise ValueError(f"goal_split: expected one of {GOAL_SPLITS}, got {split!r}")
    names = sorted(levels)
    test = names[1::4]
    if split == "all":
        return tuple(names)
    return tuple(test) if split == "test" else tuple(n for n in names if n not in test)


class ManiSkill2Env(gym.Env):
    """mani-skill2 0.5.3 ``Pinch-v0`` / ``Write-v0`` as a gymnasium env with this project's observations.

    Args:
        task: ``"Pinch"`` or ``"Write"``.
        level_dir: folder of level files (``*.h5``, :mod:`deformnet_envs.maniskill2_levels`'s format),
            all with the same particle count.
        cameras: our camera specs; default: a ring of ``num_views`` views of ``resolution`` pixels.
        num_views: views of the default ring.
        resolution: square side of the default ring's images, pixels.
        control_mode: a ManiSkill2 Panda controller (``"pd_ee_delta_pose"`` by default).
        reward_mode: ManiSkill2's reward (``"dense"`` by default), or ``"cost"``: minus the task's cost as
            the Genesis envs reward (Pinch: Chamfer distance to the goal, metres; Write: ``1 - soft_iou``).
        max_episode_steps: truncation (default: ManiSkill2's registration, 300 for Pinch, 200 for Write).
        max_steps: the Genesis envs' name for ``max_episode_steps`` (give one of the two).
        goal_split: ``"all"`` (default), ``"train"`` or ``"test"``: the levels episodes are drawn from
            (:func:`split_levels`).
        check_device: probe the renderer (and, for ``"cuda"``, the CUDA toolchain) before building.
        device: ``"cpu"`` (mani-skill2 patched at run time, :mod:`~deformnet_envs.backends.maniskill2_cpu`)
            or ``"cuda"`` (mani-skill2 unchanged).

    Raises:
        ImportError: naming every missing requirement (see :func:`missing_requirements`).

    Observations (``reset`` / ``step``): ``rgb (V, H, W, 3) uint8``, ``depth (V, H, W, 1) float32``,
    ``intrinsics (V, 3, 3)``, ``extrinsics (V, 4, 4)``, ``particles (P, 3)``, ``goal_rgb``,
    ``goal_depth``, ``goal_particles (P, 3)``. The goal views show the goal particles with the robot where
    it starts. ``info`` holds ManiSkill2's evaluation (``success``, and ``progress`` or ``iou``),
    ``level`` (also as ``goal``), the Genesis envs' metrics against the goal particles
    (``chamfer_distance``, ``earth_movers_distance`` on a fixed subsample of 1,024 particles, ``soft_iou``
    on a 32^3 grid over every level's particles padded by 1 cm, ``d2cd``, ``cost``), ``unstable``
    (ManiSkill2's ``crashed``) and, after a step, ``crashed``.

    Seeding: ``reset(seed=s)`` draws the level from the split with ``s`` and passes ``s`` to ManiSkill2 as
    its episode seed, so the same seed gives the same level (start and goal) and the same robot start;
    an unseeded reset draws both from the stream the last seed started.

    Examples:
        >>> from deformnet_envs.backends.maniskill2 import ManiSkill2Env  # doctest: +SKIP
        >>> from deformnet_envs.maniskill2_levels import generate_pinch_levels  # doctest: +SKIP
        >>> paths = generate_pinch_levels("/tmp/ms2_levels/pinch")  # doctest: +SKIP
        >>> env = ManiSkill2Env("Pinch", "/tmp/ms2_levels/pinch")  # doctest: +SKIP
        >>> obs, info = env.reset(seed=0)  # doctest: +SKIP
        >>> obs["rgb"].shape, obs["particles"].shape  # doctest: +SKIP
        ((4, 128, 128, 3), (1331, 3))
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        task: str,
        level_dir: str | os.PathLike,
        cameras: Sequence[CameraSpec] | None = None,
        num_views: int = 4,
        resolution: int = 128,
        control_mode: str = "pd_ee_delta_pose",
        reward_mode: str = "dense",
        max_episode_steps: int | None = None,
        check_device: bool = True,
        device: str = "cpu",
        max_steps: int | None = None,
        goal_split: str = "all",
    ):
        if task not in TASKS:
            raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode: expected one of {REWARD_MODES}, got {reward_mode!r}")
        if max_steps is not None and max_episode_steps is not None:
            raise ValueError("give max_steps or max_episode_steps, not both")
        max_episode_steps = max_steps if max_steps is not None else max_episode_steps
        if max_episode_steps is not None and (not isinstance(max_episode_steps, int) or max_episode_steps < 1):
            raise ValueError(f"max_steps: expected a positive integer, got {max_episode_steps!r}")
        if goal_split not in GOAL_SPLITS:
            raise ValueError(f"goal_split: expected one of {GOAL_SPLITS}, got {goal_split!r}")
        if device not in DEVICES:
            raise ValueError(f"device: expected one of {DEVICES}, got {device!r}")
        require_maniskill2(check_device, device)
        from deformnet_envs.backends import maniskill2_cpu

        if device == "cpu":
            maniskill2_cpu.apply_cpu_patches()
        elif maniskill2_cpu.cpu_patches_applied():
            raise RuntimeError("device='cuda': this process already patched mani-skill2 for the CPU "
                               "(a device='cpu' env was built); use one device per process")
        self.device = device
        level_dir = Path(level_dir).resolve()
        self._levels = sorted(p.name for p in level_dir.glob("*.h5")) if level_dir.is_dir() else []
        if not self._levels:
            raise ValueError(f"level_dir: expected a folder of *.h5 level files, got {str(level_dir)!r}")
        counts = {name: _level_particle_count(level_dir / name, task) for name in self._levels}
        if len(set(counts.values())) != 1:
            raise ValueError(f"level_dir: levels differ in particle count: {counts}")
        P = next(iter(counts.values()))
        self.goal_split = goal_split
        self._split_levels = split_levels(self._levels, goal_split)
        if not self._split_levels:
            raise ValueError(f"goal_split={goal_split!r}: no level of {str(level_dir)!r} falls in it "
                             f"(levels: {self._levels}; the test split is every fourth from the second)")
        self._goal_x = {name: _level_goal_particles(level_dir / name, task) for name in self._levels}
        pts = [*self._goal_x.values()]
        pts += [x for x in (_level_initial_particles(level_dir / n) for n in self._levels) if x is not None]
        allp = np.concatenate(pts)
        self._siou_bounds = (tuple((allp.min(0) - _SIOU_PAD).tolist()), tuple((allp.max(0) + _SIOU_PAD).tolist()))
        self._emd_index = np.sort(np.random.default_rng(0).permutation(P)[: min(P, _EMD_POINTS)])
        self._goal_self_iou: dict[str, float] = {}
        self._goal_views_cache: dict[str, dict[str, np.ndarray]] = {}
        self.reward_mode = reward_mode
        self.task = task
        self.level_dir = level_dir
        self.cameras = tuple(cameras) if cameras is not None else _default_cameras(task, num_views, resolution)
        if not self.cameras:
            raise ValueError("cameras: expected at least one camera")
        self.max_episode_steps = int(max_episode_steps or _MAX_EPISODE_STEPS[task])
        cls = _adapted_class(task, self.cameras)
        # ManiSkill2 joins level_dir onto its asset folder; an absolute path replaces it (pathlib).
        ms2_reward = "dense" if reward_mode == "cost" else reward_mode
        self._make_env = lambda: cls(obs_mode="image", control_mode=control_mode, reward_mode=ms2_reward,
                                     level_dir=str(level_dir))
        self._env = self._make_env()
        self._uids = [f"view_{i}" for i in range(len(self.cameras))]
        self.action_space = self._env.action_space
        V = len(self.cameras)
        H, W = self.cameras[0].height, self.cameras[0].width
        if any((c.height, c.width) != (H, W) for c in self.cameras):
            raise ValueError("cameras: expected one image size for every view")
        box = lambda lo, hi, shape, dtype=np.float32: spaces.Box(lo, hi, shape, dtype)  # noqa: E731
        self.observation_space = spaces.Dict({
            "rgb": box(0, 255, (V, H, W, 3), np.uint8),
            "depth": box(0.0, np.inf, (V, H, W, 1)),
            "intrinsics": box(-np.inf, np.inf, (V, 3, 3)),
            "extrinsics": box(-np.inf, np.inf, (V, 4, 4)),
            "particles": box(-np.inf, np.inf, (P, 3)),
            "goal_rgb": box(0, 255, (V, H, W, 3), np.uint8),
            "goal_depth": box(0.0, np.inf, (V, H, W, 1)),
            "goal_particles": box(-np.inf, np.inf, (P, 3)),
        })
        self._goal: dict[str, np.ndarray] | None = None
        self._level: str | None = None
        self._K = self._T = None
        self._steps = 0

    @property
    def maniskill2_env(self):
        """The ManiSkill2 env (our adapted subclass of ``PinchEnv`` / ``WriteEnv``)."""
        return self._ensure_env()

    @property
    def levels(self) -> tuple[str, ...]:
        return tuple(self._levels)

    @property
    def max_steps(self) -> int:
        return self.max_episode_steps

    # -- goals (the Genesis envs' interface the recipe uses: rungs.goal_set, rungs.true_costs) -------------
    def split_goal_names(self, split: str) -> tuple[str, ...]:
        """Level (goal) names of split ``"train"``, ``"test"`` or ``"all"`` (:func:`split_levels`)."""
        return split_levels(self._levels, split)

    @property
    def soft_iou_grid(self) -> tuple[np.ndarray, int]:
        """``(bounds (2, 3) metres, resolution)`` of the grid the ``soft_iou`` metric counts particles on."""
        return np.asarray(self._siou_bounds, dtype=np.float64), _SIOU_RESOLUTION

    def goal_cost(self, particles, name: str) -> float:
        """The task's cost (the negative ``"cost"`` reward) of ``particles (P, 3)`` against level ``name``."""
        if name not in self._goal_x:
            raise ValueError(f"goal: expected one of {self._levels}, got {name!r}")
        return float(self._metrics(np.asarray(particles, dtype=np.float32), name)["cost"])

    def goal_views(self, name: str) -> dict[str, np.ndarray]:
        """Level ``name``'s goal ``rgb``, ``depth``, ``particles`` and the cameras' ``intrinsics`` /
        ``extrinsics``. Rendering another level's goal loads that level: call it between episodes (the
        episode in progress, if any, ends: ``step`` then asks for a ``reset``)."""
        if name not in self._goal_x:
            raise ValueError(f"goal: expected one of {self._levels}, got {name!r}")
        if name not in self._goal_views_cache:
            if name != self._level:
                self._ensure_env()
                self._env.reset(seed=0, options={"level_file": name})
                raw = self._env.get_obs()
                self._goal = None
                self._level = None
                params = raw["camera_param"]
                self._K = np.stack([sapien_intrinsics_to_opencv(params[u]["intrinsic_cv"]) for u in self._uids])
                self._T = np.stack([opengl_model_to_opencv(params[u]["cam2world_gl"]) for u in self._uids])
                views = self._render_goal()
            else:
                views = self._goal
            self._goal_views_cache[name] = {k: v.copy() for k, v in views.items()}
        out = {k: v.copy() for k, v in self._goal_views_cache[name].items()}
        out["intrinsics"] = np.asarray(self._K, dtype=np.float32).copy()
        out["extrinsics"] = np.asarray(self._T, dtype=np.float32).copy()
        return out

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode on a level (``options={"level": "<file>.h5"}``, else a seeded random one)."""
        super().reset(seed=seed)
        options = dict(options or {})
        level = options.pop("level", None)
        if options:
            raise ValueError(f"options: unknown key(s) {sorted(options)}; expected only 'level'")
        if level is None:
            level = self._split_levels[int(self.np_random.integers(len(self._split_levels)))]
        elif level not in self._levels:
            raise ValueError(f"options['level']: expected one of {self._levels}, got {level!r}")
        self._ensure_env()
        # ManiSkill2's episode seed (its robot start) from ours: a seed gives one start, unseeded resets
        # continue the stream.
        episode_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        raw, info = self._env.reset(seed=episode_seed, options={"level_file": level})
        self._level = level
        self._goal = self._render_goal()
        self._goal_views_cache.setdefault(level, {k: v.copy() for k, v in self._goal.items()})
        # The goal render left the camera textures on the goal: observe the start again.
        raw = self._env.get_obs()
        self._steps = 0
        obs = self._convert(raw)
        info = dict(info)
        info.update(self._metrics(obs["particles"], level))
        if "success" not in info:  # ManiSkill2's reset reports no evaluation: evaluate the start
            # Both tasks cache their evaluation per step (PinchEnv._chamfer_dist, WriteEnv._iou), cleared in
            # step(): clear it for the start state.
            self._env._chamfer_dist = None
            self._env._iou = None
            info["success"] = bool(self._env.evaluate()["success"])
        info.update(level=level, goal=level, unstable=False)
        return obs, info

    def step(self, action):
        if self._goal is None:
            raise RuntimeError("step() called before reset()")
        a = self._check_action(action)
        raw, reward, terminated, truncated, info = self._env.step(a)
        self._steps += 1
        truncated = bool(truncated) or self._steps >= self.max_episode_steps
        obs = self._convert(raw)
        info = dict(info)
        info.update(self._metrics(obs["particles"], self._level))
        info.update(level=self._level, goal=self._level, unstable=bool(info.get("crashed", False)))
        if self.reward_mode == "cost":
            reward = -info["cost"]
        return obs, float(reward), bool(terminated), truncated, info

    def close(self) -> None:
        """Free ManiSkill2's scene. A later ``reset`` builds it again (TorchRL's ``Collector`` closes its env
        once its frames are collected, and the recipe goes on using that env)."""
        if self._env is not None:
            self._env.close()
            self._env = None
        self._goal = None
        self._level = None

    def _ensure_env(self):
        if self._env is None:
            self._env = self._make_env()
        return self._env

    # -- internals ------------------------------------------------------------------------------------
    def _metrics(self, particles: np.ndarray, level: str) -> dict[str, Any]:
        """The Genesis envs' metrics (``deformnet_envs.env.DeformableEnv._metrics``) against level's goal."""
        import torch

        from deformnet_rl.metrics import chamfer_distance, d2cd, earth_movers_distance, soft_iou

        x = torch.from_numpy(np.asarray(particles, dtype=np.float32))
        y = torch.from_numpy(self._goal_x[level])
        m = {
            "chamfer_distance": float(chamfer_distance(x, y)),
            "earth_movers_distance": float(earth_movers_distance(x[self._emd_index], y[self._emd_index])),
            "soft_iou": float(soft_iou(x, y, self._siou_bounds, _SIOU_RESOLUTION)),
            "d2cd": float(d2cd(x, y)),
        }
        m["cost"] = m["chamfer_distance"] if self.task == "Pinch" else 1.0 - m["soft_iou"]
        return m

    def _check_action(self, action) -> np.ndarray:
        """The Genesis envs' checks and messages: numeric, the right shape, finite, within the bounds."""
        if type(action).__module__.startswith("torch"):
            action = action.detach().cpu().numpy()
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise TypeError(f"action: expected a numeric array, got {type(action).__name__}") from err
        shape = self.action_space.shape
        if a.shape != shape:
            raise ValueError(f"action: expected shape {shape} (ManiSkill2 {self._env.control_mode}), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action: non-finite entries (NaN/inf) in {a.tolist()}")
        lo, hi = self.action_space.low.astype(np.float64), self.action_space.high.astype(np.float64)
        bad = (a < lo - 1e-6) | (a > hi + 1e-6)
        if bad.any():
            raise ValueError(f"action: entries {np.flatnonzero(bad).tolist()} outside the action space's range "
                             f"[{lo.min():g}, {hi.max():g}]: {a.tolist()}")
        return np.clip(a, lo, hi).astype(self.action_space.dtype)

    def _goal_particles(self) -> np.ndarray:
        info = self._env.info
        x = info["end_state"]["mpm"]["x"] if self.task == "Pinch" else info["goal"]
        return np.asarray(x, dtype=np.float32).reshape(-1, 3)

    def _render_goal(self) -> dict[str, np.ndarray]:
        """Views of the goal particles through our cameras (robot as it is now), then the state back."""
        env = self._env
        goal = self._goal_particles()
        saved = env.get_mpm_state()
        n = saved["x"].shape[0]
        if goal.shape[0] != n:
            raise ValueError(f"level: goal has {goal.shape[0]} particles, the scene {n}")
        env.set_mpm_state({
            "x": goal,
            "v": np.zeros_like(goal),
            "F": np.broadcast_to(np.eye(3, dtype=np.float32), (n, 3, 3)).copy(),
            "C": np.zeros((n, 3, 3), dtype=np.float32),
            "vc": np.zeros(n, dtype=np.float32),
        })
        env.update_render()
        env.take_picture()
        rgb, depth = self._views(env.get_images())
        env.set_mpm_state(saved)
        env.update_render()
        return {"rgb": rgb, "depth": depth, "particles": goal}

    def _views(self, images: dict) -> tuple[np.ndarray, np.ndarray]:
        rgb = np.stack([color_to_uint8(images[u]["Color"]) for u in self._uids])
        depth = np.stack([position_to_depth(images[u]["Position"]) for u in self._uids])
        return rgb, depth

    def _convert(self, raw: dict) -> dict[str, np.ndarray]:
        rgb, depth = self._views(raw["image"])
        params = raw["camera_param"]
        K = np.stack([sapien_intrinsics_to_opencv(params[u]["intrinsic_cv"]) for u in self._uids])
        T = np.stack([opengl_model_to_opencv(params[u]["cam2world_gl"]) for u in self._uids])
        particles = np.asarray(self._env.get_mpm_state()["x"], dtype=np.float32)
        self._K, self._T = K, T
        return {
            "rgb": rgb,
            "depth": depth,
            "intrinsics": K.astype(np.float32),
            "extrinsics": T.astype(np.float32),
            "particles": particles,
            "goal_rgb": self._goal["rgb"].copy(),
            "goal_depth": self._goal["depth"].copy(),
            "goal_particles": self._goal["particles"].copy(),
        }

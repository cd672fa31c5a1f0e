"""The CPU path of the ManiSkill2 backend: run-time patches to mani-skill2 0.5.3 and its warp fork.

mani-skill2 0.5.3's soft-body envs create their MPM model, simulator and every warp array with
``device="cuda"`` hard-coded, build their warp fork (``warp_maniskill``, warp 0.3.1) with nvcc, and move
particles into SAPIEN's renderer through CUDA pointers. warp itself runs the same kernels on the CPU (it
compiles them with the host's ``g++``), and SAPIEN 2.2.2 renders on Mesa's lavapipe once the Vulkan layer
of ``scripts/vk_hide_semaphore_fd`` is active. :func:`apply_cpu_patches` changes, in this process only
and only when asked (``ManiSkill2Env(device="cpu")``), exactly these things. No installed source file is
edited: what is written is the CPU ``warp.so`` (where mani-skill2 writes its own, ``warp_maniskill/warp/bin``)
and a kernel cache of our own (patch 7):

1. ``warp.so`` without CUDA: ``MPMBaseEnv.__init__`` builds it through ``build_lib.build``, which calls
   ``find_cuda()`` and exits ("Cannot find CUDA toolkit") when there is no nvcc. :func:`build_cpu_warp`
   builds it with g++ only (``build_dll``'s flags, ``WP_DISABLE_CUDA=1``) instead, adding two symbols the
   fork defines only in CUDA source (``dense_volume_create_device`` / ``_destroy_device``, which
   ``wp.init()`` binds: "undefined symbol" otherwise) as stubs that abort if ever called
   (``maniskill2_cpu_warp_stubs.cpp``); ``scripts/maniskill2_venv.sh`` runs it once.
   Before any of this, :func:`enable_vulkan_layer` sets ``VK_LAYER_PATH`` / ``VK_INSTANCE_LAYERS`` for the
   layer that lets SAPIEN create its device on lavapipe (not a patch of mani-skill2).
2. ``device="cuda"`` -> ``"cpu"``: the ``wp`` name of ``mani_skill2.envs.mpm.{base_env, pinch_env,
   write_env}`` and of ``mpm.height_rasterizer`` becomes a proxy of warp whose array constructors and
   ``launch`` map ``device="cuda"`` to ``"cpu"``; their ``MPMSimulator`` and ``MPMModelBuilder.finalize``
   are given ``device="cpu"``. (warp refuses ``"cuda"`` without a GPU: "Trying to allocate CUDA buffer
   without GPU support".)
3. ``MPMBaseEnv.copy_array_to_numpy`` reads ``__cuda_array_interface__`` and copies with
   ``runtime.core.memcpy_d2h``, which a CUDA-less ``warp.so`` compiles to an empty function (the
   particles would come back as uninitialised memory, silently): it becomes ``array.numpy()[:n].copy()``.
4. Render particles: ``_setup_render_particles`` / ``_initialize_render_particles`` / ``update_render``
   write positions, radii and colours into SAPIEN's vertex buffer through its CUDA pointer
   (``dl_vertices``, which needs CUDA interop, then ``memcpy2d_d2d``, a no-op without CUDA). They use
   ``VulkanParticleBody.set_attribute("position" / "scale" / "color", host array)`` instead.
5. ``PinchEnv``'s chamfer distance is ``warp.distance.compute_chamfer_distance``, a kernel written in
   CUDA source only (``cuda_source``, shared memory and ``__syncthreads``; no CPU implementation). It is computed with ``scipy.spatial.cKDTree``
   into the same arrays (squared nearest distances and indices, what the CUDA kernel writes).

6. warp's host allocator passes the byte count to ``alloc_host`` as it comes; the MPM grid's byte counts
   are numpy integers (the grid dimensions are), which ctypes rejects ("argument 1: TypeError: Don't know
   how to convert parameter 1") and CUDA never meets (``alloc_device`` wraps it in ``c_size_t``). The
   host allocator does the same as the device one: ``alloc_host(c_size_t(int(n)))``.

7. The fork's CPU ``dense_volume_sample`` (``native/dense_volume.h``, the SDF of every mesh the MPM couples
   with: the Panda's hand and fingers) interpolates trilinearly with ``c0 * (1 - w) + c1 * (1 - w)``
   instead of ``c0 * (1 - w) + c1 * w`` (the CUDA branch uses the texture unit, which is right). The SDF
   is then scaled by ``2 (1 - w)`` between voxel layers, so particles far from the hand read as "in
   contact": measured in Write-v0, 50 N on the hand in the first MPM substep with the hand 13 cm above the
   clay, the arm thrown 45 cm in one control step at zero action, the clay spread over the whole domain.
   The kernels are compiled against a fixed copy of ``native/`` instead: :func:`warp_kernel_cache`
   (``warp.config.kernel_cache_dir``) gets ``native/`` with that one line corrected, and warp's generated
   kernels include ``../native/builtin.h`` relative to the cache, so they pick it up; the installed files
   are not touched and the kernels built before the fix (warp's default cache) are not reused.

Known and not patched: the fork's ``box_sdf_grad`` (``warp/sim/collide.py``, used for Write's walls) has no
``return`` when two of its three box-face distances tie exactly, which g++ reports ("control reaches end
of non-void function") and which is undefined behaviour in C++ (in CUDA as well); it needs an exact float
tie inside a wall and was not seen to matter.

Only mani-skill2 0.5.3 (and its bundled warp_maniskill 0.3.1) is patched; another version is refused
(:class:`UnsupportedVersion`) since every patch replaces a function whose body was read in 0.5.3.
"""
from __future__ import annotations

import ctypes
import functools
import importlib.metadata
import os
import sys
import types
from pathlib import Path

import numpy as np

MANISKILL2_VERSION = "0.5.3"
WARP_VERSION = "0.3.1"
LAYER_NAME = "VK_LAYER_DEFORMNET_hide_semaphore_fd"
SETUP = "bash scripts/maniskill2_venv.sh"

__all__ = ["LAYER_NAME", "UnsupportedVersion", "apply_cpu_patches", "build_cpu_warp", "cpu_patches_applied",
           "enable_vulkan_layer", "layer_dir", "warp_kernel_cache", "warp_library"]


class UnsupportedVersion(RuntimeError):
    """The installed mani-skill2 / warp_maniskill is not the version the CPU patches were written for."""


_APPLIED = False


def cpu_patches_applied() -> bool:
    return _APPLIED


def _check_versions() -> None:
    found = importlib.metadata.version("mani-skill2")
    if found != MANISKILL2_VERSION:
        raise UnsupportedVersion(
            f"the ManiSkill2 CPU path patches mani-skill2=={MANISKILL2_VERSION} only, found {found}: "
            f"reinstall it with {SETUP}")


def _warp_root() -> Path:
    import mani_skill2

    return Path(mani_skill2.__file__).resolve().parent.parent / "warp_maniskill"


def _import_warp_fork():
    """``warp`` as mani-skill2 imports it: the ``warp_maniskill`` folder put on ``sys.path``."""
    root = str(_warp_root())
    if root not in sys.path:
        sys.path.append(root)
    import warp
    import warp.config

    if getattr(warp.config, "version", None) != WARP_VERSION or not Path(warp.__file__).resolve().is_relative_to(
            _warp_root()):
        raise UnsupportedVersion(f"'import warp' gives {warp.__file__} (version "
                                 f"{getattr(warp.config, 'version', '?')}), expected mani-skill2's warp_maniskill "
                                 f"{WARP_VERSION}: a separately installed warp shadows it")
    return warp


def warp_library() -> Path:
    return _warp_root() / "warp" / "bin" / "warp.so"


def build_cpu_warp(force: bool = False) -> Path:
    """Build ``warp_maniskill/warp/bin/warp.so`` with g++ and without CUDA (patch 1); returns its path.

    The flags are ``warp.build.build_dll``'s for ``config="release"`` with ``cu_path=None``
    (``-O3 -DNDEBUG -DWP_CPU -DWP_DISABLE_CUDA=1 -fPIC --std=c++11``), plus
    ``maniskill2_cpu_warp_stubs.cpp`` (the two ``dense_volume_*_device`` symbols the fork defines only in
    CUDA source and ``wp.init()`` binds).
    """
    import shutil
    import subprocess

    lib = warp_library()
    if lib.is_file() and not force:
        return lib
    gxx = shutil.which("g++")
    if gxx is None:
        raise RuntimeError("building warp_maniskill's warp.so needs g++: apt-get install g++")
    native = lib.parent.parent / "native"
    stubs = Path(__file__).with_name("maniskill2_cpu_warp_stubs.cpp")
    lib.parent.mkdir(exist_ok=True)
    tmp = lib.with_suffix(".so.tmp")
    flags = ["-O3", "-DNDEBUG", "-DWP_CPU", "-DWP_DISABLE_CUDA=1", "-fPIC", "--std=c++11", f"-I{native}"]
    cmd = [gxx, *flags, "-shared", "-Wl,-rpath,$ORIGIN", "-o", str(tmp), str(native / "warp.cpp"), str(stubs)]
    run = subprocess.run(cmd, capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"building warp_maniskill's CPU warp.so failed ({' '.join(cmd)}):\n{run.stderr[-4000:]}")
    os.replace(tmp, lib)
    return lib


_DENSE_VOLUME_BUG = "return c0 * (1 - frac_w) + c1 * (1 - frac_w);"
_DENSE_VOLUME_FIX = "return c0 * (1 - frac_w) + c1 * frac_w;"
_FIXES_VERSION = "1"  # bump when the patched native/ changes: a new cache folder, so no stale kernels


def warp_kernel_cache() -> Path:
    """warp_maniskill's kernel cache for the CPU path, with the fixed ``native/`` headers (patch 7).

    ``$DEFORMNET_WARP_CACHE`` or ``~/.cache/deformnet_envs/warp_maniskill-0.3.1-cpu-<fixes version>``.
    """
    import shutil

    root = os.environ.get("DEFORMNET_WARP_CACHE")
    cache = Path(root) if root else (Path.home() / ".cache" / "deformnet_envs"
                                     / f"warp_maniskill-{WARP_VERSION}-cpu-{_FIXES_VERSION}")
    native = cache / "native"
    marker = native / ".deformnet_fixes"
    if marker.is_file() and marker.read_text() == _FIXES_VERSION:
        return cache
    source = _warp_root() / "warp" / "native"
    header = (source / "dense_volume.h").read_text()
    if header.count(_DENSE_VOLUME_BUG) != 1:
        raise UnsupportedVersion(f"{source / 'dense_volume.h'}: expected the CPU interpolation line "
                                 f"{_DENSE_VOLUME_BUG!r} once (warp_maniskill {WARP_VERSION}), found it "
                                 f"{header.count(_DENSE_VOLUME_BUG)} times")
    tmp = cache / f"native.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    cache.mkdir(parents=True, exist_ok=True)
    shutil.copytree(source, tmp, ignore=shutil.ignore_patterns("*.o", "*.obj"))
    (tmp / "dense_volume.h").write_text(header.replace(_DENSE_VOLUME_BUG, _DENSE_VOLUME_FIX))
    (tmp / ".deformnet_fixes").write_text(_FIXES_VERSION)
    shutil.rmtree(native, ignore_errors=True)
    os.replace(tmp, native)
    # Kernels built by an earlier copy of native/ must not be reused.
    shutil.rmtree(cache / "bin", ignore_errors=True)
    return cache


def layer_dir() -> Path:
    """Where ``scripts/maniskill2_venv.sh`` builds the Vulkan layer: ``<venv>/vk_layer``."""
    return Path(sys.prefix) / "vk_layer"


def enable_vulkan_layer() -> Path:
    """Put the semaphore-fd layer on the loader's path and in ``VK_INSTANCE_LAYERS`` (before SAPIEN starts).

    Raises:
        FileNotFoundError: the layer is not built (names the setup command).
    """
    d = layer_dir()
    manifest = d / f"{LAYER_NAME.replace('VK_LAYER_', 'VkLayer_')}.json"
    lib = d / f"lib{LAYER_NAME.replace('VK_LAYER_', 'VkLayer_')}.so"
    if not (manifest.is_file() and lib.is_file()):
        raise FileNotFoundError(f"the Vulkan layer {LAYER_NAME} is not built in {d} (SAPIEN cannot create a "
                                f"device on lavapipe without it): run {SETUP}")
    paths = [p for p in os.environ.get("VK_LAYER_PATH", "").split(os.pathsep) if p]
    if str(d) not in paths:
        os.environ["VK_LAYER_PATH"] = os.pathsep.join([str(d), *paths])
    layers = [p for p in os.environ.get("VK_INSTANCE_LAYERS", "").split(os.pathsep) if p]
    if LAYER_NAME not in layers:
        os.environ["VK_INSTANCE_LAYERS"] = os.pathsep.join([*layers, LAYER_NAME])
    return d


# -- patch 2: device="cuda" -> "cpu" --------------------------------------------------------------------
def _cpu(device):
    return "cpu" if device in (None, "cuda") else device


class _CpuWarp(types.ModuleType):
    """``warp`` with ``device="cuda"`` read as ``"cpu"`` in the calls mani-skill2 makes."""

    _DEVICE_CALLS = ("array", "empty", "zeros", "empty_like", "zeros_like", "clone", "launch")

    def __init__(self, wp):
        super().__init__("warp")
        self._wp = wp

    def __getattr__(self, name):
        value = getattr(self._wp, name)
        if name in self._DEVICE_CALLS:
            return self._wrap(value)
        return value

    @staticmethod
    def _wrap(fn):
        @functools.wraps(fn)
        def call(*args, **kwargs):
            if "device" in kwargs:
                kwargs["device"] = _cpu(kwargs["device"])
            return fn(*args, **kwargs)

        return call


def _cpu_simulator(cls):
    @functools.wraps(cls)
    def make(device="cuda"):
        return cls(device=_cpu(device))

    return make


# -- patch 3: device -> host copies ---------------------------------------------------------------------
def _copy_array_to_numpy(self, array, length):
    out = array.numpy()
    if out.shape[0] < length:
        raise ValueError(f"copy_array_to_numpy: array holds {out.shape[0]} rows, {length} asked")
    return np.array(out[:length], copy=True)


# -- patch 4: render particles through host arrays -----------------------------------------------------
def _setup_render_particles(self):
    N = self.mpm_model.max_n_particles
    self.pcd = self._scene.add_particle_entity(np.zeros((N, 3), dtype=np.float32))
    self._cpu_scales = np.full(N, 0.005, dtype=np.float32)
    self._cpu_colors = np.zeros((N, 4), dtype=np.float32)
    self._cpu_colors[:, :3] = self.mpm_model.mpm_particle_colors
    self._cpu_positions = np.zeros((N, 3), dtype=np.float32)
    self.pcd.visual_body.set_attribute("color", self._cpu_colors)
    self.pcd.visual_body.set_attribute("scale", self._cpu_scales)
    # No CUDA pointers on this path.
    self.vertices_ptr = None
    self.vertices_shape = None


def _initialize_render_particles(self):
    n = self.mpm_model.struct.n_particles
    self.pcd.visual_body.set_rendered_point_count(n)
    self._cpu_scales[:n] = self.mpm_model.struct.particle_radius * 1.0
    self._cpu_colors[:n, :3] = self.mpm_model.mpm_particle_colors
    self.pcd.visual_body.set_attribute("scale", self._cpu_scales)
    self.pcd.visual_body.set_attribute("color", self._cpu_colors)


def _update_render(self, _base_update_render):
    n = self.mpm_model.struct.n_particles
    self._cpu_positions[:n] = self.mpm_states[0].struct.particle_q.numpy()[:n]
    self.pcd.visual_body.set_attribute("position", self._cpu_positions)
    _base_update_render(self)


# -- patch 5: Pinch's chamfer distance ------------------------------------------------------------------
def _compute_chamfer_distance(xyz1, n1, xyz2, n2, dist1, dist2, index1, index2):
    from scipy.spatial import cKDTree

    a = xyz1.numpy()[:n1].astype(np.float64)
    b = xyz2.numpy()[:n2].astype(np.float64)
    d1, i1 = cKDTree(b).query(a)
    d2, i2 = cKDTree(a).query(b)
    # The CUDA kernel stores squared distances (PinchEnv takes mean(dist ** 2) ** 0.25 = mean(d ** 4) ** 0.25).
    for arr, values, dtype in ((dist1, d1**2, np.float32), (dist2, d2**2, np.float32),
                               (index1, i1, np.int64), (index2, i2, np.int64)):
        host = arr.numpy()
        host[: len(values)] = values.astype(dtype)


def apply_cpu_patches() -> None:
    """Patch mani-skill2 0.5.3 in this process for the CPU (see the module docstring); idempotent.

    Raises:
        UnsupportedVersion: another mani-skill2 or warp is installed.
        FileNotFoundError / RuntimeError: a piece is missing (the message names how to install it).
    """
    global _APPLIED
    if _APPLIED:
        return
    _check_versions()
    enable_vulkan_layer()
    wp = _import_warp_fork()
    build_cpu_warp()

    import mpm.height_rasterizer as height_rasterizer

    # Patch 7: kernels built against the fixed native/ (before wp.init() picks the cache folder).
    import warp.build
    import warp.config
    from mani_skill2.envs.mpm import base_env, pinch_env, write_env

    cache = warp_kernel_cache()
    if wp.context.runtime is not None and Path(warp.config.kernel_cache_dir or "") != cache:
        raise RuntimeError("warp_maniskill was initialised before the CPU patches (its kernel cache is "
                           f"{warp.config.kernel_cache_dir}): apply them first, in a fresh process")
    warp.config.kernel_cache_dir = str(cache)
    wp.init()
    warp.build.init_kernel_cache(str(cache))
    if "cpu" not in wp.get_devices():
        raise RuntimeError("warp_maniskill finds no host compiler (g++) for its CPU kernels: apt-get install g++")

    # Patch 6: host allocations sized by numpy integers (the MPM grid dimensions).
    core = wp.context.runtime.core
    wp.context.runtime.host_allocator.alloc_func = lambda n: core.alloc_host(ctypes.c_size_t(int(n)))

    proxy = _CpuWarp(wp)
    for module in (base_env, pinch_env, write_env, height_rasterizer):
        module.wp = proxy
    for module in (base_env, pinch_env, write_env):
        module.MPMSimulator = _cpu_simulator(base_env.MPMSimulator if module is base_env
                                             else module.MPMSimulator)
    builder = base_env.MPMModelBuilder
    original_finalize = builder.finalize

    @functools.wraps(original_finalize)
    def finalize(self, device="cuda", *args, **kwargs):
        return original_finalize(self, _cpu(device), *args, **kwargs)

    builder.finalize = finalize

    cls = base_env.MPMBaseEnv
    base_update_render = base_env.BaseEnv.update_render
    cls.copy_array_to_numpy = _copy_array_to_numpy
    cls._setup_render_particles = _setup_render_particles
    cls._initialize_render_particles = _initialize_render_particles
    cls.update_render = lambda self: _update_render(self, base_update_render)
    pinch_env.compute_chamfer_distance = _compute_chamfer_distance
    _APPLIED = True

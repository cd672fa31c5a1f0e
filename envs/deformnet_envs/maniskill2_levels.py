"""Level files for mani-skill2 0.5.3's ``Pinch-v0`` and ``Write-v0``, generated here (nothing downloaded).

ManiSkill2 ships these levels as a download (``python -m mani_skill2.utils.download_asset pinch``); this
module writes files in the same format, read by the same loader (``load_h5_as_dict``: every HDF5 group
becomes a dict, every dataset an array; attributes are ignored, so ours carry provenance there).

Pinch level (``PinchEnv._initialize_mpm`` reads all of it), ``P`` particles, ``V = 4`` goal views::

    init_state/sapien            (13 A + 13 + 2 D,) float  SAPIEN scene state: A actors (pose p, q wxyz,
                                                           velocity, angular velocity), then the Panda
                                                           (root pose and velocities, qpos (D,), qvel (D,))
    init_state/mpm/x, v          (P, 3) float32            particle positions (m) and velocities (m/s)
    init_state/mpm/F, C          (P, 3, 3) float32         deformation gradient (I) and APIC affine (0)
    init_state/mpm/vc            (P,) float32              volume correction (0, as ManiSkill2 starts it)
    end_state/mpm/x              (P, 3) float32            the goal shape's particles
    model/particle_mass          (P,) float32              kg
    model/particle_vol           (P,) float32              m^3
    model/particle_mu_lam_ys     (P, 3) float32            Lame mu, lambda (Pa) and von Mises yield (Pa)
    deformed_distance            (2,) float                both directed "chamfer-4" terms,
                                                           mean(d^4)^(1/4), initial -> goal
    goal_rgbs                    (V, 128, 128, 3) uint8    goal views (``target_rgb`` observation)
    goal_depths                  (V, 128, 128) float32     goal depth, OpenCV camera z in m, 0 = nothing
    goal_cam_pos, goal_cam_rot   (V, 3), (V, 4)            SAPIEN camera poses (x fwd, y left, z up; wxyz)
    goal_cam_intrinsic           (3, 3)                    SAPIEN intrinsics (pixel-edge principal point)

Success in ``Pinch-v0`` is a chamfer-4 sum below 0.3 x ``deformed_distance.sum()``.

Write level (``WriteEnv._initialize_mpm`` reads only this; the clay slab is built in code, 42 x 42
columns of 11 particles, 5 mm apart, 21 x 21 x 5 cm centred on the origin)::

    goal                         (P, 3) float32            the written slab's particles, P = 19404

Success in ``Write-v0`` is an IoU > 0.8 of the "written" pixels (height below 40 mm) of 64 x 64 height
maps of the goal and current particles.

How goals are made here: procedurally, without the simulator (it needs a CUDA GPU). A pinch squeezes
the slab of particles between two virtual fingers to the gap ``d_g`` and moves the displaced volume up
(volume kept); a write stroke lowers the clay under a 2 cm stick to 3 cm height. They are geometric
targets in the simulator's format, not simulated outcomes: a Panda may not reach them exactly. The goal
*views* in Pinch levels are point splats of the goal particles (spheres of 5 mm, ManiSkill2's particle
radius) through the goal cameras; :class:`~deformnet_envs.backends.maniskill2.ManiSkill2Env` renders
its own goal views through SAPIEN instead. Levels recorded from simulated episodes can be written with
:func:`save_pinch_level` / :func:`save_write_level` as well.

Command line: ``python -m deformnet_envs.maniskill2_levels OUT_DIR`` writes ``OUT_DIR/pinch/*.h5`` and
``OUT_DIR/write/*.h5``.
"""
from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from deformnet_envs.backends.maniskill2 import sapien_intrinsics, sapien_pose_to_opencv

__all__ = [
    "PINCH_GOALS",
    "WRITE_GOALS",
    "generate_pinch_levels",
    "generate_write_levels",
    "load_level",
    "pinch_goal_cameras",
    "pinch_goal_particles",
    "pinch_initial_particles",
    "pinch_sapien_state",
    "save_pinch_level",
    "save_write_level",
    "splat_views",
    "write_goal_particles",
    "write_initial_particles",
]

LEVEL_FORMAT = "mani-skill2-0.5.3"

# ManiSkill2's clay (write_env.py: E 3e5 Pa, nu 0.1, yield 2e3 Pa, 3e3 kg/m^3) and particle radius.
CLAY_E, CLAY_NU, CLAY_YIELD, CLAY_DENSITY = 3.0e5, 0.1, 2.0e3, 3.0e3
PARTICLE_RADIUS = 0.005
# Pinch cube: 11^3 particles 5 mm apart (the 1,331-particle Pinch-v0 measured on the CPU).
PINCH_SPACING, PINCH_SIDE = 0.005, 11
PINCH_FINGER_WIDTH = 0.03  # virtual finger extent across the closing direction, metres
# pinch_env.py: the Panda's root pose and rest qpos (7 arm joints, 2 fingers); scene actors: the ground
# and the kinematic room mesh, both at the identity.
PINCH_ROBOT_ROOT = (-0.56, 0.0, 0.0)
PINCH_REST_QPOS = (0.0, 0.01, 0.0, -1.96, 0.0, 1.98, 0.0, 0.06, 0.06)
PINCH_NUM_ACTORS = 2
PINCH_VIEWS, PINCH_VIEW_SIZE = 4, 128  # pinch_env.py reshapes goal images to (4, 128, 128)
# write_env.py's slab: a 42 x 42 float32 height map of 5 cm, columns 5 mm apart.
WRITE_COLUMNS, WRITE_HEIGHT, WRITE_DX = 42, 0.05, 0.005
WRITE_STICK_HALF = 0.01  # half width of the stroke a 2 cm stick leaves, metres
WRITE_CARVED_HEIGHT = 0.03  # clay height under a stroke; Write-v0 counts < 40 mm as written

# Goals: pinches (x, y, z, r_z, d_g) in metres / radians; strokes ((x0, y0), (x1, y1)) in metres.
PINCH_GOALS: dict[str, list[tuple[float, float, float, float, float]]] = {
    "slab_x": [(0.0, 0.0, 0.005, 0.0, 0.035)],
    "column": [(0.0, 0.0, 0.005, 0.0, 0.04), (0.0, 0.0, 0.005, math.pi / 2, 0.04)],
    "top_ridge": [(0.0, 0.0, 0.03, 0.0, 0.03)],
    "side_notch": [(0.015, 0.0, 0.005, math.pi / 2, 0.035)],
    "diagonal": [(0.0, 0.0, 0.005, math.pi / 4, 0.035)],
}
WRITE_GOALS: dict[str, list[tuple[tuple[float, float], tuple[float, float]]]] = {
    "I": [((0.0, -0.06), (0.0, 0.06))],
    "L": [((-0.04, 0.06), (-0.04, -0.06)), ((-0.04, -0.06), (0.05, -0.06))],
    "T": [((-0.06, 0.06), (0.06, 0.06)), ((0.0, 0.06), (0.0, -0.06))],
    "X": [((-0.05, -0.06), (0.05, 0.06)), ((-0.05, 0.06), (0.05, -0.06))],
    "V": [((-0.05, 0.06), (0.0, -0.06)), ((0.0, -0.06), (0.05, 0.06))],
    "plus": [((-0.06, 0.0), (0.06, 0.0)), ((0.0, -0.06), (0.0, 0.06))],
}


def _h5py():
    try:
        import h5py
    except ImportError as err:
        raise ImportError(f"maniskill2_levels needs h5py (pip install h5py): {err}") from err
    return h5py


def _lame(E: float, nu: float) -> tuple[float, float]:
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


# -- Pinch --------------------------------------------------------------------------------------------
def pinch_initial_particles(seed: int = 0) -> np.ndarray:
    """``(1331, 3)`` float32: an 11^3 cube 5 mm apart on the floor, centred on the origin, jittered.

    The jitter (uniform, a quarter spacing) breaks the lattice as ManiSkill2's samplers do.
    """
    rng = np.random.default_rng(seed)
    line = (np.arange(PINCH_SIDE) - (PINCH_SIDE - 1) / 2) * PINCH_SPACING
    x, y, z = np.meshgrid(line, line, np.arange(PINCH_SIDE) * PINCH_SPACING + PINCH_SPACING / 2, indexing="ij")
    pts = np.stack([x, y, z], -1).reshape(-1, 3)
    pts += rng.uniform(-0.25, 0.25, pts.shape) * PINCH_SPACING
    pts[:, 2] = np.maximum(pts[:, 2], 0.5 * PINCH_SPACING)
    return pts.astype(np.float32)


def pinch_goal_particles(particles, pinches: Sequence[Sequence[float]]) -> np.ndarray:
    """Apply procedural pinches to ``particles (P, 3)``; returns ``(P, 3)`` float32.

    Each pinch ``(x, y, z, r_z, d_g)`` closes two fingers ``PINCH_FINGER_WIDTH`` wide, centred on
    ``(x, y)``, along the direction at angle ``r_z`` from +x, above height ``z``, to a gap ``d_g``: the
    particles in that slab are compressed along the closing direction by ``s`` so that their spheres
    (``PARTICLE_RADIUS``) span the gap, and stretched upward from ``z`` by ``1 / s``, which keeps the
    volume their centres span.
    """
    pts = np.array(particles, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"particles: expected shape (P, 3) with P >= 1, got {pts.shape}")
    for k, pinch in enumerate(pinches):
        if len(pinch) != 5 or not np.isfinite(pinch).all():
            raise ValueError(f"pinches[{k}]: expected finite (x, y, z, r_z, d_g), got {pinch}")
        x, y, z0, yaw, gap = map(float, pinch)
        if gap <= 2 * PARTICLE_RADIUS:
            raise ValueError(f"pinches[{k}]: d_g must be > {2 * PARTICLE_RADIUS} m (a particle), got {gap}")
        ex = np.array([math.cos(yaw), math.sin(yaw)])
        ey = np.array([-math.sin(yaw), math.cos(yaw)])
        rel = pts[:, :2] - (x, y)
        lx, ly = rel @ ex, rel @ ey
        slab = (np.abs(ly) <= PINCH_FINGER_WIDTH / 2) & (pts[:, 2] >= z0)
        if not slab.any():
            continue
        # Finger faces at +-gap/2 touch particle spheres whose centres sit one radius inside.
        half, target = float(np.abs(lx[slab]).max()), gap / 2 - PARTICLE_RADIUS
        if half <= target:
            continue  # the fingers close without touching the material
        s = target / half
        lx_new = lx[slab] * s
        pts[slab, :2] = np.array([x, y]) + lx_new[:, None] * ex + ly[slab, None] * ey
        pts[slab, 2] = z0 + (pts[slab, 2] - z0) / s
    return pts.astype(np.float32)


def pinch_sapien_state(qpos: Sequence[float] = PINCH_REST_QPOS) -> np.ndarray:
    """``(57,)`` SAPIEN state of Pinch-v0's scene: 2 actors at the identity, the Panda at rest, at rest."""
    actor = np.r_[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, np.zeros(6)]
    q = np.asarray(qpos, dtype=np.float64)
    robot = np.r_[PINCH_ROBOT_ROOT, 1.0, 0.0, 0.0, 0.0, np.zeros(6), q, np.zeros_like(q)]
    return np.concatenate([np.tile(actor, PINCH_NUM_ACTORS), robot])


def pinch_goal_cameras() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Goal views: ``pos (4, 3)``, ``rot (4, 4)`` wxyz SAPIEN poses, ``K (3, 3)`` SAPIEN intrinsics.

    A ring at 45 degrees elevation, 0.35 m from ``(0, 0, 0.03)``, 40 degree vertical field of view.
    """
    from deformnet_envs.backends.maniskill2 import camera_spec_to_sapien
    from deformnet_envs.rig import camera_ring

    ring = camera_ring(PINCH_VIEWS, PINCH_VIEW_SIZE, target=(0.0, 0.0, 0.03), radius=0.35,
                       elevation_deg=45.0, fov_y=40.0)
    cfg = [camera_spec_to_sapien(c) for c in ring]
    K = sapien_intrinsics(math.radians(40.0), PINCH_VIEW_SIZE, PINCH_VIEW_SIZE)
    return np.array([c["p"] for c in cfg]), np.array([c["q"] for c in cfg]), K


def splat_views(points, cam_pos, cam_rot, intrinsic, width: int, height: int,
                radius: float = PARTICLE_RADIUS, color=(166, 36, 6)) -> tuple[np.ndarray, np.ndarray]:
    """Render particles as spheres: a depth-buffered splat of each sphere's front surface.

    Hand-written (no renderer runs without a GPU here): every particle covers the pixels whose centre
    falls inside its projected disc, at the depth of the sphere's front point under the pixel.

    Args:
        points: ``(P, 3)`` world positions, metres.
        cam_pos, cam_rot: ``(V, 3)``, ``(V, 4)`` SAPIEN camera poses (wxyz).
        intrinsic: ``(3, 3)`` SAPIEN intrinsics (pixel-edge principal point).
        width, height: image size, pixels.
        radius: sphere radius, metres.
        color: RGB uint8 of the particles; the background is black.

    Returns:
        ``rgb (V, H, W, 3) uint8``, ``depth (V, H, W) float32`` (OpenCV z, metres, 0 = nothing).
    """
    pts = np.asarray(points, dtype=np.float64)
    T = sapien_pose_to_opencv(cam_pos, cam_rot)
    K = np.asarray(intrinsic, dtype=np.float64)
    V = T.shape[0]
    depth = np.full((V, height * width), np.inf)
    for v in range(V):
        R, t = T[v, :3, :3], T[v, :3, 3]
        cam = (pts - t) @ R  # world -> OpenCV camera frame
        cam = cam[cam[:, 2] > radius]
        u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]  # pixel-edge frame: pixel i spans [i, i + 1)
        w = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
        rp = K[0, 0] * radius / cam[:, 2]
        reach = int(math.ceil(rp.max())) if rp.size else 0
        for di in range(-reach, reach + 1):
            for dj in range(-reach, reach + 1):
                i = np.floor(u).astype(np.int64) + di
                j = np.floor(w).astype(np.int64) + dj
                rho2 = ((i + 0.5 - u) ** 2 + (j + 0.5 - w) ** 2) / rp**2
                ok = (rho2 < 1.0) & (i >= 0) & (i < width) & (j >= 0) & (j < height)
                z = cam[ok, 2] - radius * np.sqrt(1.0 - rho2[ok])
                np.minimum.at(depth[v], j[ok] * width + i[ok], z)
    hit = np.isfinite(depth)
    rgb = np.zeros((V, height * width, 3), dtype=np.uint8)
    rgb[hit] = np.asarray(color, dtype=np.uint8)
    depth = np.where(hit, depth, 0.0).astype(np.float32)
    return rgb.reshape(V, height, width, 3), depth.reshape(V, height, width)


def chamfer4(a, b) -> np.ndarray:
    """``(2,)`` ManiSkill2's directed chamfer terms ``mean(d^4)^(1/4)``, a -> b and b -> a (metres)."""
    from scipy.spatial import cKDTree

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    d_ab = cKDTree(b).query(a)[0]
    d_ba = cKDTree(a).query(b)[0]
    return np.array([np.mean(d_ab**4) ** 0.25, np.mean(d_ba**4) ** 0.25])


def _mpm_state(x: np.ndarray) -> dict[str, np.ndarray]:
    n = x.shape[0]
    return {
        "x": x.astype(np.float32),
        "v": np.zeros((n, 3), np.float32),
        "F": np.broadcast_to(np.eye(3, dtype=np.float32), (n, 3, 3)).copy(),
        "C": np.zeros((n, 3, 3), np.float32),
        "vc": np.zeros(n, np.float32),
    }


def _write_tree(group, tree: dict) -> None:
    for key, value in tree.items():
        if isinstance(value, dict):
            _write_tree(group.create_group(key), value)
        else:
            value = np.asarray(value)
            group.create_dataset(key, data=value, compression="gzip" if value.size > 4096 else None)


def save_pinch_level(path, init_x, goal_x, sapien_state=None, name: str = "", meta: dict | None = None) -> Path:
    """Write a Pinch-v0 level from initial and goal particles ``(P, 3)`` (rest state, clay material).

    Args:
        path: the ``.h5`` file to write.
        init_x: ``(P, 3)`` initial particle positions, metres.
        goal_x: ``(P, 3)`` goal particle positions, metres.
        sapien_state: the scene's SAPIEN state; default :func:`pinch_sapien_state`.
        name: goal name (an attribute).
        meta: JSON-able provenance (an attribute).
    """
    init_x = np.asarray(init_x, dtype=np.float32)
    goal_x = np.asarray(goal_x, dtype=np.float32)
    if init_x.ndim != 2 or init_x.shape[1] != 3 or init_x.shape[0] == 0:
        raise ValueError(f"init_x: expected shape (P, 3) with P >= 1, got {init_x.shape}")
    if goal_x.shape != init_x.shape:
        raise ValueError(f"goal_x: expected shape {init_x.shape} (as init_x), got {goal_x.shape}")
    for label, arr in (("init_x", init_x), ("goal_x", goal_x)):
        if not np.isfinite(arr).all():
            raise ValueError(f"{label}: non-finite particle positions")
    n = init_x.shape[0]
    mu, lam = _lame(CLAY_E, CLAY_NU)
    vol = PINCH_SPACING**3
    pos, rot, K = pinch_goal_cameras()
    rgb, depth = splat_views(goal_x, pos, rot, K, PINCH_VIEW_SIZE, PINCH_VIEW_SIZE)
    tree = {
        "init_state": {
            "sapien": pinch_sapien_state() if sapien_state is None else np.asarray(sapien_state, np.float64),
            "mpm": _mpm_state(init_x),
        },
        "end_state": {"mpm": _mpm_state(goal_x)},
        "model": {
            "particle_mass": np.full(n, CLAY_DENSITY * vol, np.float32),
            "particle_vol": np.full(n, vol, np.float32),
            "particle_mu_lam_ys": np.tile(np.array([mu, lam, CLAY_YIELD], np.float32), (n, 1)),
        },
        "deformed_distance": chamfer4(init_x, goal_x),
        "goal_rgbs": rgb,
        "goal_depths": depth,
        "goal_cam_pos": pos,
        "goal_cam_rot": rot,
        "goal_cam_intrinsic": K,
    }
    return _save(path, tree, "Pinch-v0", name, meta)


def _save(path, tree: dict, env_id: str, name: str, meta: dict | None) -> Path:
    h5py = _h5py()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".h5.tmp")
    with h5py.File(tmp, "w") as f:
        _write_tree(f, tree)
        f.attrs["format"] = LEVEL_FORMAT
        f.attrs["env_id"] = env_id
        f.attrs["goal"] = name
        f.attrs["generator"] = "deformnet_envs.maniskill2_levels"
        f.attrs["meta"] = json.dumps(meta or {}, sort_keys=True)
    # Renamed into place: ManiSkill2 globs *.h5 and must never see half a file.
    tmp.replace(path)
    return path


def generate_pinch_levels(folder, goals: dict | None = None, seed: int = 0) -> list[Path]:
    """Write one Pinch-v0 level per goal (default :data:`PINCH_GOALS`) into ``folder``; returns the paths."""
    goals = PINCH_GOALS if goals is None else goals
    init = pinch_initial_particles(seed)
    return [
        save_pinch_level(Path(folder) / f"{name}.h5", init, pinch_goal_particles(init, pinches), name=name,
                         meta={"pinches": [list(map(float, p)) for p in pinches], "seed": seed})
        for name, pinches in goals.items()
    ]


# -- Write --------------------------------------------------------------------------------------------
def _write_layers() -> np.ndarray:
    # write_env.py's height map is float32 and mani-skill2 runs numpy 1.23, whose arange promotes the
    # float32 0.05 to float64 (0.0500000007): 11 layers, z = 0 ... 0.05. numpy 2 would keep float32 and
    # stop at 10, so the float64 value is spelled out.
    return np.arange(0.0, float(np.float32(WRITE_HEIGHT)), WRITE_DX)


def write_initial_particles() -> np.ndarray:
    """``(19404, 3)`` float32: the lattice of Write-v0's slab (``add_mpm_from_height_map``, no jitter).

    Same order and count: 42 x 42 columns (x fastest), each of 11 particles from z = 0 to 0.05, 5 mm apart.
    """
    half = (WRITE_COLUMNS - 1) * WRITE_DX / 2
    line = np.arange(-half, half + 0.5 * WRITE_DX, WRITE_DX)
    xy = np.stack(np.meshgrid(line, line), -1).reshape(-1, 2)
    z = _write_layers()
    pts = np.concatenate([np.repeat(xy, len(z), axis=0), np.tile(z, len(xy))[:, None]], axis=1)
    return pts.astype(np.float32)


def _segment_distance(p: np.ndarray, a, b) -> np.ndarray:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def write_goal_particles(particles, strokes) -> np.ndarray:
    """Lower the clay under each stroke ``((x0, y0), (x1, y1))`` (metres) to ``WRITE_CARVED_HEIGHT``.

    Particles within ``WRITE_STICK_HALF`` of a stroke have their height scaled by
    ``WRITE_CARVED_HEIGHT / WRITE_HEIGHT``; returns ``(P, 3)`` float32.
    """
    pts = np.array(particles, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"particles: expected shape (P, 3) with P >= 1, got {pts.shape}")
    near = np.zeros(len(pts), dtype=bool)
    for k, stroke in enumerate(strokes):
        a, b = np.asarray(stroke, dtype=np.float64).reshape(2, 2)
        if not (np.isfinite(a).all() and np.isfinite(b).all()):
            raise ValueError(f"strokes[{k}]: expected finite ((x0, y0), (x1, y1)), got {stroke}")
        near |= _segment_distance(pts[:, :2], a, b) <= WRITE_STICK_HALF
    pts[near, 2] *= WRITE_CARVED_HEIGHT / WRITE_HEIGHT
    return pts.astype(np.float32)


def save_write_level(path, goal_x, name: str = "", meta: dict | None = None) -> Path:
    """Write a Write-v0 level: ``goal (P, 3)`` with ``P`` = 19404, the particle count of its slab."""
    goal_x = np.asarray(goal_x, dtype=np.float32)
    expected = WRITE_COLUMNS * WRITE_COLUMNS * len(_write_layers())
    if goal_x.shape != (expected, 3):
        raise ValueError(f"goal_x: expected shape ({expected}, 3) (Write-v0's slab), got {goal_x.shape}")
    if not np.isfinite(goal_x).all():
        raise ValueError("goal_x: non-finite particle positions")
    return _save(path, {"goal": goal_x}, "Write-v0", name, meta)


def generate_write_levels(folder, goals: dict | None = None) -> list[Path]:
    """Write one Write-v0 level per character (default :data:`WRITE_GOALS`); returns the paths."""
    goals = WRITE_GOALS if goals is None else goals
    init = write_initial_particles()
    return [
        save_write_level(Path(folder) / f"{name}.h5", write_goal_particles(init, strokes), name=name,
                         meta={"strokes": [[list(map(float, pt)) for pt in s] for s in strokes]})
        for name, strokes in goals.items()
    ]


def load_level(path) -> dict:
    """Read a level as ManiSkill2 does: nested dicts of arrays (groups -> dicts, datasets -> arrays)."""
    h5py = _h5py()

    def read(group):
        return {k: read(v) if isinstance(v, h5py.Group) else v[()] for k, v in group.items()}

    with h5py.File(Path(path), "r") as f:
        return read(f)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Write ManiSkill2 Pinch-v0 / Write-v0 level files.")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for path in generate_pinch_levels(args.out_dir / "pinch", seed=args.seed) + generate_write_levels(
        args.out_dir / "write"
    ):
        print(path)


if __name__ == "__main__":
    main()

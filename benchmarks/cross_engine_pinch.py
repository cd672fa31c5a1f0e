"""One Pinch primitive on Genesis and on ManiSkill2 from the same 5 cm cube: the CD between the results, step times.

Why two processes: Genesis (genesis-world 1.4.5, the main ``.venv``) needs numpy >= 2 while mani-skill2 0.5.3
and sapien 2.2.2 (``.venv-maniskill2``) need numpy < 1.24; no numpy satisfies both, so one interpreter cannot
import both engines. The script runs each half as a subprocess in its own venv (this checkout's code on
``PYTHONPATH``), each writes its particles to an ``.npz``, and the comparison reads both.

The primitive is Pinch's normalised action ``{x, y, z, r_z, d_g}`` (``deformnet_envs.tasks.pinch``):

* Genesis (``DeformNet/Pinch-v0``, preset ``cpu``): two kinematic 2 x 3 x 8 cm fingers are placed just
  outside the material in their closing slab, at fingertip height ``z``, yaw ``r_z``, close at 1 m/s until
  the gap is ``d_g``, open by 1 cm each and are parked (one ``env.step``).
* ManiSkill2 (``Pinch-v0``, mani-skill2 0.5.3, CPU path): the closest motion its Panda can make, scripted
  as a closed loop of ``pd_ee_delta_pose`` controller actions (each a 0.05 s control step: 25 SAPIEN and
  100 MPM substeps): open the gripper, turn the hand about z until the fingers close along the primitive's
  ``r_z``, move the TCP (``panda_hand_tcp``, between the fingertips) above ``(x, y)``, lower it to height
  ``z``, command the finger gap ``d_g`` (gripper target ``d_g / 2`` per finger; the gap is read as the sum
  of the two finger joints), then ``d_g + 2 cm``, and lift.

How they differ (not a like-for-like physics test): the Panda's fingers are articulated links driven by
PD controllers (their speed is the controller's, not 1 m/s; contact is SAPIEN's, coupled to the MPM
through the fork's SDFs), they start open at 12 cm rather than just outside the material, the hand's
palm and finger shapes are the Panda's, and the arm's tracking lags the command; the materials differ
(Genesis's plasticine preset vs ManiSkill2's clay, E 3e5 Pa, nu 0.1, yield 2e3 Pa); the cubes are the same
5 cm cube on the floor centred on the origin but sampled differently (Genesis samples its own particles;
ManiSkill2's level holds an 11^3 lattice 5 mm apart, jittered, ``deformnet_envs.maniskill2_levels``). So
the report gives the CD between the two *start* sets too: the CD between the two results is to be read
against it and against each engine's own start-to-result CD.

Step times: Genesis's is one ``env.step`` (the whole primitive, then its 4-view render) and its
``info["sim_seconds"]`` (the primitive's substeps alone); ManiSkill2's is the mean control step of the
scripted sequence with ``obs_mode="none"`` (simulation only, no cameras), and the sequence's total.

Usage (from the repository root; the two venvs as set up by ``make setup`` and ``bash scripts/maniskill2_venv.sh``)::

    python benchmarks/cross_engine_pinch.py --out results/cross_engine_pinch
    python benchmarks/cross_engine_pinch.py --action 0 0 -1 0 -0.5   # the default: Pinch's slab_x goal
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# This checkout's packages first (an interpreter may have another checkout installed editable).
sys.path[:0] = [str(ROOT / "envs"), str(ROOT)]
GENESIS_PYTHON = os.environ.get("DEFORMNET_GENESIS_PYTHON", str(ROOT / ".venv" / "bin" / "python"))
MANISKILL2_PYTHON = os.environ.get("DEFORMNET_MANISKILL2_PYTHON", str(ROOT / ".venv-maniskill2" / "bin" / "python"))
DEFAULT_ACTION = (0.0, 0.0, -1.0, 0.0, -0.5)  # Pinch's slab_x goal: centre, 5 mm high, yaw 0, 16 mm gap


def physical(action) -> dict[str, float]:
    """Pinch's normalised action in metres / radians (``PinchTask.to_physical``, repeated here so that the
    ManiSkill2 half does not import the Genesis task suite)."""
    a = [float(v) for v in action]
    aff = lambda v, lo, hi: lo + (v + 1.0) * 0.5 * (hi - lo)  # noqa: E731
    return {"x": 0.025 * a[0], "y": 0.025 * a[1], "z": aff(a[2], 0.005, 0.035), "r_z": 0.5 * math.pi * a[3],
            "d_g": aff(a[4], 0.008, 0.040)}


# -- Genesis half (main venv) -----------------------------------------------------------------------
def run_genesis(action, out: Path, seed: int) -> None:
    import gymnasium as gym

    import deformnet_envs  # noqa: F401

    t0 = time.perf_counter()
    env = gym.make("DeformNet/Pinch-v0", preset="cpu", randomize_lighting=False)
    obs, _ = env.reset(seed=seed, options={"goal": "slab_x"})
    build_s = time.perf_counter() - t0
    start = obs["particles"].copy()
    t0 = time.perf_counter()
    obs, _, _, _, info = env.step(np.asarray(action, dtype=np.float32))
    step_s = time.perf_counter() - t0
    np.savez(out, start=start, result=obs["particles"], step_s=step_s, sim_s=info["sim_seconds"],
             substeps=info["substeps"], build_s=build_s, unstable=info["unstable"])
    env.close()


# -- ManiSkill2 half (.venv-maniskill2) --------------------------------------------------------------
def _wrap_half_turn(a: float) -> float:
    """An angle into [-pi/2, pi/2): the two fingers are alike, so a yaw and yaw + pi are the same grip."""
    return (a + math.pi / 2) % math.pi - math.pi / 2


def run_maniskill2(action, out: Path, seed: int, max_steps_per_phase: int) -> None:
    import tempfile

    from deformnet_envs import maniskill2_levels as levels
    from deformnet_envs.backends import maniskill2 as ms2
    from deformnet_envs.backends import maniskill2_cpu

    ms2.require_maniskill2(check_device=False)
    maniskill2_cpu.apply_cpu_patches()
    p = physical(action)
    with tempfile.TemporaryDirectory() as tmp:
        levels.generate_pinch_levels(tmp, goals={"slab_x": levels.PINCH_GOALS["slab_x"]}, seed=seed)
        cls = ms2._adapted_class("Pinch", ms2._default_cameras("Pinch", 1, 64))
        t0 = time.perf_counter()
        env = cls(obs_mode="none", control_mode="pd_ee_delta_pose", reward_mode="dense", level_dir=tmp)
        env.reset(seed=seed, options={"level_file": "slab_x.h5"})
        build_s = time.perf_counter() - t0
    start = np.asarray(env.get_mpm_state()["x"], dtype=np.float32).copy()
    robot = env.agent.robot
    tcp = next(link for link in robot.get_links() if link.get_name() == "panda_hand_tcp")
    finger = env.agent.finger1_link
    base = robot.pose  # the Panda's root (-0.56, 0, 0), world-aligned
    g_lo, g_hi = -0.01, 0.06  # PandaPinchConfig's gripper target range per finger (metres)

    def gripper_action(gap: float) -> float:
        return float(np.clip(2.0 * (gap / 2 - g_lo) / (g_hi - g_lo) - 1.0, -1.0, 1.0))

    def closing_yaw() -> float:
        y = finger.pose.to_transformation_matrix()[:3, 1]
        return math.atan2(y[1], y[0])

    def gap() -> float:
        q = robot.get_qpos()
        return float(q[-1] + q[-2])

    times: list[float] = []
    log: list[dict] = []

    def step(target_p, target_yaw, grip: float):
        T = tcp.pose.to_transformation_matrix()
        R = T[:3, :3]
        dp_world = np.asarray(target_p) - T[:3, 3]
        dyaw = _wrap_half_turn(target_yaw - closing_yaw())
        dp_ee = R.T @ dp_world  # pd_ee_delta_pose takes its deltas in the ee frame
        drot_ee = R.T @ np.array([0.0, 0.0, dyaw])
        a = np.concatenate([np.clip(dp_ee / 0.1, -1, 1), np.clip(drot_ee / 0.1, -1, 1), [grip]]).astype(np.float32)
        t = time.perf_counter()
        _, _, _, _, info = env.step(a)
        times.append(time.perf_counter() - t)
        if info.get("crashed"):
            raise RuntimeError(f"ManiSkill2 crashed at control step {len(times)}")
        log.append({"tcp": T[:3, 3].tolist(), "yaw_err": dyaw, "gap": gap()})
        return float(np.linalg.norm(dp_world)), abs(dyaw)

    def phase(name, target_p, grip, pos_tol=0.002, yaw_tol=0.02, gap_target=None):
        for _ in range(max_steps_per_phase):
            dp, dy = step(target_p, p["r_z"], grip)
            gap_ok = gap_target is None or abs(gap() - gap_target) < 0.001
            if dp < pos_tol and dy < yaw_tol and gap_ok:
                return
        print(f"maniskill2: phase {name!r} stopped after {max_steps_per_phase} control steps "
              f"(position error {dp * 1000:.1f} mm, yaw error {math.degrees(dy):.1f} deg, gap {gap() * 1000:.1f} mm)")

    above = (p["x"], p["y"], p["z"] + 0.06)
    low = (p["x"], p["y"], p["z"])
    open_gap = g_hi * 2
    phase("open, turn and move above", above, gripper_action(open_gap), pos_tol=0.003)
    phase("lower", low, gripper_action(open_gap))
    gap_at_lower = gap()
    phase("close", low, gripper_action(p["d_g"]), gap_target=p["d_g"])
    gap_closed = gap()
    phase("open by 1 cm each", low, gripper_action(p["d_g"] + 0.02), gap_target=p["d_g"] + 0.02)
    phase("lift", above, gripper_action(p["d_g"] + 0.02), pos_tol=0.005)
    result = np.asarray(env.get_mpm_state()["x"], dtype=np.float32).copy()
    np.savez(out, start=start, result=result, step_s=np.asarray(times), build_s=build_s, gap_at_lower=gap_at_lower,
             gap_closed=gap_closed, base=np.asarray(base.p), log=json.dumps(log))
    env.close()


# -- driver (either venv) -----------------------------------------------------------------------------
def _half(python: str, which: str, action, out: Path, seed: int, extra: list[str]) -> None:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "envs"), str(ROOT)]))
    cmd = [python, __file__, "--half", which, "--npz", str(out), "--seed", str(seed),
           "--action", *map(str, action), *extra]
    print(f"$ {' '.join(cmd)}", flush=True)
    subprocess.run(cmd, check=True, env=env, cwd=ROOT)


def compare(genesis_npz: Path, maniskill2_npz: Path) -> dict:
    import torch

    from deformnet_rl.metrics import chamfer_distance

    g, m = np.load(genesis_npz), np.load(maniskill2_npz)
    cd = lambda a, b: float(chamfer_distance(torch.as_tensor(a), torch.as_tensor(b)))  # noqa: E731
    ms_steps = np.asarray(m["step_s"])
    return {
        "particles": {"genesis": int(g["start"].shape[0]), "maniskill2": int(m["start"].shape[0])},
        "cd_start_genesis_vs_maniskill2_mm": 1000 * cd(g["start"], m["start"]),
        "cd_result_genesis_vs_maniskill2_mm": 1000 * cd(g["result"], m["result"]),
        "cd_start_to_result_genesis_mm": 1000 * cd(g["start"], g["result"]),
        "cd_start_to_result_maniskill2_mm": 1000 * cd(m["start"], m["result"]),
        "genesis_step_s": float(g["step_s"]),
        "genesis_sim_s": float(g["sim_s"]),
        "genesis_substeps": int(g["substeps"]),
        "maniskill2_control_steps": int(ms_steps.size),
        "maniskill2_step_mean_s": float(ms_steps.mean()),
        "maniskill2_step_median_s": float(np.median(ms_steps)),
        "maniskill2_sequence_s": float(ms_steps.sum()),
        "maniskill2_gap_closed_mm": 1000 * float(m["gap_closed"]),
        "extent_genesis_result_m": (g["result"].max(0) - g["result"].min(0)).round(4).tolist(),
        "extent_maniskill2_result_m": (m["result"].max(0) - m["result"].min(0)).round(4).tolist(),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--action", type=float, nargs=5, default=list(DEFAULT_ACTION), metavar=("X", "Y", "Z", "R_Z", "D_G"))
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "cross_engine_pinch")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps-per-phase", type=int, default=40)
    ap.add_argument("--half", choices=("genesis", "maniskill2"), help=argparse.SUPPRESS)
    ap.add_argument("--npz", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if any(abs(a) > 1 for a in args.action):
        raise SystemExit(f"--action: expected five values in [-1, 1], got {args.action}")
    if args.half == "genesis":
        return run_genesis(args.action, args.npz, args.seed)
    if args.half == "maniskill2":
        return run_maniskill2(args.action, args.npz, args.seed, args.max_steps_per_phase)
    for python in (GENESIS_PYTHON, MANISKILL2_PYTHON):
        if not Path(python).exists():
            raise SystemExit(f"{python} not found: set DEFORMNET_GENESIS_PYTHON / DEFORMNET_MANISKILL2_PYTHON")
    args.out.mkdir(parents=True, exist_ok=True)
    g, m = args.out / "genesis.npz", args.out / "maniskill2.npz"
    _half(GENESIS_PYTHON, "genesis", args.action, g, args.seed, [])
    _half(MANISKILL2_PYTHON, "maniskill2", args.action, m, args.seed,
          ["--max-steps-per-phase", str(args.max_steps_per_phase)])
    report = {"action": args.action, "physical": physical(args.action), **compare(g, m),
              "loadavg": os.getloadavg()}
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

"""Quarter-turn augmentation of transitions (deformnet_rl.augmentation) and the tasks' rotated actions."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from deformnet_envs.tasks.pinch import PinchTask
from deformnet_rl.augmentation import quarter_turn_matrix, rotate_about_z


def _project(points, c2w, intrinsics):
    """Pixel coordinates and depth of world ``points (N, 3)`` in an OpenCV camera ``c2w (4, 4)``."""
    w2c = torch.linalg.inv(c2w)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    uvw = cam @ intrinsics.T
    return uvw[:, :2] / uvw[:, 2:], cam[:, 2]


def _transitions(n=3):
    g = torch.Generator().manual_seed(0)
    c2w = torch.eye(4).repeat(n, 2, 1, 1)
    c2w[..., :3, 3] = torch.tensor([0.3, 0.1, 0.25])
    return TensorDict({
        "point_cloud": torch.rand(n, 10, 6, generator=g), "particles": torch.rand(n, 7, 3, generator=g),
        "extrinsics": c2w, "rgb": torch.randint(0, 255, (n, 2, 4, 4, 3), dtype=torch.uint8, generator=g),
        "action": torch.rand(n, 5, generator=g) * 2 - 1,
        "next": {"point_cloud": torch.rand(n, 10, 6, generator=g), "reward": torch.rand(n, 1, generator=g)},
    }, [n])


def test_quarter_turns_are_exact_rotations():
    for k in range(4):
        r = quarter_turn_matrix(k, torch.float64)
        assert torch.equal(r @ r.T, torch.eye(3, dtype=torch.float64)) and float(torch.det(r)) == 1.0
    assert torch.equal(quarter_turn_matrix(1) @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]))
    assert torch.equal(quarter_turn_matrix(5), quarter_turn_matrix(1))


def test_rotate_about_z_turns_positions_and_poses_and_keeps_what_the_cameras_see():
    td = _transitions()
    out = rotate_about_z(td, 1, lambda a, k: -a)
    x, y = td["point_cloud"][..., 0], td["point_cloud"][..., 1]
    assert torch.allclose(out["point_cloud"][..., 0], -y) and torch.allclose(out["point_cloud"][..., 1], x)
    assert torch.equal(out["point_cloud"][..., 2:], td["point_cloud"][..., 2:])  # z and colours
    assert torch.allclose(out["next", "point_cloud"][..., :2], td["next", "point_cloud"][..., [1, 0]] * torch.tensor([-1.0, 1.0]))
    assert torch.equal(out["rgb"], td["rgb"]) and torch.equal(out["next", "reward"], td["next", "reward"])
    assert torch.equal(out["action"], -td["action"])
    # the turned camera sees the turned particles where the original camera saw the originals
    k = torch.tensor([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    uv0, z0 = _project(td["particles"][0], td["extrinsics"][0, 0], k)
    uv1, z1 = _project(out["particles"][0], out["extrinsics"][0, 0], k)
    assert torch.allclose(uv0, uv1, atol=1e-4) and torch.allclose(z0, z1, atol=1e-6)
    # four turns are the identity, and the input is not modified
    back = td
    for _ in range(4):
        back = rotate_about_z(back, 1, lambda a, k: a)
    assert torch.allclose(back["point_cloud"], td["point_cloud"], atol=1e-6)
    assert torch.allclose(back["extrinsics"], td["extrinsics"], atol=1e-6)
    assert torch.equal(rotate_about_z(td, 0, lambda a, k: a + 1)["action"], td["action"])


def test_rotate_about_z_rejects_entries_without_xyz_or_poses():
    with pytest.raises(ValueError, match="'particles' must hold xyz"):
        rotate_about_z(TensorDict({"particles": torch.zeros(2, 5, 2)}, [2]), 1, lambda a, k: a)
    with pytest.raises(ValueError, match=r"'extrinsics' must be \(\.\.\., 4, 4\) poses"):
        rotate_about_z(TensorDict({"extrinsics": torch.zeros(2, 3, 4)}, [2]), 1, lambda a, k: a)


def _assert_quarter_turns_form_a_group(task, action_dim: int):
    """Four quarter turns of any action in the box give it back, every turn stays in the box, and k turns are
    k single ones."""
    batch = np.random.default_rng(0).uniform(-1, 1, (50, action_dim)).astype(np.float32)
    four = batch
    for _ in range(4):
        four = task.rotated_action(four, 1)
        assert np.all(np.abs(four) <= 1.0)
    np.testing.assert_allclose(four, batch, atol=1e-6)
    for k in (2, 3):
        np.testing.assert_allclose(task.rotated_action(batch, k),
                                   task.rotated_action(task.rotated_action(batch, k - 1), 1), atol=1e-6)
    assert task.rotation_symmetric


def test_pinch_rotated_action_turns_the_centre_and_the_yaw():
    task = PinchTask.__new__(PinchTask)  # the action map needs no preset or simulator
    a = np.array([0.6, 0.2, -1.0, 0.3, -0.6], dtype=np.float32)
    b = task.rotated_action(a, 1)
    np.testing.assert_allclose(b, [-0.2, 0.6, -1.0, -0.7, -0.6], atol=1e-6)  # yaw 27 deg -> 117 = -63 deg
    assert b.dtype == np.float32
    # the physical gripper: centre turned by 90 degrees, closing axis turned by 90 (modulo 180) degrees
    p, q = task.to_physical(a), task.to_physical(b)
    assert np.allclose([q["x"], q["y"]], [-p["y"], p["x"]])
    assert np.isclose(np.cos(2 * (q["r_z"] - p["r_z"] - np.pi / 2)), 1.0)
    _assert_quarter_turns_form_a_group(task, 5)


@pytest.mark.parametrize("task_name", ["push", "pile"])
def test_push_and_pile_rotated_actions_turn_their_start_and_end_points(task_name):
    from deformnet_envs.tasks.pile import PileTask
    from deformnet_envs.tasks.push import PushTask

    cls = {"push": PushTask, "pile": PileTask}[task_name]
    task = cls.__new__(cls)  # the action map needs no preset or simulator
    a = np.array([0.6, 0.2, -0.4, 0.9] if task_name == "push" else [0.6, 0.2, -0.4], dtype=np.float32)
    b = task.rotated_action(a, 1)
    assert b.dtype == np.float32
    p, q = task.to_physical(a), task.to_physical(b)
    # every point of the primitive turns by 90 degrees about z, (x, y) -> (-y, x); Pile's sweep keeps its length
    points = [("x0", "y0"), ("x1", "y1")] if task_name == "push" else [("x0", "y0")]
    for x, y in points:
        assert np.allclose([q[x], q[y]], [-p[y], p[x]])
    if task_name == "pile":
        assert q["delta_d"] == pytest.approx(p["delta_d"])
    _assert_quarter_turns_form_a_group(task, a.size)


def test_tasks_without_the_symmetry_say_so():
    from deformnet_envs.tasks import rotation_symmetric_tasks
    from deformnet_envs.tasks.poke import PokeTask

    assert rotation_symmetric_tasks() == ["pinch", "push", "pile"]
    poke = PokeTask.__new__(PokeTask)
    assert not poke.rotation_symmetric
    with pytest.raises(NotImplementedError, match="task 'poke' declares no rotation symmetry"):
        poke.rotated_action(np.zeros(3), 1)


def test_turned_step_distances_refuses_a_task_without_the_symmetry_before_stepping():
    from deformnet_envs.tasks.poke import PokeTask
    from deformnet_rl.augmentation import turned_step_distances

    class Env:  # stands in for a simulator env: any reset or step is a failure
        task = PokeTask.__new__(PokeTask)

        def reset(self, **kwargs):
            raise AssertionError("stepped")

        step = reset

    with pytest.raises(ValueError, match="task 'poke' declares no rotation symmetry"):
        turned_step_distances(Env(), [0.0, 0.0])
    with pytest.raises(ValueError, match="the env has no task"):
        turned_step_distances(object(), [0.0, 0.0])

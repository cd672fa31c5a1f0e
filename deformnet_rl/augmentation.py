"""Symmetry augmentation of collected transitions: the scene turned by quarter turns about the world z axis.

For a task whose scene (material, tools, simulation domain, workspace, camera ring) is symmetric under
90-degree turns about z, a transition and its turned copy are equally valid: turning every position (point
clouds, particles, camera poses) and mapping the action by the task's :meth:`rotated_action` gives what the
turned action does to the turned start. Images stay as they are: turning the cameras with the scene leaves
what each camera sees unchanged. The start states of the tasks that declare the symmetry (Pinch's cube, Push's
towel, Pile's layer) are themselves symmetric, so every turned copy of a first step is one more first step from
the true start state: four times the data near the start for free.

No library provides this for TensorDict transitions with camera poses; the transform is a few exact
matrix products.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from tensordict import NestedKey, TensorDictBase

__all__ = ["POSITION_KEYS", "POSE_KEYS", "rotate_about_z", "quarter_turn_matrix", "turned_step_distances"]

# entries whose last dimension starts with world xyz (point clouds (..., N, 6), particles (..., P, 3))
POSITION_KEYS: tuple[NestedKey, ...] = ("point_cloud", "goal_point_cloud", "particles", "goal_particles",
                                        ("next", "point_cloud"), ("next", "particles"))
# camera-to-world poses (..., 4, 4)
POSE_KEYS: tuple[NestedKey, ...] = ("extrinsics", ("next", "extrinsics"))


def quarter_turn_matrix(quarter_turns: int, dtype=torch.float32) -> torch.Tensor:
    """The exact ``(3, 3)`` rotation by ``quarter_turns * 90`` degrees about z (counter-clockwise)."""
    c, s = ((1, 0), (0, 1), (-1, 0), (0, -1))[int(quarter_turns) % 4]
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=dtype)


def rotate_about_z(
    tensordict: TensorDictBase,
    quarter_turns: int,
    rotate_action: Callable[[torch.Tensor, int], torch.Tensor],
    *,
    action_key: NestedKey = "action",
    position_keys: Sequence[NestedKey] = POSITION_KEYS,
    pose_keys: Sequence[NestedKey] = POSE_KEYS,
) -> TensorDictBase:
    """A copy of ``tensordict`` with the scene turned by ``quarter_turns * 90`` degrees about world z.

    The xyz of every present ``position_keys`` entry and every ``pose_keys`` camera-to-world pose are
    turned (about the origin: the tasks' scenes are centred on the z axis), ``action_key`` is mapped by
    ``rotate_action(action, quarter_turns)``; everything else (images, depths, intrinsics, rewards,
    metrics, flags) is copied unchanged, since the task's cost is invariant under the joint turn.

    Args:
        tensordict: transitions of any batch shape.
        quarter_turns: number of 90-degree turns (any int; taken modulo 4).
        rotate_action: the task's action map, e.g. ``PinchTask.rotated_action`` wrapped for tensors.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"point_cloud": torch.tensor([[[1.0, 0.0, 0.5, 0.1, 0.2, 0.3]]]),
        ...                  "action": torch.zeros(1, 2)}, [1])
        >>> out = rotate_about_z(td, 1, lambda a, k: a + k)
        >>> out["point_cloud"][0, 0].tolist(), out["action"][0].tolist()
        ([0.0, 1.0, 0.5, 0.10000000149011612, 0.20000000298023224, 0.30000001192092896], [1.0, 1.0])
    """
    k = int(quarter_turns) % 4
    out = tensordict.clone()
    if k == 0:
        return out
    keys = set(tensordict.keys(True, True))
    for key in position_keys:
        if key in keys:
            value = out.get(key)
            if value.shape[-1] < 3:
                raise ValueError(f"rotate_about_z: {key!r} must hold xyz in its last dimension, got shape "
                                 f"{tuple(value.shape)}")
            rot = quarter_turn_matrix(k, value.dtype).to(value.device)
            value[..., :3] = value[..., :3] @ rot.T  # in place: ``out`` is a copy
    for key in pose_keys:
        if key in keys:
            pose = out.get(key)
            if pose.shape[-2:] != (4, 4):
                raise ValueError(f"rotate_about_z: {key!r} must be (..., 4, 4) poses, got {tuple(pose.shape)}")
            turn = torch.eye(4, dtype=pose.dtype, device=pose.device)
            turn[:3, :3] = quarter_turn_matrix(k, pose.dtype)
            out.set(key, turn @ pose)
    if action_key in keys:
        action = out.get(action_key)
        out.set(action_key, torch.as_tensor(rotate_action(action, k), dtype=action.dtype, device=action.device))
    return out


def turned_step_distances(env, action, *, seed: int = 0) -> dict[str, float]:
    """How well a task's ``rotated_action`` holds on its simulator: Chamfer distances (m) from one step.

    ``env`` is an unwrapped ``deformnet_envs`` env (``reset``/``step`` returning ``particles``, and ``task``);
    from ``env.reset(seed=seed)`` it steps ``action`` and, from the same start, ``task.rotated_action(action, 1)``.
    Returns ``floor`` (the start against itself turned: the particle-sampling floor), ``turned`` (the first result
    turned by 90 degrees against the second: near ``floor`` when the symmetry holds) and ``unturned`` (the two
    results as they are: several times ``floor`` for an action that moves the material off-centre). Check a new
    task's declaration with a few random actions before turning ``collect.rotation_augmentation`` on for it.

    Raises:
        ValueError: ``env`` has no ``task``, or its task declares no rotation symmetry (before any step).
    """
    from deformnet_rl.metrics import chamfer_distance

    task = getattr(env, "task", None)
    if task is None or not getattr(task, "rotation_symmetric", False):
        name = getattr(task, "name", None)
        raise ValueError(f"turned_step_distances: {'the env has no task' if task is None else f'task {name!r}'} "
                         "declares no rotation symmetry (no rotated_action); nothing was stepped")

    def cd(a, b) -> float:
        return float(chamfer_distance(torch.as_tensor(a), torch.as_tensor(b)))

    action = np.asarray(action, dtype=np.float32)
    turn = quarter_turn_matrix(1, torch.float64).numpy()
    start, _ = env.reset(seed=seed)
    after, *_ = env.step(action)
    env.reset(seed=seed)
    turned, *_ = env.step(task.rotated_action(action, 1))
    return {"floor": cd(start["particles"] @ turn.T, start["particles"]),
            "turned": cd(after["particles"] @ turn.T, turned["particles"]),
            "unturned": cd(after["particles"], turned["particles"])}

"""Simulator-free checks of the task descriptions: specs, action maps, regions and scripts."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from deformnet_envs.backends.base import ClothSpec, MaterialSpec
from deformnet_envs.tasks.base import PRESETS
from deformnet_envs.tasks.grains import along, yaw_towards
from deformnet_envs.tasks.pile import PileTask
from deformnet_envs.tasks.pinch import PinchTask
from deformnet_envs.tasks.poke import PokeTask
from deformnet_envs.tasks.push import PushTask
from deformnet_envs.tasks.transport import DiscRegion, TransportTask
from deformnet_envs.tasks.write import WriteTask

TASKS = [PinchTask, PokeTask, WriteTask, PushTask, PileTask, TransportTask]


@pytest.mark.parametrize("task_cls", TASKS)
def test_goal_scripts_are_in_range_and_split(task_cls):
    task = task_cls(PRESETS["cpu"])
    scripts = task.goal_scripts()
    assert len(scripts) == 6 and set(task.test_goals) <= set(scripts)
    assert len(task.split("train")) == 4 and len(task.split("test")) == 2
    for name, script in scripts.items():
        a = np.asarray(script)
        assert a.ndim == 2 and a.shape[1] == task.action_dim, name
        assert np.abs(a).max() <= 1.0, name
        assert len(script) <= task.max_steps, name


def test_material_and_cloth_specs_reject_bad_values():
    with pytest.raises(ValueError, match="MaterialSpec.kind"):
        MaterialSpec(size=(0.01, 0.01, 0.01), kind="water")
    with pytest.raises(ValueError, match="resolution >= 2"):
        ClothSpec(size=0.1, resolution=1)
    with pytest.raises(ValueError, match="floor_grip"):
        ClothSpec(size=0.1, floor_grip=1.5)


def test_disc_region_signed_distance():
    region = DiscRegion((0.02, -0.01), 0.03)
    pts = torch.tensor([[0.02, -0.01, 0.0], [0.02, 0.05, 0.3], [0.05, -0.01, 0.01]], dtype=torch.float64)
    # Centre: -r; 6 cm away in y (any height): 3 cm outside; on the rim: 0.
    torch.testing.assert_close(region(pts), torch.tensor([-0.03, 0.03, 0.0], dtype=torch.float64))
    batched = region(pts.expand(2, 3, 3))
    assert batched.shape == (2, 3)


def test_pile_board_faces_the_centre_and_moves_delta_d():
    task = PileTask(PRESETS["cpu"])
    p = task.to_physical(np.array([1.0, -1.0, 0.0]))
    assert p == pytest.approx({"x0": 0.08, "y0": -0.08, "delta_d": 0.03})
    yaw = yaw_towards((p["x0"], p["y0"]), (0.0, 0.0))
    assert yaw == pytest.approx(math.radians(135.0))
    np.testing.assert_allclose(along(yaw), [-math.sqrt(0.5), math.sqrt(0.5)], atol=1e-12)
    assert yaw_towards((0.0, 0.0), (0.0, 0.0)) == 0.0  # at the centre itself: +x
    assert task.to_physical(np.array([0.0, 0.0, -1.0]))["delta_d"] == 0.0


def test_push_and_transport_action_maps():
    push = PushTask(PRESETS["cpu"]).to_physical(np.array([-1.0, 0.5, 1.0, 0.0]))
    assert push == pytest.approx({"x0": -0.08, "y0": 0.04, "x1": 0.08, "y1": 0.0})
    tr = TransportTask(PRESETS["cpu"]).to_physical(np.array([1.0, 0.0, -1.0, 0.5]))
    assert tr == pytest.approx({"x0": 0.09, "y0": 0.0, "x1": -0.09, "y1": 0.045})


def test_non_region_tasks_have_no_goal_region():
    with pytest.raises(NotImplementedError, match="no target regions"):
        PushTask(PRESETS["cpu"]).goal_region("shift_x")

"""DeformNet task suite: goal-conditioned deformable manipulation as gymnasium envs on simulator backends.

Importing the package registers ``DeformNet/Pinch-v0``, ``DeformNet/Poke-v0``, ``DeformNet/Write-v0``,
``DeformNet/Push-v0``, ``DeformNet/Pile-v0`` and ``DeformNet/Transport-v0`` (Genesis: MPM plasticine and
sand, PBD cloth; ``gs.cpu`` by default). Keyword arguments of ``gymnasium.make`` go to
:class:`deformnet_envs.env.DeformableEnv` (``preset``, ``num_views``, ``resolution``,
``randomize_lighting``, ``goal_split``, ``max_steps``, ``device``).

It also registers ``DeformNet/ManiSkill2-Pinch-v0`` and ``DeformNet/ManiSkill2-Write-v0``:
:class:`deformnet_envs.backends.maniskill2.ManiSkill2Env` (mani-skill2 0.5.3, in its own venv:
``bash scripts/maniskill2_venv.sh``); ``gymnasium.make`` needs ``level_dir=`` there.

Examples:
    >>> import gymnasium as gym
    >>> import deformnet_envs
    >>> "DeformNet/Pinch-v0" in gym.registry
    True
"""
from __future__ import annotations

import gymnasium as gym

from deformnet_envs.tasks import TASK_CLASSES

__all__ = ["TASKS", "make_pile", "make_pinch", "make_poke", "make_push", "make_transport", "make_write"]


def _factory(task_path: str):
    def make(**kwargs):
        import importlib

        from deformnet_envs.env import DeformableEnv

        module, cls = task_path.rsplit(":", 1)
        return DeformableEnv(getattr(importlib.import_module(module), cls), **kwargs)

    return make


make_pinch = _factory(TASK_CLASSES["pinch"])
make_poke = _factory(TASK_CLASSES["poke"])
make_write = _factory(TASK_CLASSES["write"])
make_push = _factory(TASK_CLASSES["push"])
make_pile = _factory(TASK_CLASSES["pile"])
make_transport = _factory(TASK_CLASSES["transport"])

TASKS = {
    "Pinch": make_pinch, "Poke": make_poke, "Write": make_write,
    "Push": make_push, "Pile": make_pile, "Transport": make_transport,
}

for _name, _make in TASKS.items():
    if f"DeformNet/{_name}-v0" not in gym.registry:
        # Truncation is the env's own (task max_steps); no TimeLimit wrapper on top.
        gym.register(id=f"DeformNet/{_name}-v0", entry_point=_make)

# mani-skill2 0.5.3's soft-body tasks (own venv); registering imports nothing of mani-skill2.
for _task in ("Pinch", "Write"):
    if f"DeformNet/ManiSkill2-{_task}-v0" not in gym.registry:
        gym.register(id=f"DeformNet/ManiSkill2-{_task}-v0",
                     entry_point="deformnet_envs.backends.maniskill2:ManiSkill2Env", kwargs={"task": _task})

# An analytic, simulator-free task with the same contract, for tests and quick pipeline checks.
if "DeformNet/SyntheticPoke-v0" not in gym.registry:
    gym.register(id="DeformNet/SyntheticPoke-v0", entry_point="deformnet_envs.synthetic_poke:SyntheticPokeEnv")

"""Deformable tasks: scene, normalised primitive action space, scripted goals and cost."""

_TASK_CLASSES = {"pinch": "pinch:PinchTask", "poke": "poke:PokeTask", "write": "write:WriteTask",
                 "push": "push:PushTask", "pile": "pile:PileTask", "transport": "transport:TransportTask"}


def rotation_symmetric_tasks() -> list[str]:
    """Names of the tasks whose scene is symmetric under quarter turns about z (``rotated_action``)."""
    import importlib

    from deformnet_envs.tasks.base import DeformableTask

    names = []
    for name, path in _TASK_CLASSES.items():
        module, cls = path.split(":")
        task_cls = getattr(importlib.import_module(f"deformnet_envs.tasks.{module}"), cls)
        if task_cls.rotated_action is not DeformableTask.rotated_action:
            names.append(name)
    return names

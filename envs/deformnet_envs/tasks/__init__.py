"""Deformable tasks: scene, normalised primitive action space, scripted goals and cost."""

# task name -> "module:class" of its DeformableTask (imported on use: the modules need the simulator's deps)
TASK_CLASSES = {name: f"deformnet_envs.tasks.{name}:{cls}" for name, cls in (
    ("pinch", "PinchTask"), ("poke", "PokeTask"), ("write", "WriteTask"), ("push", "PushTask"),
    ("pile", "PileTask"), ("transport", "TransportTask"))}


def rotation_symmetric_tasks() -> list[str]:
    """Names of the tasks whose scene is symmetric under quarter turns about z (``rotated_action``)."""
    import importlib

    from deformnet_envs.tasks.base import declares_rotation_symmetry

    names = []
    for name, path in TASK_CLASSES.items():
        module, cls = path.split(":")
        if declares_rotation_symmetry(getattr(importlib.import_module(module), cls)):
            names.append(name)
    return names

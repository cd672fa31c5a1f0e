"""Deformable tasks: scene, normalised primitive action space, scripted goals and cost."""

"""Recipes: one command trains and evaluates DeformNet on a task (TorchRL sota-implementations style)."""

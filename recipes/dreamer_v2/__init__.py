"""Dreamer-V2 baseline recipe."""

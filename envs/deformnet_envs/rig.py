"""Camera rings and lighting draws shared by the tasks."""
from __future__ import annotations

import math

import numpy as np

from deformnet_envs.backends.base import CameraSpec, LightSpec

__all__ = ["camera_ring", "random_lights"]


def camera_ring(
    num_views: int,
    resolution: int,
    target: tuple[float, float, float],
    radius: float,
    elevation_deg: float = 40.0,
    fov_y: float = 30.0,
    azimuth_offset_deg: float = 45.0,
) -> tuple[CameraSpec, ...]:
    """``num_views`` square cameras evenly spaced on a ring around ``target``, all looking at it.

    Args:
        num_views: V >= 1 (the paper uses 8).
        resolution: image side, pixels (the paper's point clouds use 256).
        target: ``(3,)`` look-at point, metres.
        radius: distance from ``target`` to every camera, metres.
        elevation_deg: angle above the horizontal plane through ``target``.
        fov_y: vertical field of view, degrees.
        azimuth_offset_deg: azimuth of the first camera from +x; the default keeps the views off the
            x axis, along which the pinch fingers close.

    Returns:
        V camera specs, the first at ``azimuth_offset_deg``, then counter-clockwise.
    """
    if int(num_views) < 1:
        raise ValueError(f"num_views: expected >= 1, got {num_views}")
    if int(resolution) < 8:
        raise ValueError(f"resolution: expected >= 8 pixels, got {resolution}")
    el = math.radians(elevation_deg)
    cams = []
    for i in range(int(num_views)):
        az = math.radians(azimuth_offset_deg) + 2 * math.pi * i / int(num_views)
        eye = (
            target[0] + radius * math.cos(el) * math.cos(az),
            target[1] + radius * math.cos(el) * math.sin(az),
            target[2] + radius * math.sin(el),
        )
        cams.append(CameraSpec(eye=eye, target=tuple(target), fov_y=fov_y, width=int(resolution), height=int(resolution)))
    return tuple(cams)


def random_lights(rng: np.random.Generator, count: int = 1) -> tuple[LightSpec, ...]:
    """Directional lights with a random direction (from above), tint and intensity.

    Direction: azimuth uniform in ``[0, 2 pi)``, elevation uniform in ``[30, 80]`` degrees above the
    horizon; color: each channel uniform in ``[0.7, 1.0]``; intensity uniform in ``[2.5, 7.5]`` (the
    default light is white, intensity 5, from ``(1, 1, 1)``).
    """
    lights = []
    for _ in range(count):
        az = rng.uniform(0.0, 2 * math.pi)
        el = math.radians(rng.uniform(30.0, 80.0))
        direction = (-math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), -math.sin(el))
        color = tuple(float(c) for c in rng.uniform(0.7, 1.0, size=3))
        lights.append(LightSpec(direction=direction, color=color, intensity=float(rng.uniform(2.5, 7.5))))
    return tuple(lights)

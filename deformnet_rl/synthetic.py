"""Analytic multi-view RGB-D scenes rendered by exact ray casting.

A scene is a list of spheres and axis-aligned boxes. :func:`render_rgbd` casts one ray through every pixel
centre of every camera (OpenCV pinhole, camera-to-world extrinsics, see :mod:`deformnet_rl.cameras`),
keeps the nearest hit over all shapes and shades it with a Lambertian model, so that the images carry exact
depth (camera-frame z) and known colors. :func:`surface_distance`, :func:`signed_distance` and
:func:`sample_surface` give the ground truth the images are compared against: fusion tests check fused
points against the true surface, the NeRF work trains on these views, and the quickstart uses them when no
simulator is installed.

Everything is plain torch, batched over views and computed in float64 internally so that the analytic
depth is exact to float32 precision.

Examples:
    >>> from deformnet_rl.synthetic import Box, Sphere, render_rgbd, ring_cameras, surface_distance
    >>> shapes = [Sphere((0.0, 0.0, 0.05), 0.05, (0.9, 0.2, 0.1)), Box((0.0, 0.0, -0.01), (0.2, 0.2, 0.01), (0.5, 0.5, 0.5))]
    >>> K, T = ring_cameras(num_views=4, image_width=32, image_height=24)
    >>> K.shape, T.shape
    (torch.Size([4, 3, 3]), torch.Size([4, 4, 4]))
    >>> out = render_rgbd(shapes, K, T, image_height=24, image_width=32)
    >>> out["rgb"].shape, out["rgb"].dtype, out["depth"].shape, out["mask"].shape
    (torch.Size([4, 24, 32, 3]), torch.uint8, torch.Size([4, 24, 32, 1]), torch.Size([4, 24, 32]))
    >>> round(float(surface_distance(shapes, torch.tensor([[0.0, 0.0, 0.1]]))[0]), 6)  # top of the sphere
    0.0
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from deformnet_rl._validation import as_float_tensor, check_finite, check_last_dim
from deformnet_rl.cameras import (
    camera_rays,
    intrinsics_from_fov,
    look_at,
    validate_extrinsics,
    validate_intrinsics,
)

__all__ = [
    "Sphere",
    "Box",
    "Light",
    "ring_cameras",
    "render_rgbd",
    "surface_distance",
    "signed_distance",
    "sample_surface",
]

# Rays must leave the camera by this much (metres) before a hit counts, so that a camera sitting exactly on
# a surface does not see it at depth 0 (0 marks "no hit" in the depth image).
_MIN_HIT = 1e-9


def _triple(value, name: str) -> tuple[float, float, float]:
    if type(value) is tuple and len(value) == 3 and all(type(x) is float for x in value):
        # fast path for the common case (a scene of hundreds of particle spheres is rebuilt every frame):
        # the same checks as below without a tensor round trip
        if not all(math.isfinite(x) for x in value):
            raise ValueError(f"{name}: non-finite entries (NaN/inf) in {list(value)}")
        return value
    t = as_float_tensor(value, name).to(torch.float64)
    if t.shape != (3,):
        raise ValueError(f"{name}: expected 3 values, got shape {tuple(t.shape)}")
    check_finite(t, name)
    return tuple(float(x) for x in t)


def _color(value, name: str) -> tuple[float, float, float]:
    c = _triple(value, name)
    if min(c) < 0.0 or max(c) > 1.0:
        raise ValueError(f"{name}: RGB values must lie in [0, 1], got {c}")
    return c


@dataclass
class Sphere:
    """A solid sphere.

    Attributes:
        center: ``(3,)`` world position in metres.
        radius: positive, metres.
        color: ``(3,)`` RGB albedo in [0, 1].
    """

    center: Sequence[float]
    radius: float
    color: Sequence[float] = (0.8, 0.8, 0.8)

    def __post_init__(self):
        self.center = _triple(self.center, "Sphere.center")
        self.radius = float(self.radius)
        if not (math.isfinite(self.radius) and self.radius > 0.0):
            raise ValueError(f"Sphere.radius: expected a positive finite number, got {self.radius}")
        self.color = _color(self.color, "Sphere.color")

    @property
    def area(self) -> float:
        return 4.0 * math.pi * self.radius**2


@dataclass
class Box:
    """A solid axis-aligned box.

    Attributes:
        center: ``(3,)`` world position in metres.
        half_extents: ``(3,)`` positive half side lengths in metres.
        color: ``(3,)`` RGB albedo in [0, 1].
    """

    center: Sequence[float]
    half_extents: Sequence[float]
    color: Sequence[float] = (0.8, 0.8, 0.8)

    def __post_init__(self):
        self.center = _triple(self.center, "Box.center")
        self.half_extents = _triple(self.half_extents, "Box.half_extents")
        if min(self.half_extents) <= 0.0:
            raise ValueError(f"Box.half_extents: expected positive values, got {self.half_extents}")
        self.color = _color(self.color, "Box.color")

    @property
    def area(self) -> float:
        hx, hy, hz = self.half_extents
        return 8.0 * (hx * hy + hy * hz + hx * hz)


@dataclass
class Light:
    """A directional light with an ambient term.

    Attributes:
        direction: ``(3,)`` world direction *towards* the light (normalised internally).
        color: ``(3,)`` RGB in [0, 1].
        intensity: scale of the diffuse term, >= 0.
        ambient: ambient fraction, >= 0.
    """

    direction: Sequence[float] = (0.3, 0.2, 1.0)
    color: Sequence[float] = (1.0, 1.0, 1.0)
    intensity: float = 1.0
    ambient: float = 0.25

    def __post_init__(self):
        self.direction = _triple(self.direction, "Light.direction")
        if math.hypot(*self.direction) < 1e-12:
            raise ValueError("Light.direction: expected a non-zero vector, got (0, 0, 0)")
        self.color = _color(self.color, "Light.color")
        self.intensity = float(self.intensity)
        self.ambient = float(self.ambient)
        for name, v in (("Light.intensity", self.intensity), ("Light.ambient", self.ambient)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {v}")


def _as_shape_list(shapes) -> list:
    if isinstance(shapes, (Sphere, Box)):
        shapes = [shapes]
    shapes = list(shapes)
    if not shapes:
        raise ValueError("shapes: expected at least one Sphere or Box, got an empty sequence")
    for i, s in enumerate(shapes):
        if not isinstance(s, (Sphere, Box)):
            raise TypeError(f"shapes[{i}]: expected a Sphere or a Box, got {type(s).__name__}")
    return shapes


def ring_cameras(
    num_views: int = 4,
    radius: float = 0.5,
    height: float = 0.35,
    target=(0.0, 0.0, 0.0),
    image_width: int = 64,
    image_height: int = 64,
    fov_y: float = 0.8,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cameras evenly spaced on a horizontal ring around a z-up ``target``, all looking at it.

    Camera ``k`` sits at ``target + (radius cos(2 pi k / V), radius sin(2 pi k / V), height)``; world +z
    appears upward in every image.

    Args:
        num_views: number of cameras ``V`` (>= 1).
        radius: ring radius in metres (> 0).
        height: ring height above the target in metres.
        target: ``(3,)`` the point every camera looks at.
        image_width, image_height: image size in pixels.
        fov_y: vertical field of view in radians.

    Returns:
        ``(intrinsics (V, 3, 3), extrinsics (V, 4, 4) camera-to-world)``, float32.

    Examples:
        >>> K, T = ring_cameras(num_views=8, image_width=256, image_height=256)
        >>> K.shape, T.shape
        (torch.Size([8, 3, 3]), torch.Size([8, 4, 4]))
    """
    if int(num_views) != num_views or num_views < 1:
        raise ValueError(f"num_views: expected a positive integer, got {num_views}")
    if not radius > 0:
        raise ValueError(f"radius: expected a positive ring radius in metres, got {radius}")
    num_views = int(num_views)
    target_t = torch.tensor(_triple(target, "target"), dtype=torch.float64)
    angles = torch.arange(num_views, dtype=torch.float64) * (2.0 * math.pi / num_views)
    eyes = torch.stack(
        [
            target_t[0] + radius * torch.cos(angles),
            target_t[1] + radius * torch.sin(angles),
            torch.full_like(angles, float(target_t[2] + height)),
        ],
        dim=-1,
    )
    extrinsics = look_at(eyes, target_t.expand_as(eyes), up=(0.0, 0.0, 1.0)).to(torch.float32)
    K = intrinsics_from_fov(fov_y, image_width, image_height)
    return K.expand(num_views, 3, 3).clone(), extrinsics


def _ray_sphere(o: torch.Tensor, d: torch.Tensor, s: Sphere) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest ray parameter ``t > 0`` of ``o + t d`` on the sphere (inf when missed) and outward normals."""
    c = o.new_tensor(s.center)
    oc = o - c
    a = (d * d).sum(-1)
    b = (d * oc).sum(-1)  # half of the usual b
    cc = (oc * oc).sum(-1) - s.radius**2
    disc = b * b - a * cc
    hit = disc >= 0
    sq = torch.sqrt(disc.clamp_min(0.0))
    t_near = (-b - sq) / a
    t_far = (-b + sq) / a
    # From inside the sphere the near root is behind the camera; the far one is the visible wall.
    t = torch.where(t_near > _MIN_HIT, t_near, t_far)
    t = torch.where(hit & (t > _MIN_HIT), t, torch.full_like(t, math.inf))
    p = o + t.clamp(max=1e30)[..., None] * d
    n = (p - c) / s.radius
    return t, n


def _ray_box(o: torch.Tensor, d: torch.Tensor, s: Box) -> tuple[torch.Tensor, torch.Tensor]:
    """Slab-method intersection with an axis-aligned box: ``(t (...,), outward normals (..., 3))``."""
    c = o.new_tensor(s.center)
    h = o.new_tensor(s.half_extents)
    # A zero direction component would give 0/0 for a ray starting on a slab plane; a tiny same-sign
    # value keeps the slab test exact for every ray that is not on the plane.
    d_safe = torch.where(d.abs() < 1e-300, torch.full_like(d, 1e-300), d)
    inv = 1.0 / d_safe
    t1 = (c - h - o) * inv
    t2 = (c + h - o) * inv
    t_enter = torch.minimum(t1, t2).amax(-1)
    t_exit = torch.maximum(t1, t2).amin(-1)
    t = torch.where(t_enter > _MIN_HIT, t_enter, t_exit)
    hit = (t_exit >= t_enter) & (t > _MIN_HIT)
    t = torch.where(hit, t, torch.full_like(t, math.inf))
    p = o + t.clamp(max=1e30)[..., None] * d
    q = (p - c) / h  # +-1 on the face that was hit
    axis = q.abs().argmax(-1, keepdim=True)
    n = torch.zeros_like(p).scatter_(-1, axis, torch.sign(q.gather(-1, axis)))
    return t, n


def _ray_spheres(o: torch.Tensor, d: torch.Tensor, spheres: list, chunk: int = 1024):
    """Nearest hit over many spheres at once: ``(t (...,), normals (..., 3), colors (..., 3))``.

    Same maths as :func:`_ray_sphere`, vectorised over ``chunk`` spheres at a time, with the ray-sphere
    products ``d . (o - c)`` and ``|o - c|^2`` expanded into matrix products (``d . o - d @ c^T``,
    ``|o|^2 - 2 o @ c^T + |c|^2``) so that no ``(rays, spheres, 3)`` tensor is built: a scene of a few
    hundred particle spheres then costs a few matrix products instead of one Python iteration per sphere.
    In float64 the expansion loses nothing that matters at these scales (|o|^2 ~ 1e-2, r^2 ~ 1e-5).
    """
    shape = o.shape[:-1]
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    best_t = torch.full(o.shape[:-1], math.inf, dtype=o.dtype, device=o.device)
    best_n = torch.zeros_like(o)
    best_c = torch.zeros_like(o)
    a = (d * d).sum(-1)[:, None]
    do = (d * o).sum(-1)[:, None]
    oo = (o * o).sum(-1)[:, None]
    centers = o.new_tensor([s.center for s in spheres])  # (S, 3)
    radii = o.new_tensor([s.radius for s in spheres])  # (S,)
    colors = o.new_tensor([s.color for s in spheres])  # (S, 3)
    for start in range(0, len(spheres), chunk):
        c, r, colors_c = centers[start:start + chunk], radii[start:start + chunk], colors[start:start + chunk]
        b = do - d @ c.T  # (N, S): d . (o - c)
        cc = oo - 2.0 * (o @ c.T) + ((c * c).sum(-1) - r**2)  # |o - c|^2 - r^2
        disc = b * b - a * cc
        sq = torch.sqrt(disc.clamp_min(0.0))
        t_near, t_far = (-b - sq) / a, (-b + sq) / a
        t = torch.where(t_near > _MIN_HIT, t_near, t_far)
        t = torch.where((disc >= 0) & (t > _MIN_HIT), t, torch.full_like(t, math.inf))
        t_min, idx = t.min(-1)
        closer = t_min < best_t
        p = o + t_min.clamp(max=1e30)[..., None] * d
        n = (p - c[idx]) / r[idx][..., None]
        best_t = torch.where(closer, t_min, best_t)
        best_n = torch.where(closer[..., None], n, best_n)
        best_c = torch.where(closer[..., None], colors_c[idx], best_c)
    return best_t.reshape(shape), best_n.reshape(*shape, 3), best_c.reshape(*shape, 3)


def _intersect(shapes, o, d) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nearest hit over all shapes: ``(t (...,), normals (..., 3), colors (..., 3))``; t = inf on a miss."""
    spheres = [s for s in shapes if isinstance(s, Sphere)]
    if len(spheres) > 1:
        best_t, best_n, best_c = _ray_spheres(o, d, spheres)
        shapes = [s for s in shapes if not isinstance(s, Sphere)]
    else:
        best_t = torch.full(o.shape[:-1], math.inf, dtype=o.dtype, device=o.device)
        best_n = torch.zeros_like(o)
        best_c = torch.zeros_like(o)
    for s in shapes:
        t, n = _ray_sphere(o, d, s) if isinstance(s, Sphere) else _ray_box(o, d, s)
        closer = t < best_t
        best_t = torch.where(closer, t, best_t)
        best_n = torch.where(closer[..., None], n, best_n)
        best_c = torch.where(closer[..., None], o.new_tensor(s.color), best_c)
    return best_t, best_n, best_c


def render_rgbd(
    shapes,
    intrinsics,
    extrinsics,
    image_height: int,
    image_width: int,
    light: Light | None = None,
    background=(0.0, 0.0, 0.0),
) -> dict[str, torch.Tensor]:
    """Render color and depth images of spheres and boxes by exact ray casting.

    One ray per pixel centre; the nearest hit over all shapes wins (so occlusion between shapes is exact).
    Shading is Lambertian: ``color * (ambient + intensity * max(0, n . l)) * light.color``, clipped to
    [0, 1] and rounded to uint8. The depth of a pixel is the camera-frame z of its hit point (not the
    distance along the ray), exactly what :func:`deformnet_rl.cameras.unproject_depth` inverts.

    Args:
        shapes: a :class:`Sphere`, a :class:`Box` or a sequence of them.
        intrinsics: ``(V, 3, 3)`` (or ``(3, 3)``, shared by all views).
        extrinsics: ``(V, 4, 4)`` camera-to-world.
        image_height, image_width: image size in pixels.
        light: the :class:`Light`; ``Light()`` when None.
        background: ``(3,)`` RGB in [0, 1] of pixels whose ray hits nothing.

    Returns:
        ``dict(rgb=(V, H, W, 3) uint8, depth=(V, H, W, 1) float32 metres with 0 where no hit,
        mask=(V, H, W) bool hit mask)``.

    Examples:
        >>> K, T = ring_cameras(num_views=2, image_width=16, image_height=16)
        >>> out = render_rgbd(Sphere((0, 0, 0), 0.1, (1.0, 0.0, 0.0)), K, T, 16, 16)
        >>> bool(out["mask"][:, 8, 8].all()), out["depth"][0, 8, 8, 0] > 0
        (True, tensor(True))
    """
    shapes = _as_shape_list(shapes)
    light = Light() if light is None else light
    if not isinstance(light, Light):
        raise TypeError(f"light: expected a Light, got {type(light).__name__}")
    bg = _color(background, "background")
    for name, v in (("image_height", image_height), ("image_width", image_width)):
        if int(v) != v or v < 1:
            raise ValueError(f"{name}: expected a positive integer, got {v}")
    K = validate_intrinsics(intrinsics).to(torch.float64)
    T = validate_extrinsics(extrinsics).to(torch.float64)
    if T.ndim == 2:
        T = T[None]
    if K.ndim == 2:
        K = K.expand(*T.shape[:-2], 3, 3)
    if K.shape[:-2] != T.shape[:-2]:
        raise ValueError(
            f"intrinsics {tuple(K.shape)} and extrinsics {tuple(T.shape)} disagree on the number of views"
        )
    # Directions with camera-frame z = 1 make the ray parameter equal to the depth.
    o, d = camera_rays(K, T, int(image_height), int(image_width), normalize=False)
    t, n, albedo = _intersect(shapes, o, d)
    mask = torch.isfinite(t)
    l_dir = torch.tensor(light.direction, dtype=torch.float64)
    l_dir = l_dir / l_dir.norm()
    lambert = (n * l_dir).sum(-1).clamp_min(0.0)
    shade = light.ambient + light.intensity * lambert
    color = (albedo * shade[..., None] * torch.tensor(light.color, dtype=torch.float64)).clamp(0.0, 1.0)
    color = torch.where(mask[..., None], color, torch.tensor(bg, dtype=torch.float64))
    rgb = torch.round(color * 255.0).to(torch.uint8)
    depth = torch.where(mask, t, torch.zeros_like(t)).to(torch.float32)[..., None]
    return {"rgb": rgb, "depth": depth, "mask": mask}


def _check_points(points) -> torch.Tensor:
    p = as_float_tensor(points, "points")
    check_last_dim(p, 3, "points", "xyz")
    check_finite(p, "points")
    return p


def _sdf(s, p: torch.Tensor) -> torch.Tensor:
    """Signed distance of points ``(..., 3)`` to one solid shape (negative inside)."""
    c = p.new_tensor(s.center)
    if isinstance(s, Sphere):
        return (p - c).norm(dim=-1) - s.radius
    q = (p - c).abs() - p.new_tensor(s.half_extents)
    outside = q.clamp_min(0.0).norm(dim=-1)
    inside = q.amax(-1).clamp_max(0.0)
    return outside + inside


def signed_distance(shapes, points) -> torch.Tensor:
    """Signed distance ``(...,)`` of points ``(..., 3)`` to the union of the solid shapes (negative inside).

    Exact outside the union and on its boundary; inside overlapping shapes it is the usual min-of-SDFs
    bound. Usable as the callable target of ``deformnet_rl.metrics.d2cd``.
    """
    shapes = _as_shape_list(shapes)
    p = _check_points(points)
    return torch.stack([_sdf(s, p.double()) for s in shapes], 0).amin(0).to(p.dtype)


def surface_distance(shapes, points) -> torch.Tensor:
    """Unsigned distance ``(N,)`` of points ``(N, 3)`` to the union of the shapes' surfaces.

    ``min_i |sdf_i(p)|``: the distance to the nearest surface of any shape, exact for spheres and boxes.

    Examples:
        >>> d = surface_distance([Box((0, 0, 0), (0.1, 0.1, 0.1))], torch.tensor([[0.0, 0.0, 0.3]]))
        >>> round(float(d[0]), 6)
        0.2
    """
    shapes = _as_shape_list(shapes)
    p = _check_points(points)
    return torch.stack([_sdf(s, p.double()).abs() for s in shapes], 0).amin(0).to(p.dtype)


def _sample_one(s, n: int, g: torch.Generator) -> torch.Tensor:
    if isinstance(s, Sphere):
        v = torch.randn(n, 3, generator=g, dtype=torch.float64)
        v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return torch.tensor(s.center, dtype=torch.float64) + s.radius * v
    h = torch.tensor(s.half_extents, dtype=torch.float64)
    # Face pairs normal to x, y, z have areas proportional to hy*hz, hx*hz, hx*hy.
    face_area = torch.stack([h[1] * h[2], h[0] * h[2], h[0] * h[1]])
    axis = torch.multinomial(face_area, n, replacement=True, generator=g)
    q = torch.rand(n, 3, generator=g, dtype=torch.float64) * 2.0 - 1.0
    sign = torch.randint(0, 2, (n,), generator=g, dtype=torch.float64) * 2.0 - 1.0
    q[torch.arange(n), axis] = sign
    return torch.tensor(s.center, dtype=torch.float64) + q * h


def sample_surface(shapes, num_points: int, seed: int = 0) -> torch.Tensor:
    """Uniform samples ``(num_points, 3)`` float32 on the outer surface of the union of the shapes.

    Each shape's surface is sampled in proportion to its area; points that fall inside another shape
    (buried parts of overlapping surfaces, which no camera can see) are rejected and redrawn, so every
    sample is on the boundary of the union and ``surface_distance`` of it is 0.

    Args:
        shapes: a :class:`Sphere`, a :class:`Box` or a sequence of them.
        num_points: number of samples (>= 1).
        seed: seed of the private generator; the result depends only on the shapes and the seed.

    Raises:
        ValueError: when the union has (almost) no exposed surface, e.g. every shape is buried in another.

    Examples:
        >>> pts = sample_surface([Sphere((0, 0, 0), 0.5)], 100)
        >>> pts.shape, bool(torch.allclose(pts.norm(dim=-1), torch.full((100,), 0.5)))
        (torch.Size([100, 3]), True)
    """
    shapes = _as_shape_list(shapes)
    if int(num_points) != num_points or num_points < 1:
        raise ValueError(f"num_points: expected a positive integer, got {num_points}")
    num_points = int(num_points)
    g = torch.Generator().manual_seed(int(seed))
    areas = torch.tensor([s.area for s in shapes], dtype=torch.float64)
    kept: list[torch.Tensor] = []
    have = 0
    for _ in range(64):
        n = max(2 * (num_points - have), 64)
        which = torch.multinomial(areas, n, replacement=True, generator=g)
        draws = [_sample_one(s, int((which == i).sum()), g) for i, s in enumerate(shapes)]
        owner = torch.cat([torch.full((len(x),), i) for i, x in enumerate(draws)])
        pts = torch.cat(draws)
        # Shuffle so that the kept prefix is not ordered by shape.
        perm = torch.randperm(len(pts), generator=g)
        pts, owner = pts[perm], owner[perm]
        exposed = torch.ones(len(pts), dtype=torch.bool)
        for i, s in enumerate(shapes):
            # Strictly inside another shape (1e-12 m margin so touching faces stay visible).
            exposed &= ~((_sdf(s, pts) < -1e-12) & (owner != i))
        kept.append(pts[exposed])
        have += int(exposed.sum())
        if have >= num_points:
            return torch.cat(kept)[:num_points].to(torch.float32)
    raise ValueError(
        f"shapes: could only place {have} of {num_points} samples on the exposed surface after 64 rounds; "
        "is every shape buried inside another?"
    )

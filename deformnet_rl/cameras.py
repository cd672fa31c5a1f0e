"""Pinhole camera maths in the OpenCV convention.

Conventions used everywhere in deformnet-rl:

* camera frame: x right, y down, z forward (OpenCV);
* ``intrinsics`` ``K``: ``(..., 3, 3)`` with ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels; the
  centre of pixel ``(row v, column u)`` has image coordinates ``(u, v)`` (integer pixel centres, as in
  OpenCV's ``projectPoints``);
* ``extrinsics`` ``T``: ``(..., 4, 4)`` **camera-to-world** rigid transforms, ``x_world = R x_cam + t``;
* ``depth``: the z coordinate of the surface point in the camera frame, in metres (what RGB-D cameras
  report), ``0``/NaN/inf mark invalid pixels.

The functions are small and batched over any leading dims; they are written with torch so that they run
on the device of their inputs and stay differentiable.
"""
from __future__ import annotations

import torch

from deformnet_rl._validation import as_float_tensor, check_finite

__all__ = [
    "validate_intrinsics",
    "validate_extrinsics",
    "pixel_coordinates",
    "unproject_depth",
    "project_points",
    "camera_rays",
    "pixel_rays",
    "look_at",
    "intrinsics_from_fov",
]

_RIGID_ATOL = 1e-4


def validate_intrinsics(intrinsics, name: str = "intrinsics") -> torch.Tensor:
    """Check a batch of pinhole matrices ``(..., 3, 3)`` and return them as a float tensor.

    Raises:
        ValueError: wrong shape, non-finite entries, non-positive focal lengths or a last row other than
            ``[0, 0, 1]``.
    """
    K = as_float_tensor(intrinsics, name)
    if K.ndim < 2 or K.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected shape (..., 3, 3), got {tuple(K.shape)}")
    check_finite(K, name)
    last = K[..., 2, :]
    expected = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype, device=K.device)
    if not torch.allclose(last, expected.expand_as(last), atol=1e-6):
        raise ValueError(f"{name}: last row must be [0, 0, 1], got {last.reshape(-1, 3)[0].tolist()}")
    if bool((K[..., 0, 0] <= 0).any()) or bool((K[..., 1, 1] <= 0).any()):
        raise ValueError(f"{name}: focal lengths fx, fy must be positive")
    if bool((K[..., 1, 0].abs() > 1e-6).any()) or bool((K[..., 0, 1].abs() > 1e-3 * K[..., 0, 0].abs()).any()):
        raise ValueError(f"{name}: expected an upper-triangular pinhole matrix without skew")
    return K


def validate_extrinsics(extrinsics, name: str = "extrinsics") -> torch.Tensor:
    """Check a batch of camera-to-world rigid transforms ``(..., 4, 4)`` and return them as a float tensor.

    Raises:
        ValueError: wrong shape, non-finite entries, a last row other than ``[0, 0, 0, 1]`` or a rotation
            block that is not orthonormal with determinant +1 (tolerance 1e-4).
    """
    T = as_float_tensor(extrinsics, name)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected shape (..., 4, 4) camera-to-world, got {tuple(T.shape)}")
    check_finite(T, name)
    last = T[..., 3, :]
    expected = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    if not torch.allclose(last, expected.expand_as(last), atol=1e-6):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {last.reshape(-1, 4)[0].tolist()}")
    R = T[..., :3, :3].double()
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    ortho_err = (R.transpose(-1, -2) @ R - eye).abs().amax()
    if ortho_err > _RIGID_ATOL:
        raise ValueError(f"{name}: rotation block is not orthonormal (max |R^T R - I| = {float(ortho_err):.3g})")
    if bool((torch.linalg.det(R) < 0).any()):
        raise ValueError(f"{name}: rotation block has determinant -1 (a reflection), expected a rotation")
    return T


def pixel_coordinates(height: int, width: int, *, device=None, dtype=torch.float32) -> torch.Tensor:
    """Image coordinates ``(H, W, 2)`` = ``(u, v)`` of every pixel centre (OpenCV: integer centres)."""
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got height={height}, width={width}")
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def _pixels_to_camera_dirs(uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame directions with z = 1 for image coordinates ``uv (..., P, 2)`` and ``K (..., 3, 3)``."""
    fx = K[..., 0, 0, None]
    fy = K[..., 1, 1, None]
    cx = K[..., 0, 2, None]
    cy = K[..., 1, 2, None]
    s = K[..., 0, 1, None]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def unproject_depth(depth, intrinsics, extrinsics) -> torch.Tensor:
    """Lift depth images to world-frame points.

    Args:
        depth: ``(..., H, W)`` or ``(..., H, W, 1)`` camera-frame z in metres.
        intrinsics: ``(..., 3, 3)``.
        extrinsics: ``(..., 4, 4)`` camera-to-world.

    Returns:
        ``(..., H, W, 3)`` world-frame points; pixels with invalid depth give non-finite or meaningless
        points and must be masked by the caller (``torch.isfinite(depth) & (depth > 0)``).
    """
    depth = as_float_tensor(depth, "depth")
    if depth.ndim >= 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim < 2:
        raise ValueError(f"depth: expected (..., H, W) or (..., H, W, 1), got {tuple(depth.shape)}")
    K = validate_intrinsics(intrinsics).to(depth.dtype)
    T = validate_extrinsics(extrinsics).to(depth.dtype)
    H, W = depth.shape[-2:]
    uv = pixel_coordinates(H, W, device=depth.device, dtype=depth.dtype).reshape(H * W, 2)
    dirs = _pixels_to_camera_dirs(uv, K)  # (..., H*W, 3)
    pts_cam = dirs * depth.reshape(*depth.shape[:-2], H * W, 1)
    pts = pts_cam @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
    return pts.reshape(*pts.shape[:-2], H, W, 3)


def project_points(points, intrinsics, extrinsics) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points ``(..., P, 3)`` into cameras; returns ``(uv (..., P, 2), z (..., P))``."""
    points = as_float_tensor(points, "points")
    K = validate_intrinsics(intrinsics).to(points.dtype)
    T = validate_extrinsics(extrinsics).to(points.dtype)
    R = T[..., :3, :3]
    t = T[..., None, :3, 3]
    cam = (points - t) @ R  # R^T (x - t), row-vector form
    z = cam[..., 2]
    uvw = cam @ K.transpose(-1, -2)
    uv = uvw[..., :2] / uvw[..., 2:3]
    return uv, z


def pixel_rays(intrinsics, extrinsics, uv, *, normalize: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame rays through image coordinates ``uv (..., P, 2)``.

    Args:
        intrinsics: ``(..., 3, 3)``; extrinsics: ``(..., 4, 4)`` camera-to-world; both broadcast with uv.
        uv: ``(..., P, 2)`` image coordinates (``u`` column, ``v`` row; integer = pixel centre).
        normalize: unit directions if True; otherwise directions whose camera-frame z is 1, so that the
            ray parameter equals depth (``x = o + depth * d``).

    Returns:
        ``(origins (..., P, 3), directions (..., P, 3))``.
    """
    K = validate_intrinsics(intrinsics)
    T = validate_extrinsics(extrinsics).to(K.dtype)
    uv = as_float_tensor(uv, "uv").to(K.dtype)
    dirs_cam = _pixels_to_camera_dirs(uv, K)
    dirs = dirs_cam @ T[..., :3, :3].transpose(-1, -2)
    if normalize:
        dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    origins = T[..., None, :3, 3].expand_as(dirs)
    return origins, dirs


def camera_rays(intrinsics, extrinsics, height: int, width: int, *, normalize: bool = True):
    """Rays through every pixel centre: ``(origins (..., H, W, 3), directions (..., H, W, 3))``."""
    K = validate_intrinsics(intrinsics)
    uv = pixel_coordinates(height, width, device=K.device, dtype=K.dtype).reshape(height * width, 2)
    o, d = pixel_rays(K, extrinsics, uv, normalize=normalize)
    return o.reshape(*o.shape[:-2], height, width, 3), d.reshape(*d.shape[:-2], height, width, 3)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """Camera-to-world transform ``(..., 4, 4)`` of an OpenCV camera at ``eye`` looking at ``target``.

    ``up`` is the world direction that appears upward in the image (image y points away from it).
    """
    eye = as_float_tensor(eye, "eye")
    target = as_float_tensor(target, "target").to(eye.dtype)
    up = as_float_tensor(up, "up").to(eye.dtype).expand_as(eye)
    z = target - eye
    if bool((z.norm(dim=-1) < 1e-9).any()):
        raise ValueError("look_at: eye and target coincide")
    z = z / z.norm(dim=-1, keepdim=True)
    # Right-handed OpenCV frame with y pointing away from ``up``: x = y_cam x z = (-up) x z = z x up.
    x = torch.linalg.cross(z, up)
    if bool((x.norm(dim=-1) < 1e-9).any()):
        raise ValueError("look_at: viewing direction is parallel to up")
    x = x / x.norm(dim=-1, keepdim=True)
    y = torch.linalg.cross(z, x)
    T = torch.zeros(*eye.shape[:-1], 4, 4, dtype=eye.dtype, device=eye.device)
    T[..., :3, 0] = x
    T[..., :3, 1] = y
    T[..., :3, 2] = z
    T[..., :3, 3] = eye
    T[..., 3, 3] = 1.0
    return T


def intrinsics_from_fov(fov_y: float, width: int, height: int, *, dtype=torch.float32) -> torch.Tensor:
    """Pinhole ``K (3, 3)`` with a vertical field of view ``fov_y`` (radians) and square pixels."""
    if not 0.0 < fov_y < torch.pi:
        raise ValueError(f"fov_y must be in (0, pi) radians, got {fov_y}")
    f = 0.5 * height / torch.tan(torch.tensor(0.5 * fov_y, dtype=torch.float64))
    K = torch.tensor(
        [[float(f), 0.0, (width - 1) / 2.0], [0.0, float(f), (height - 1) / 2.0], [0.0, 0.0, 1.0]],
        dtype=dtype,
    )
    return K

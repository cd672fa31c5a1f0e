"""Using a trained DeformNet representation: render views of an observation and swap latents.

:func:`render_views` decodes the embedding of one colored point cloud into images seen from any cameras;
:func:`latent_swap` renders the deformation latent ``e_d`` of one observation with the appearance latent
``e_a`` of another, the lighting transfer of the paper's Fig. 2(c). :func:`synthetic_observations`
builds training data (images, cameras and fused point clouds) from the analytic scenes of
:mod:`deformnet_rl.synthetic`.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict
from torch import nn

from deformnet_rl import cameras
from deformnet_rl.modules.pointnet import validate_point_cloud
from deformnet_rl.modules.rendering import NeRFRenderer, render_image
from deformnet_rl.transforms import fuse_rgbd

__all__ = ["render_latents", "render_views", "latent_swap", "synthetic_observations"]


class _eval_mode:
    """Put modules in eval mode (deterministic sampling) for a block and restore their flags after."""

    def __init__(self, *modules: nn.Module):
        self.modules = modules

    def __enter__(self):
        self.flags = [m.training for m in self.modules]
        for m in self.modules:
            m.eval()

    def __exit__(self, *exc):
        for m, flag in zip(self.modules, self.flags, strict=True):
            m.train(flag)


def _encode(encoder: nn.Module, point_cloud, name: str):
    pc = validate_point_cloud(point_cloud, name)
    if pc.ndim != 2:
        raise ValueError(f"{name}: expected one cloud (N, 6), got {tuple(pc.shape)}")
    _, e_d, e_a = encoder(pc)
    return e_d, e_a


@torch.no_grad()
def render_latents(renderer: NeRFRenderer, deformation_latent, appearance_latent, intrinsics, extrinsics,
                   height: int, width: int, *, chunk_size: int = 4096) -> dict[str, torch.Tensor]:
    """Render ``(V, H, W, *)`` images of given latents ``(D_d,)``, ``(D_a,)`` in eval mode, without grad."""
    K = cameras.validate_intrinsics(intrinsics)
    if K.ndim == 2:
        K = K[None]
    T = cameras.validate_extrinsics(extrinsics)
    if T.ndim == 2:
        T = T[None]
    with _eval_mode(renderer):
        return render_image(renderer, K, T, height, width, deformation_latent, appearance_latent,
                            chunk_size=chunk_size)


@torch.no_grad()
def render_views(encoder: nn.Module, renderer: NeRFRenderer, point_cloud, intrinsics, extrinsics,
                 height: int, width: int, *, chunk_size: int = 4096) -> dict[str, torch.Tensor]:
    """Encode one colored cloud and render it from cameras.

    Args:
        encoder: a :class:`~deformnet_rl.modules.PointNetEncoder` (``cloud -> (embedding, e_d, e_a)``).
        renderer: the :class:`~deformnet_rl.modules.NeRFRenderer` trained with it.
        point_cloud: ``(N, 6)`` xyz (metres) + rgb in [0, 1].
        intrinsics: ``(V, 3, 3)`` or ``(3, 3)``; extrinsics: ``(V, 4, 4)`` camera-to-world.
        height, width: image size in pixels.
        chunk_size: rays per field evaluation (bounds memory).

    Returns:
        dict of ``rgb (V, H, W, 3)`` float in [0, 1], ``depth (V, H, W)`` camera-frame z in metres,
        ``opacity (V, H, W)`` in [0, 1].
    """
    with _eval_mode(encoder):
        e_d, e_a = _encode(encoder, point_cloud, "point_cloud")
    return render_latents(renderer, e_d, e_a, intrinsics, extrinsics, height, width, chunk_size=chunk_size)


@torch.no_grad()
def latent_swap(encoder: nn.Module, renderer: NeRFRenderer, cloud_shape, cloud_light, intrinsics, extrinsics,
                height: int, width: int, *, chunk_size: int = 4096) -> dict[str, torch.Tensor]:
    """Render the shape of one observation under the lighting of another (paper Fig. 2(c)).

    The deformation latent ``e_d`` comes from ``cloud_shape`` and the appearance latent ``e_a`` from
    ``cloud_light``. Because the conditional NeRF computes density from ``e_d`` only, the rendered
    geometry (opacity, depth) is exactly that of ``cloud_shape``; the colors follow ``e_a``.

    Args:
        encoder, renderer: as in :func:`render_views`.
        cloud_shape: ``(N, 6)`` cloud whose shape is kept.
        cloud_light: ``(M, 6)`` cloud whose appearance (lighting) is used.
        intrinsics, extrinsics, height, width, chunk_size: as in :func:`render_views`.

    Returns:
        dict of ``rgb (V, H, W, 3)``, ``depth (V, H, W)``, ``opacity (V, H, W)``.

    Examples:
        >>> from deformnet_rl.modules import ConditionalNeRF, NeRFRenderer, PointNetEncoder
        >>> from deformnet_rl.synthetic import Light, Sphere, ring_cameras
        >>> K, T = ring_cameras(num_views=2, image_width=16, image_height=16, fov_y=0.45)
        >>> obs = synthetic_observations([[Sphere((0, 0, 0), 0.06)]], [Light(), Light(color=(0.3, 0.5, 1.0))],
        ...                              K, T, 16, 16, num_points=64)
        >>> encoder = PointNetEncoder(point_dims=(16, 32), head_dims=(16,))
        >>> renderer = NeRFRenderer(ConditionalNeRF(hidden_dim=16, feature_dim=16, color_hidden_dim=8),
        ...                         num_samples=8)
        >>> out = latent_swap(encoder, renderer, obs[0]["point_cloud"], obs[1]["point_cloud"], K, T, 16, 16)
        >>> out["rgb"].shape, out["opacity"].shape
        (torch.Size([2, 16, 16, 3]), torch.Size([2, 16, 16]))
        >>> same = render_views(encoder, renderer, obs[0]["point_cloud"], K, T, 16, 16)
        >>> bool(torch.equal(same["opacity"], out["opacity"]))  # geometry comes from e_d alone
        True
    """
    with _eval_mode(encoder):
        e_d, _ = _encode(encoder, cloud_shape, "cloud_shape")
        _, e_a = _encode(encoder, cloud_light, "cloud_light")
    return render_latents(renderer, e_d, e_a, intrinsics, extrinsics, height, width, chunk_size=chunk_size)


def synthetic_observations(scenes: Sequence, lights: Sequence, intrinsics, extrinsics, height: int, width: int,
                           *, num_points: int = 1024, background=(0.0, 0.0, 0.0), seed: int = 0) -> TensorDict:
    """One observation per (scene, light) pair, rendered by :func:`deformnet_rl.synthetic.render_rgbd`.

    Args:
        scenes: sequence of shape lists (each a :class:`~deformnet_rl.synthetic.Sphere` / ``Box`` or a list).
        lights: sequence of :class:`~deformnet_rl.synthetic.Light`.
        intrinsics: ``(V, 3, 3)``; extrinsics: ``(V, 4, 4)`` camera-to-world.
        height, width: image size.
        num_points: points per fused cloud (:func:`deformnet_rl.transforms.fuse_rgbd`), drawn uniformly
            without replacement.
        background: color of pixels that see no shape.
        seed: seed of the point subsampling.

    Returns:
        TensorDict of batch ``[len(scenes) * len(lights)]`` (scene-major) with ``rgb (V, H, W, 3)`` uint8,
        ``depth (V, H, W, 1)``, ``intrinsics``, ``extrinsics``, ``point_cloud (num_points, 6)``, and the
        integer labels ``scene_index`` and ``light_index``.
    """
    from deformnet_rl import synthetic  # the library's analytic renderer; imported here to keep it optional

    K = cameras.validate_intrinsics(intrinsics)
    T = cameras.validate_extrinsics(extrinsics)
    g = torch.Generator().manual_seed(int(seed))
    items = []
    for si, shapes in enumerate(scenes):
        for li, light in enumerate(lights):
            out = synthetic.render_rgbd(shapes, K, T, height, width, light=light, background=background)
            xyz, rgb = fuse_rgbd(out["rgb"], out["depth"], K, T)
            if len(xyz) < num_points:
                raise ValueError(
                    f"scene {si}: only {len(xyz)} pixels see a shape, fewer than num_points={num_points}"
                )
            pick = torch.randperm(len(xyz), generator=g)[:num_points]
            items.append(TensorDict(
                rgb=out["rgb"], depth=out["depth"], intrinsics=K.expand(len(T), 3, 3).clone(), extrinsics=T.clone(),
                point_cloud=torch.cat([xyz[pick], rgb[pick]], dim=-1),
                scene_index=torch.tensor(si), light_index=torch.tensor(li), batch_size=[],
            ))
    return torch.stack(items)

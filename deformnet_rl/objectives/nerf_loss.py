"""Reconstruction loss of the DeformNet representation (paper, "Neural radiance field": L_rec)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from deformnet_rl import cameras
from deformnet_rl._validation import check_finite
from deformnet_rl.modules.pointnet import validate_point_cloud
from deformnet_rl.modules.rendering import NeRFRenderer, rays_through_pixels

__all__ = ["NeRFLoss", "validate_views", "object_mask"]


def object_mask(depth: torch.Tensor, origins: torch.Tensor, directions: torch.Tensor, depth_scale: torch.Tensor,
                bounds) -> torch.Tensor:
    """Pixels whose depth return lies inside the workspace box: the object (and tools), not the table.

    Args:
        depth: ``(..., P)`` camera-frame z (metres; 0, NaN or inf = no return).
        origins, directions: ``(..., P, 3)`` unit rays of those pixels; depth_scale: ``(..., P)`` (see
            :func:`~deformnet_rl.modules.rendering.rays_through_pixels`).
        bounds: ``(lo, hi)`` box corners.

    Returns:
        ``(..., P)`` bool.
    """
    box = torch.as_tensor(bounds, dtype=origins.dtype, device=origins.device)
    valid = torch.isfinite(depth) & (depth > 0)
    t = torch.where(valid, depth, torch.zeros_like(depth)) / depth_scale
    points = origins + t[..., None] * directions
    inside = ((points >= box[0]) & (points <= box[1])).all(dim=-1)
    return valid & inside


def validate_views(rgb, intrinsics, extrinsics, *, principal_point_tolerance: float = 0.25, names=None):
    """Check multi-view images against their cameras; return ``(rgb in [0, 1] float, K, T)``.

    Args:
        rgb: ``(..., V, H, W, 3)`` uint8 (0..255) or float in [0, 1].
        intrinsics: ``(..., V, 3, 3)``; extrinsics: ``(..., V, 4, 4)`` camera-to-world; same leading shape.
        principal_point_tolerance: the principal point ``(cx, cy)`` must lie within this fraction of the
            image size from the image centre. Intrinsics of a camera with another resolution (e.g. images
            resized without updating ``K``) put it far off-centre, which is how a size mismatch shows.
        names: display names of the three arguments in error messages.

    Raises:
        TypeError: rgb of a non-numeric dtype.
        ValueError: bad shapes, view counts that disagree, NaN, colors out of range, or a principal point
            inconsistent with the image size.
    """
    n_rgb, n_k, n_t = names or ("rgb", "intrinsics", "extrinsics")
    if not isinstance(rgb, torch.Tensor):
        raise TypeError(f"{n_rgb}: expected a tensor, got {type(rgb).__name__}")
    if rgb.ndim < 4 or rgb.shape[-1] != 3:
        raise ValueError(f"{n_rgb}: expected shape (..., V, H, W, 3), got {tuple(rgb.shape)}")
    if rgb.dtype == torch.uint8:
        rgb = rgb.float() / 255.0
    elif rgb.is_floating_point():
        check_finite(rgb, n_rgb)
        lo, hi = float(rgb.min()), float(rgb.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"{n_rgb}: float images must lie in [0, 1], got range [{lo:.3g}, {hi:.3g}]")
    else:
        raise TypeError(f"{n_rgb}: expected uint8 or float images, got dtype {rgb.dtype}")
    K = cameras.validate_intrinsics(intrinsics, n_k)
    T = cameras.validate_extrinsics(extrinsics, n_t)
    views = tuple(rgb.shape[:-3])
    if tuple(K.shape[:-2]) != views or tuple(T.shape[:-2]) != views:
        raise ValueError(
            f"{n_rgb} {tuple(rgb.shape)} has leading (batch..., views) shape {views}, but {n_k} has "
            f"{tuple(K.shape[:-2])} and {n_t} has {tuple(T.shape[:-2])}; expected one camera per view"
        )
    H, W = rgb.shape[-3], rgb.shape[-2]
    centre = K.new_tensor([0.5 * (W - 1), 0.5 * (H - 1)])
    pp = K[..., :2, 2].reshape(-1, 2)
    offset = ((pp - centre).abs() / K.new_tensor([W, H])).amax(dim=-1)  # (cameras,) fraction of the size
    worst = int(offset.argmax())
    if float(offset[worst]) > principal_point_tolerance:
        cx, cy = pp[worst].tolist()
        raise ValueError(
            f"{n_k}: principal point (cx, cy) = ({cx:.1f}, {cy:.1f}) does not fit images of H x W = {H} x {W} "
            f"(expected within {principal_point_tolerance:.0%} of the size from the centre "
            f"({0.5 * (W - 1):.1f}, {0.5 * (H - 1):.1f})); were the images resized without their intrinsics?"
        )
    return rgb, K.to(rgb.dtype), T.to(rgb.dtype)


class NeRFLoss(LossModule):
    """L_rec of the PointNet encoder + conditional NeRF: L2 between rendered and observed pixel colors.

    For each observation of the batch: encode its point cloud into ``(e_d, e_a)``, draw ``num_rays``
    pixels uniformly over all its views, render them with eq. (2) and take the mean squared error against
    the observed colors (paper, "Neural radiance field"). With a hierarchical renderer the coarse pass gets
    the same loss as ``loss_rec_coarse`` (NeRF trains both).

    Args:
        encoder: a :class:`~deformnet_rl.modules.PointNetEncoder` (called on the ``point_cloud`` entry)
            or any ``TensorDictModule`` that writes the ``deformation_latent`` and ``appearance_latent``
            entries (the encoder is swappable behind those keys).
        renderer: :class:`~deformnet_rl.modules.NeRFRenderer` around the conditional field.
        num_rays: pixels drawn per observation per call (paper: 8 views of 128x128 images).
        principal_point_tolerance: see :func:`validate_views`.
        workspace_bounds: ``(lo, hi)`` box of the workspace (metres). When given and the input has
            ``depth``, pixels whose depth return falls outside it (table, walls, sky) get the renderer's
            background color as their target, so the field models the object over a plain background
            instead of spending itself on the table; :func:`object_mask` marks the object pixels.
        depth_weight: weight of the depth and mask terms (needs ``workspace_bounds`` and ``depth``):
            ``loss_depth`` = mean over the drawn object rays of ``((rendered depth - depth) / depth_unit)^2``
            plus the mean over all drawn rays of ``(opacity - object mask)^2``. A uniformly colored body
            shows a dent only through shading, a weak signal for the color loss; the depth of every object
            pixel is measured anyway (depth-supervised NeRF, Deng et al. 2022). 0 disables it.
        depth_unit: metres per unit of the depth error (1 cm: a 1 cm error costs 1).
        object_ray_fraction: share of the rays drawn among the object pixels (the rest uniformly among the
            pixels whose ray crosses the renderer's box, or all pixels). The object covers a few percent of
            the pixels: uniform rays would barely see it. Needs ``workspace_bounds``.

    Input entries (names settable with :meth:`set_keys`): ``point_cloud (*B, N, 6)``,
    ``rgb (*B, V, H, W, 3)`` uint8 or float in [0, 1], ``intrinsics (*B, V, 3, 3)``,
    ``extrinsics (*B, V, 4, 4)``. The encoder's outputs ``embedding``, ``deformation_latent`` and
    ``appearance_latent`` are written into the input tensordict.

    Returns:
        TensorDict (no batch dims) with ``loss_rec`` (and ``loss_rec_coarse``) to be summed and
        minimised, and detached diagnostics ``psnr`` (dB, of the final pass, colors in [0, 1]) and
        ``opacity`` (mean accumulated opacity of the drawn rays).

    Examples:
        >>> from deformnet_rl.modules import ConditionalNeRF, NeRFRenderer, PointNetEncoder
        >>> from deformnet_rl.cameras import intrinsics_from_fov, look_at
        >>> encoder = PointNetEncoder(point_dims=(32, 64), head_dims=(32,))
        >>> field = ConditionalNeRF(hidden_dim=32, feature_dim=32, color_hidden_dim=16, num_density_layers=2)
        >>> loss = NeRFLoss(encoder, NeRFRenderer(field, num_samples=16), num_rays=64)
        >>> eyes = torch.tensor([[0.6, 0.0, 0.2], [-0.6, 0.0, 0.2]])
        >>> td = TensorDict(
        ...     point_cloud=torch.rand(3, 200, 6) * 0.1,
        ...     rgb=torch.randint(0, 256, (3, 2, 16, 16, 3), dtype=torch.uint8),
        ...     intrinsics=intrinsics_from_fov(0.8, 16, 16).expand(3, 2, 3, 3),
        ...     extrinsics=look_at(eyes, torch.zeros(2, 3)).expand(3, 2, 4, 4),
        ...     batch_size=[3],
        ... )
        >>> out = loss(td)
        >>> sorted(out.keys())
        ['loss_rec', 'opacity', 'psnr']
        >>> out["loss_rec"].backward()
        >>> loss.set_keys(rgb="pixels")  # read images from another entry
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read and written by :class:`NeRFLoss`, settable with ``set_keys``.

        Attributes:
            point_cloud: colored cloud ``(*B, N, 6)`` fed to the encoder. Defaults to ``"point_cloud"``.
            rgb: target images ``(*B, V, H, W, 3)``. Defaults to ``"rgb"``.
            depth: ``(*B, V, H, W, 1)`` camera-frame z, read only with ``workspace_bounds``. Defaults to ``"depth"``.
            intrinsics: ``(*B, V, 3, 3)``. Defaults to ``"intrinsics"``.
            extrinsics: ``(*B, V, 4, 4)`` camera-to-world. Defaults to ``"extrinsics"``.
            embedding: written: ``[e_d | e_a]``. Defaults to ``"embedding"``.
            deformation_latent: written/read: ``e_d``. Defaults to ``"deformation_latent"``.
            appearance_latent: written/read: ``e_a``. Defaults to ``"appearance_latent"``.
        """

        point_cloud: NestedKey = "point_cloud"
        rgb: NestedKey = "rgb"
        depth: NestedKey = "depth"
        intrinsics: NestedKey = "intrinsics"
        extrinsics: NestedKey = "extrinsics"
        embedding: NestedKey = "embedding"
        deformation_latent: NestedKey = "deformation_latent"
        appearance_latent: NestedKey = "appearance_latent"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, encoder: nn.Module, renderer: NeRFRenderer, *, num_rays: int = 1024,
                 principal_point_tolerance: float = 0.25, workspace_bounds=None, object_ray_fraction: float = 0.0,
                 depth_weight: float = 0.0, depth_unit: float = 0.01):
        super().__init__()
        if depth_weight < 0 or depth_unit <= 0:
            raise ValueError(f"expected depth_weight >= 0 and depth_unit > 0, got {depth_weight}, {depth_unit}")
        if depth_weight > 0 and workspace_bounds is None:
            raise ValueError("depth_weight > 0 needs workspace_bounds (the box that defines object pixels)")
        self.depth_weight, self.depth_unit = float(depth_weight), float(depth_unit)
        if num_rays < 1:
            raise ValueError(f"num_rays: expected >= 1, got {num_rays}")
        if not 0.0 <= object_ray_fraction <= 1.0:
            raise ValueError(f"object_ray_fraction: expected a value in [0, 1], got {object_ray_fraction}")
        if object_ray_fraction > 0 and workspace_bounds is None:
            raise ValueError("object_ray_fraction > 0 needs workspace_bounds (the box that defines object pixels)")
        if workspace_bounds is not None:
            box = torch.as_tensor(workspace_bounds, dtype=torch.float32)
            if box.shape != (2, 3) or not bool((box[0] < box[1]).all()):
                raise ValueError(f"workspace_bounds: expected (lo, hi) with lo < hi per axis, got {workspace_bounds}")
            workspace_bounds = box.tolist()
        self.workspace_bounds = workspace_bounds
        self.object_ray_fraction = float(object_ray_fraction)
        if not isinstance(renderer, NeRFRenderer):
            raise TypeError(f"renderer: expected a NeRFRenderer, got {type(renderer).__name__}")
        self.encoder = encoder
        self.renderer = renderer
        self.num_rays = int(num_rays)
        self.principal_point_tolerance = float(principal_point_tolerance)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # no value estimator: the keys are only read in forward
        pass

    def _encode(self, tensordict: TensorDictBase):
        keys = self.tensor_keys
        if isinstance(self.encoder, TensorDictModuleBase):
            if keys.point_cloud in tensordict.keys(True):
                validate_point_cloud(tensordict.get(keys.point_cloud), str(keys.point_cloud))
            tensordict = self.encoder(tensordict)
            for key in (keys.deformation_latent, keys.appearance_latent):
                if key not in tensordict.keys(True):
                    raise KeyError(
                        f"NeRFLoss: the encoder did not write {key!r}; its out_keys are "
                        f"{getattr(self.encoder, 'out_keys', '?')} (align them with set_keys)"
                    )
        else:
            if keys.point_cloud not in tensordict.keys(True):
                raise KeyError(f"NeRFLoss: input has no {keys.point_cloud!r} entry (the point cloud to encode)")
            cloud = validate_point_cloud(tensordict.get(keys.point_cloud), str(keys.point_cloud))
            embedding, e_d, e_a = self.encoder(cloud)
            tensordict.set(keys.embedding, embedding)
            tensordict.set(keys.deformation_latent, e_d)
            tensordict.set(keys.appearance_latent, e_a)
        return tensordict.get(keys.deformation_latent), tensordict.get(keys.appearance_latent)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        for key in (keys.rgb, keys.intrinsics, keys.extrinsics):
            if key not in tensordict.keys(True):
                raise KeyError(f"NeRFLoss: input has no {key!r} entry")
        rgb, K, T = validate_views(
            tensordict.get(keys.rgb), tensordict.get(keys.intrinsics), tensordict.get(keys.extrinsics),
            principal_point_tolerance=self.principal_point_tolerance,
            names=(str(keys.rgb), str(keys.intrinsics), str(keys.extrinsics)),
        )
        e_d, e_a = self._encode(tensordict)
        batch = rgb.shape[:-4]
        if tuple(e_d.shape[:-1]) != tuple(batch) or tuple(e_a.shape[:-1]) != tuple(batch):
            raise ValueError(
                f"NeRFLoss: latents {tuple(e_d.shape)} / {tuple(e_a.shape)} do not match the batch shape "
                f"{tuple(batch)} of {keys.rgb!r} {tuple(rgb.shape)}"
            )
        V, H, W = rgb.shape[-4:-1]
        B = batch.numel()
        rgb = rgb.reshape(B, V * H * W, 3)
        K = K.reshape(B, V, 3, 3)
        T = T.reshape(B, V, 4, 4)

        # Rays of every pixel, then a draw over all pixels of all views of each observation. The full grid
        # costs one small matmul per pixel, far below one field evaluation per drawn ray, and validates each
        # camera once instead of once per ray.
        uv = cameras.pixel_coordinates(H, W, device=rgb.device, dtype=rgb.dtype).reshape(H * W, 2)
        origins, directions, depth_scale = rays_through_pixels(K, T, uv)  # (B, V, H*W, *)
        origins, directions = origins.reshape(B, V * H * W, 3), directions.reshape(B, V * H * W, 3)
        depth_scale = depth_scale.reshape(B, V * H * W)
        mask = depth = None
        if self.workspace_bounds is not None and keys.depth in tensordict.keys(True):
            depth = tensordict.get(keys.depth).to(rgb.dtype).reshape(B, V * H * W)
            mask = object_mask(depth, origins, directions, depth_scale, self.workspace_bounds)
            background = self.renderer.background_color.to(rgb.dtype)
            rgb = torch.where(mask[..., None], rgb, background)
        obs = torch.arange(B, device=rgb.device)[:, None]
        pixel = self._draw_pixels(origins, directions, mask, B, V * H * W)
        target = rgb[obs, pixel]  # (B, R, 3)
        out = self.renderer(
            origins[obs, pixel], directions[obs, pixel], e_d.reshape(B, 1, -1), e_a.reshape(B, 1, -1),
            depth_scale[obs, pixel],
        )
        mse = (out["rgb"] - target).pow(2).mean()
        result = {"loss_rec": mse}
        if "rgb_coarse" in out:
            result["loss_rec_coarse"] = (out["rgb_coarse"] - target).pow(2).mean()
        if self.depth_weight > 0 and mask is not None:
            ray_mask = mask[obs, pixel]
            depth_error = ((out["depth"] - depth[obs, pixel]) / self.depth_unit).pow(2)
            depth_term = (depth_error * ray_mask).sum() / ray_mask.sum().clamp_min(1)
            mask_term = (out["opacity"] - ray_mask.to(out["opacity"].dtype)).pow(2).mean()
            result["loss_depth"] = self.depth_weight * (depth_term + mask_term)
        result["psnr"] = -10.0 * torch.log10(mse.detach().clamp_min(1e-10))
        result["opacity"] = out["opacity"].detach().mean()
        if mask is not None:
            result["object_fraction"] = mask.float().mean().detach()
        return TensorDict(result, batch_size=[])

    def _draw_pixels(self, origins, directions, mask, B: int, P: int) -> torch.Tensor:
        device = origins.device
        if mask is None and self.renderer.bounds is None:
            return torch.randint(P, (B, self.num_rays), device=device)
        # pixels whose ray crosses the renderer's box; the others render the background by construction
        if self.renderer.bounds is not None:
            near, far = self.renderer.ray_interval(origins, directions)
            crossing = far > near
        else:
            crossing = torch.ones(B, P, dtype=torch.bool, device=device)
        crossing = crossing | (mask if mask is not None else False)
        weights = crossing.float() / crossing.float().sum(-1, keepdim=True).clamp_min(1.0)
        if mask is not None and self.object_ray_fraction > 0:
            objects = mask.float()
            has = objects.sum(-1, keepdim=True) > 0
            share = torch.where(has, torch.full_like(has, self.object_ray_fraction, dtype=weights.dtype),
                                torch.zeros_like(has, dtype=weights.dtype))
            weights = (1 - share) * weights + share * objects / objects.sum(-1, keepdim=True).clamp_min(1.0)
        empty = weights.sum(-1) <= 0
        weights = torch.where(empty[:, None], torch.ones_like(weights), weights)
        return torch.multinomial(weights, self.num_rays, replacement=True)

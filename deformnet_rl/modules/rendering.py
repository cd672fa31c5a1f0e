"""Volume rendering of a conditional radiance field (paper eq. (2)), in small parts with one job each.

* ray generation: :func:`rays_through_pixels` turns intrinsics/extrinsics and pixel coordinates into
  world rays (through :func:`deformnet_rl.cameras.pixel_rays`) plus the factor that converts a distance
  along the ray into camera-frame depth;
* samplers: :func:`sample_stratified` (jittered bins between ``near`` and ``far``) and
  :func:`sample_pdf` (hierarchical importance sampling from coarse weights, NeRF section 5.2);
* compositing: :func:`volume_render`, the quadrature of eq. (2);
* :class:`NeRFRenderer` ties a field to those parts (coarse and optionally fine pass);
* :func:`render_rays` / :func:`render_image` render any number of rays in chunks of ``chunk_size`` so
  that memory is bounded by the chunk, not by the image resolution.

Distances ``t`` are along unit directions, in metres; ``near``/``far`` are such distances (alpha_n,
alpha_f in eq. (2)).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from deformnet_rl import cameras
from deformnet_rl._validation import as_float_tensor, check_finite, check_last_dim

__all__ = [
    "RenderingConfig",
    "rays_through_pixels",
    "ray_box_intersection",
    "sample_stratified",
    "sample_pdf",
    "volume_render",
    "NeRFRenderer",
    "render_rays",
    "render_image",
]


@dataclass
class RenderingConfig:
    """Sampling and compositing settings.

    The default bounds fit the synthetic scenes of :mod:`deformnet_rl.synthetic`: its default
    ``ring_cameras`` sit 0.61 m from the target, so ``[0.3, 0.9]`` covers everything within about 0.3 m of
    it. The paper's real setup uses ``near=0.1, far=0.4``.
    """

    near: float = 0.3
    """alpha_n in eq. (2): distance along the ray where integration starts (metres)."""
    far: float = 0.9
    """alpha_f in eq. (2): distance along the ray where integration stops (metres)."""
    num_samples: int = 64
    """Stratified (coarse) samples per ray."""
    num_importance_samples: int = 0
    """Extra samples per ray drawn from the coarse weights for a fine pass; 0 disables the fine pass."""
    perturb: bool = True
    """Jitter samples inside their bins while training (stratified sampling); eval uses bin centres."""
    background_color: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Color (in [0, 1]) seen through the unabsorbed part of a ray; must match the images' background."""
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """Axis-aligned box ``(lo, hi)`` (metres) outside which the field is empty: each ray is integrated only
    over its part inside the box (and inside ``[near, far]``), so every sample lands where the object can
    be; a ray that misses the box shows the background. ``None``: the whole ``[near, far]``."""


def rays_through_pixels(intrinsics, extrinsics, uv):
    """World rays through image coordinates.

    Args:
        intrinsics: ``(..., 3, 3)``; extrinsics: ``(..., 4, 4)`` camera-to-world; broadcast with ``uv``
            as in :func:`deformnet_rl.cameras.pixel_rays`.
        uv: ``(..., P, 2)`` image coordinates (integer = pixel centre).

    Returns:
        ``(origins (..., P, 3), directions (..., P, 3) unit, depth_scale (..., P))`` where camera-frame
        depth = ``depth_scale * t`` for the point ``origins + t * directions``.

    Examples:
        >>> K = cameras.intrinsics_from_fov(1.0, 32, 32)
        >>> T = cameras.look_at(torch.tensor([0.5, 0.0, 0.0]), torch.zeros(3))
        >>> o, d, s = rays_through_pixels(K, T, torch.tensor([[15.5, 15.5], [0.0, 0.0]]))
        >>> round(float(s[0]), 4), bool(s[1] < 1)
        (1.0, True)
    """
    origins, dirs = cameras.pixel_rays(intrinsics, extrinsics, uv, normalize=False)
    # with normalize=False the camera-frame z of every direction is 1, so |d| = 1 / cos(angle to axis).
    norm = dirs.norm(dim=-1)
    return origins, dirs / norm[..., None], 1.0 / norm


def ray_box_intersection(origins, directions, lo, hi, near: float = 0.0, far: float = float("inf")):
    """Entry and exit distances of rays through an axis-aligned box (slab method), clipped to ``[near, far]``.

    Args:
        origins, directions: ``(..., 3)`` rays (directions need not be unit; distances are in their units).
        lo, hi: ``(3,)`` box corners.
        near, far: the distances are clipped to this interval.

    Returns:
        ``(t_near (...), t_far (...))`` with ``t_near <= t_far``; a ray that misses the box gets
        ``t_near == t_far`` (an empty interval).

    Examples:
        >>> o = torch.tensor([[0.0, 0.0, -1.0], [2.0, 2.0, -1.0]]); d = torch.tensor([[0.0, 0.0, 1.0]] * 2)
        >>> t0, t1 = ray_box_intersection(o, d, torch.tensor([-0.5] * 3), torch.tensor([0.5] * 3))
        >>> t0[0].item(), t1[0].item(), (t1 - t0)[1].item()  # the second ray misses: an empty interval
        (0.5, 1.5, 0.0)
    """
    lo = torch.as_tensor(lo, dtype=origins.dtype, device=origins.device)
    hi = torch.as_tensor(hi, dtype=origins.dtype, device=origins.device)
    # a zero direction component gives +-inf slab distances, which the min/max below handle
    inv = 1.0 / torch.where(directions == 0, torch.full_like(directions, 1e-12), directions)
    t_lo, t_hi = (lo - origins) * inv, (hi - origins) * inv
    t_near = torch.minimum(t_lo, t_hi).amax(dim=-1).clamp(min=near)
    t_far = torch.maximum(t_lo, t_hi).amin(dim=-1).clamp(max=far)
    t_far = torch.maximum(t_far, t_near)
    return t_near, t_far


def sample_stratified(
    near, far, batch_shape, num_samples: int, *, perturb: bool, device=None, dtype=torch.float32
) -> torch.Tensor:
    """Distances ``(*batch_shape, num_samples)`` in ``[near, far]``, one per equal bin, sorted.

    ``near`` and ``far`` are floats, or tensors broadcastable to ``batch_shape`` (one interval per ray,
    e.g. from :func:`ray_box_intersection`; an empty interval puts every sample at ``near``). With
    ``perturb`` each sample is uniform inside its bin (NeRF eq. (2) stratification), otherwise it is
    the bin centre, which makes rendering deterministic.
    """
    if num_samples < 1:
        raise ValueError(f"num_samples: expected >= 1, got {num_samples}")
    shape = (*batch_shape, num_samples)
    u = torch.rand(shape, device=device, dtype=dtype) if perturb else torch.full(shape, 0.5, device=device, dtype=dtype)
    if isinstance(near, torch.Tensor) or isinstance(far, torch.Tensor):
        near_t = torch.as_tensor(near, device=device, dtype=dtype)[..., None]
        far_t = torch.as_tensor(far, device=device, dtype=dtype)[..., None]
        bins = torch.arange(num_samples, device=device, dtype=dtype)
        return near_t + (bins + u) / num_samples * (far_t - near_t)
    if not 0 <= near < far:
        raise ValueError(f"expected 0 <= near < far, got near={near}, far={far}")
    edges = torch.linspace(near, far, num_samples + 1, device=device, dtype=dtype)
    lower, width = edges[:-1], edges[1:] - edges[:-1]
    return lower + u * width


def sample_pdf(t: torch.Tensor, weights: torch.Tensor, num_samples: int, *, deterministic: bool) -> torch.Tensor:
    """Hierarchical sampling: ``num_samples`` distances per ray drawn from the piecewise-constant pdf of
    ``weights`` over the bins between consecutive coarse samples ``t`` (NeRF section 5.2).

    Args:
        t: ``(..., S)`` sorted coarse distances.
        weights: ``(..., S)`` compositing weights of those samples (detached by the caller).
        num_samples: samples to draw per ray.
        deterministic: use evenly spaced quantiles instead of uniform random ones.

    Returns:
        ``(..., num_samples)`` distances inside ``[t[..., 0], t[..., -1]]``, sorted.
    """
    mids = 0.5 * (t[..., 1:] + t[..., :-1])  # (..., S-1) bin edges
    w = weights[..., 1:-1] + 1e-5  # the bins between the edges; epsilon keeps the pdf proper on empty rays
    pdf = w / w.sum(dim=-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[..., :1]), torch.cumsum(pdf, dim=-1)], dim=-1)  # (..., S-1)
    shape = (*cdf.shape[:-1], num_samples)
    if deterministic:
        u = torch.linspace(0.0, 1.0, num_samples + 2, device=t.device, dtype=t.dtype)[1:-1].expand(shape)
    else:
        u = torch.rand(shape, device=t.device, dtype=t.dtype)
    u = u.contiguous()
    idx = torch.searchsorted(cdf.contiguous(), u, right=True)
    below = (idx - 1).clamp(min=0)
    above = idx.clamp(max=cdf.shape[-1] - 1)
    cdf_lo, cdf_hi = cdf.gather(-1, below), cdf.gather(-1, above)
    edge_lo, edge_hi = mids.gather(-1, below), mids.gather(-1, above)
    denom = torch.where(cdf_hi - cdf_lo < 1e-5, torch.ones_like(cdf_hi), cdf_hi - cdf_lo)
    return edge_lo + (u - cdf_lo) / denom * (edge_hi - edge_lo)


def volume_render(sigma, rgb, t, far: float, background_color=None):
    """Quadrature of eq. (2) over the samples of each ray.

    ``C = sum_i T_i (1 - exp(-sigma_i delta_i)) c_i + (1 - sum_i w_i) * background`` with
    ``T_i = exp(-sum_{j<i} sigma_j delta_j)``; the last interval ends at ``far`` (the integral's upper
    bound alpha_f) rather than at infinity, so light that passes the far bound shows the background.

    Args:
        sigma: ``(..., S)`` density (1/metre); rgb: ``(..., S, 3)``; t: ``(..., S)`` sorted distances.
        far: alpha_f, a float or a ``(...)`` tensor (one per ray); background_color: ``(3,)`` or None for black.

    Returns:
        dict with ``rgb (..., 3)``, ``opacity (..., )`` = sum of weights, ``distance (..., )`` = expected
        termination distance given that the ray terminates, and ``weights (..., S)``.
    """
    far = far[..., None] if isinstance(far, torch.Tensor) else far
    deltas = torch.cat([t[..., 1:] - t[..., :-1], (far - t[..., -1:]).clamp_min(0.0)], dim=-1)
    optical = sigma * deltas
    alpha = 1.0 - torch.exp(-optical)
    # exclusive cumulative sum: transmittance before each sample, computed in log space (no cumprod of
    # (1 - alpha) + eps, which biases long rays).
    transmittance = torch.exp(-(torch.cumsum(optical, dim=-1) - optical))
    weights = alpha * transmittance
    opacity = weights.sum(dim=-1)
    color = (weights[..., None] * rgb).sum(dim=-2)
    if background_color is not None:
        color = color + (1.0 - opacity)[..., None] * background_color
    distance = (weights * t).sum(dim=-1) / opacity.clamp_min(1e-6)
    return {"rgb": color, "opacity": opacity, "distance": distance, "weights": weights}


class NeRFRenderer(nn.Module):
    """Renders rays through a :class:`~deformnet_rl.modules.ConditionalNeRF` (coarse, optionally fine).

    Args:
        field: the conditional field evaluated on the stratified samples.
        config: :class:`RenderingConfig`; keyword overrides may be passed instead or on top.
        fine_field: field for the hierarchical pass (NeRF trains a separate one); when
            ``config.num_importance_samples > 0`` and this is None, ``field`` is reused.

    Forward args:
        origins, directions: ``(..., 3)`` world rays, unit directions.
        deformation_latent: ``(..., deformation_dim)``; appearance_latent: ``(..., appearance_dim)``;
            both broadcastable to ``origins.shape[:-1]``.
        depth_scale: ``(...,)`` factor from ray distance to camera depth (see :func:`rays_through_pixels`);
            None leaves ``depth`` equal to the distance.

    Returns:
        dict of ``rgb (..., 3)``, ``depth (...)`` (camera-frame z, metres, expected over the termination
        distribution), ``opacity (...)``, and when a fine pass runs the coarse ``rgb_coarse``,
        ``opacity_coarse``.

    Examples:
        >>> from deformnet_rl.modules import ConditionalNeRF
        >>> field = ConditionalNeRF(hidden_dim=32, feature_dim=32, color_hidden_dim=16, num_density_layers=2)
        >>> renderer = NeRFRenderer(field, num_samples=16, num_importance_samples=8)
        >>> o = torch.zeros(10, 3); d = torch.nn.functional.normalize(torch.randn(10, 3), dim=-1)
        >>> out = renderer(o, d, torch.zeros(1, 64), torch.zeros(1, 16))
        >>> out["rgb"].shape, out["depth"].shape, sorted(out)
        (torch.Size([10, 3]), torch.Size([10]), ['depth', 'opacity', 'opacity_coarse', 'rgb', 'rgb_coarse'])
    """

    def __init__(self, field: nn.Module, config: RenderingConfig | None = None, fine_field: nn.Module | None = None,
                 **overrides):
        super().__init__()
        config = RenderingConfig(**overrides) if config is None else dataclasses.replace(config, **overrides)
        if not 0 <= config.near < config.far:
            raise ValueError(f"RenderingConfig: expected 0 <= near < far, got near={config.near}, far={config.far}")
        if config.num_samples < 2:
            raise ValueError(f"RenderingConfig.num_samples: expected >= 2, got {config.num_samples}")
        if config.num_importance_samples < 0:
            raise ValueError(
                f"RenderingConfig.num_importance_samples: expected >= 0, got {config.num_importance_samples}"
            )
        bg = torch.as_tensor(config.background_color, dtype=torch.float32)
        if bg.shape != (3,) or bool((bg < 0).any() or (bg > 1).any()):
            raise ValueError(f"RenderingConfig.background_color: expected 3 values in [0, 1], got {config.background_color}")
        self.config = config
        self.field = field
        self.fine_field = fine_field
        self.register_buffer("background_color", bg, persistent=False)
        if config.bounds is not None:
            box = torch.as_tensor(config.bounds, dtype=torch.float32)
            if box.shape != (2, 3) or not bool((box[0] < box[1]).all()):
                raise ValueError(f"RenderingConfig.bounds: expected (lo, hi) with lo < hi per axis, got {config.bounds}")
            self.register_buffer("bounds", box, persistent=False)
        else:
            self.bounds = None

    @property
    def hierarchical(self) -> bool:
        return self.config.num_importance_samples > 0

    def _composite(self, field, origins, directions, t, e_d, e_a, far):
        positions = origins[..., None, :] + t[..., None] * directions[..., None, :]
        sigma, rgb = field(positions, directions, e_d, e_a)
        return volume_render(sigma, rgb, t, far, self.background_color.to(rgb.dtype))

    def ray_interval(self, origins, directions):
        """``(near, far)`` of each ray: the config's floats, or per-ray tensors clipped to ``bounds``."""
        cfg = self.config
        if self.bounds is None:
            return cfg.near, cfg.far
        return ray_box_intersection(origins, directions, self.bounds[0], self.bounds[1], cfg.near, cfg.far)

    def forward(self, origins, directions, deformation_latent, appearance_latent, depth_scale=None):
        cfg = self.config
        jitter = self.training and cfg.perturb
        near, far = self.ray_interval(origins, directions)
        t = sample_stratified(near, far, origins.shape[:-1], cfg.num_samples, perturb=jitter,
                              device=origins.device, dtype=origins.dtype)
        coarse = self._composite(self.field, origins, directions, t, deformation_latent, appearance_latent, far)
        result = coarse
        out = {}
        if self.hierarchical:
            t_fine = sample_pdf(t, coarse["weights"].detach(), cfg.num_importance_samples, deterministic=not jitter)
            t_all, _ = torch.sort(torch.cat([t, t_fine.detach()], dim=-1), dim=-1)
            field = self.fine_field if self.fine_field is not None else self.field
            result = self._composite(field, origins, directions, t_all, deformation_latent, appearance_latent, far)
            out["rgb_coarse"] = coarse["rgb"]
            out["opacity_coarse"] = coarse["opacity"]
        depth = result["distance"] if depth_scale is None else result["distance"] * depth_scale
        out.update(rgb=result["rgb"], depth=depth, opacity=result["opacity"])
        return out


def render_rays(renderer: NeRFRenderer, origins, directions, deformation_latent, appearance_latent,
                depth_scale=None, *, chunk_size: int = 4096):
    """Render rays of any leading shape in chunks of at most ``chunk_size`` rays.

    Peak memory is that of one chunk (samples x field width), whatever the number of rays; gradients
    flow if grad mode is on (wrap in ``torch.no_grad()`` for evaluation). Outputs equal one unchunked
    call when the renderer is deterministic (eval mode).

    Args:
        origins, directions: ``(..., 3)``; latents: ``(..., D)`` broadcastable to ``origins.shape[:-1]``;
        depth_scale: ``(...)`` or None.
        chunk_size: rays per field evaluation.

    Returns:
        the renderer's dict, each entry shaped ``(..., *)`` like one unchunked call.
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size: expected >= 1, got {chunk_size}")
    batch = origins.shape[:-1]
    n = batch.numel()
    o = origins.reshape(n, 3)
    d = directions.expand_as(origins).reshape(n, 3)
    e_d = deformation_latent.expand(*batch, deformation_latent.shape[-1]).reshape(n, -1)
    e_a = appearance_latent.expand(*batch, appearance_latent.shape[-1]).reshape(n, -1)
    s = None if depth_scale is None else depth_scale.expand(batch).reshape(n)
    pieces: dict[str, list[torch.Tensor]] = {}
    for start in range(0, n, chunk_size):
        sl = slice(start, start + chunk_size)
        out = renderer(o[sl], d[sl], e_d[sl], e_a[sl], None if s is None else s[sl])
        for k, v in out.items():
            pieces.setdefault(k, []).append(v)
    return {k: torch.cat(v, dim=0).reshape(*batch, *v[0].shape[1:]) for k, v in pieces.items()}


def render_image(renderer: NeRFRenderer, intrinsics, extrinsics, height: int, width: int,
                 deformation_latent, appearance_latent, *, chunk_size: int = 4096):
    """Render full images ``(..., H, W, *)`` from cameras ``intrinsics (..., 3, 3)``, ``extrinsics (..., 4, 4)``.

    Args:
        deformation_latent: ``(..., deformation_dim)``, appearance_latent: ``(..., appearance_dim)``, with
            the cameras' leading shape or broadcastable to it (e.g. one latent for all views: ``(D,)``).
        chunk_size: rays per field evaluation; bounds memory at any resolution.

    Returns:
        dict of ``rgb (..., H, W, 3)``, ``depth (..., H, W)``, ``opacity (..., H, W)`` (and coarse twins).
    """
    K = cameras.validate_intrinsics(intrinsics)
    T = cameras.validate_extrinsics(extrinsics).to(K.dtype)
    e_d = as_float_tensor(deformation_latent, "deformation_latent").to(K.dtype)
    e_a = as_float_tensor(appearance_latent, "appearance_latent").to(K.dtype)
    check_finite(e_d, "deformation_latent")
    check_finite(e_a, "appearance_latent")
    check_last_dim(e_d, renderer.field.deformation_dim, "deformation_latent", "deformation_dim")
    check_last_dim(e_a, renderer.field.appearance_dim, "appearance_latent", "appearance_dim")
    uv = cameras.pixel_coordinates(height, width, device=K.device, dtype=K.dtype).reshape(height * width, 2)
    o, d, s = rays_through_pixels(K, T, uv)  # (..., H*W, *)
    out = render_rays(renderer, o, d, e_d[..., None, :], e_a[..., None, :], s, chunk_size=chunk_size)
    lead = o.shape[:-2]
    return {k: v.reshape(*lead, height, width, *v.shape[len(lead) + 1:]) for k, v in out.items()}

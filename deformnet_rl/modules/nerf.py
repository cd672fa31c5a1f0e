"""Conditional neural radiance field of the DeformNet decoder.

The field maps a world point ``x`` and a unit viewing direction ``d`` to a volume density and a color,
conditioned on the two halves of the PointNet embedding (paper, section "Conditional NeRF decoder"):

* ``sigma, F = f_den(gamma(x), e_d)``: density and a feature ``F`` (256-d in the paper) from the
  position and the deformation latent only;
* ``c = f_rgb(F, e_a, gamma(d))``: color from that feature, the appearance latent and the direction.

Geometry therefore depends on ``e_d`` alone by construction (``e_a`` never enters ``f_den``), and a change
of ``e_a`` can only change color. Both latents are concatenated to the inputs of their MLPs, as in
NeRF-RL and Nerfies; since a latent is shared by every sample of an observation, its contribution to
the first layer is computed once per observation and broadcast over samples instead of being repeated
for each of them (same maths, fewer FLOPs), and likewise the direction term of ``f_rgb`` once per ray.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import nn

from deformnet_rl._validation import as_float_tensor, check_last_dim

__all__ = ["PositionalEncoding", "ConditionalNeRFConfig", "ConditionalNeRF"]


class PositionalEncoding(nn.Module):
    """NeRF's frequency encoding ``gamma(p) = [p, sin(2^k pi p), cos(2^k pi p)]_{k < L}``.

    Args:
        num_frequencies: ``L``, the number of octaves; ``0`` keeps only the identity (if included).
        include_input: whether ``p`` itself is part of the encoding (NeRF's reference code does this).

    Shapes:
        ``(..., C) -> (..., C * (2 L + include_input))``.

    Examples:
        >>> enc = PositionalEncoding(num_frequencies=4)
        >>> enc(torch.zeros(5, 3)).shape
        torch.Size([5, 27])
        >>> enc.output_dim(3)
        27
    """

    def __init__(self, num_frequencies: int, include_input: bool = True):
        super().__init__()
        if num_frequencies < 0:
            raise ValueError(f"num_frequencies: expected >= 0, got {num_frequencies}")
        if num_frequencies == 0 and not include_input:
            raise ValueError("PositionalEncoding with num_frequencies=0 and include_input=False is empty")
        self.num_frequencies = int(num_frequencies)
        self.include_input = bool(include_input)
        self.register_buffer(
            "frequencies", math.pi * 2.0 ** torch.arange(self.num_frequencies, dtype=torch.float32), persistent=False
        )

    def output_dim(self, input_dim: int) -> int:
        """Width of the encoding of a ``input_dim``-channel input."""
        return input_dim * (2 * self.num_frequencies + int(self.include_input))

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        parts = [p] if self.include_input else []
        if self.num_frequencies:
            scaled = (p[..., None, :] * self.frequencies.to(p.dtype)[:, None]).flatten(-2)  # (..., L*C)
            # one sin over [x, x + pi/2] instead of a sin and a cos: a single elementwise kernel.
            both = torch.sin(torch.cat([scaled, scaled + 0.5 * math.pi], dim=-1))
            parts.append(both)
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]


@dataclass
class ConditionalNeRFConfig:
    """Sizes of the conditional NeRF. Defaults: the paper's 256-d feature ``F`` and NeRF's encodings."""

    deformation_dim: int = 64
    """Size of ``e_d``; must match the encoder's ``deformation_dim``."""
    appearance_dim: int = 16
    """Size of ``e_a``; must match the encoder's ``appearance_dim``."""
    hidden_dim: int = 256
    """Width of the density MLP ``f_den`` (NeRF: 256)."""
    num_density_layers: int = 4
    """Hidden layers of ``f_den`` (NeRF uses 8 on a GPU; 4 keeps CPU training practical)."""
    skip_layer: int | None = None
    """Index of the ``f_den`` layer that gets ``[gamma(x), e_d]`` again as a skip input (NeRF: 4); None: no skip."""
    feature_dim: int = 256
    """Size of the feature ``F`` handed from ``f_den`` to ``f_rgb`` (paper: 256)."""
    color_hidden_dim: int = 128
    """Width of the single hidden layer of ``f_rgb`` (NeRF: 128)."""
    position_frequencies: int = 10
    """Octaves ``L`` of ``gamma(x)`` (NeRF: 10)."""
    direction_frequencies: int = 4
    """Octaves of ``gamma(d)`` (NeRF: 4)."""
    scene_center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """World point mapped to the origin before ``gamma`` (metres)."""
    scene_radius: float = 0.3
    """Half extent of the region of interest (metres): ``x`` is divided by it so the scene spans about
    [-1, 1], the range NeRF's frequencies are chosen for. 0.3 m matches the default rendering bounds."""
    density_bias: float = -1.0
    """Added to the raw density before the softplus, so that an untrained field starts mostly empty."""
    use_view_directions: bool = True
    """Feed ``gamma(d)`` to ``f_rgb`` (view-dependent color); False drops the term."""


class ConditionalNeRF(nn.Module):
    """Density from ``(x, e_d)``, color from ``(F, e_a, d)`` (paper, "Conditional NeRF decoder").

    Args:
        config: sizes, see :class:`ConditionalNeRFConfig`; keyword overrides may be passed instead.

    Forward args:
        positions: ``(..., S, 3)`` float, metres, world frame: ``S`` samples along each ray.
        directions: ``(..., 3)`` unit world-frame viewing directions, one per ray.
        deformation_latent: ``(..., deformation_dim)``, broadcastable to ``positions.shape[:-2]``.
        appearance_latent: ``(..., appearance_dim)``, broadcastable to ``positions.shape[:-2]``.

    Returns:
        ``(density (..., S) >= 0 in 1/metre, rgb (..., S, 3) in [0, 1])``.

    Examples:
        >>> nerf = ConditionalNeRF(ConditionalNeRFConfig(hidden_dim=32, feature_dim=32, color_hidden_dim=16))
        >>> x = torch.rand(2, 100, 8, 3)          # 2 observations, 100 rays, 8 samples
        >>> d = torch.nn.functional.normalize(torch.randn(2, 100, 3), dim=-1)
        >>> e_d, e_a = torch.randn(2, 1, 64), torch.randn(2, 1, 16)
        >>> sigma, rgb = nerf(x, d, e_d, e_a)
        >>> sigma.shape, rgb.shape
        (torch.Size([2, 100, 8]), torch.Size([2, 100, 8, 3]))
    """

    def __init__(self, config: ConditionalNeRFConfig | None = None, **overrides):
        super().__init__()
        # unknown override names raise TypeError from the dataclass constructor / replace.
        config = ConditionalNeRFConfig(**overrides) if config is None else dataclasses.replace(config, **overrides)
        for name in ("deformation_dim", "appearance_dim", "hidden_dim", "feature_dim", "color_hidden_dim"):
            if getattr(config, name) <= 0:
                raise ValueError(f"ConditionalNeRFConfig.{name}: expected > 0, got {getattr(config, name)}")
        if config.num_density_layers < 1:
            raise ValueError(f"ConditionalNeRFConfig.num_density_layers: expected >= 1, got {config.num_density_layers}")
        if config.skip_layer is not None and not 0 < config.skip_layer < config.num_density_layers:
            raise ValueError(
                f"ConditionalNeRFConfig.skip_layer: expected None or in (0, {config.num_density_layers}), "
                f"got {config.skip_layer}"
            )
        if config.scene_radius <= 0:
            raise ValueError(f"ConditionalNeRFConfig.scene_radius: expected > 0, got {config.scene_radius}")
        self.config = config
        self.position_encoding = PositionalEncoding(config.position_frequencies)
        self.direction_encoding = PositionalEncoding(config.direction_frequencies)
        self.register_buffer("scene_center", torch.tensor(config.scene_center, dtype=torch.float32), persistent=False)
        pos_dim = self.position_encoding.output_dim(3)
        dir_dim = self.direction_encoding.output_dim(3)
        H = config.hidden_dim

        # f_den. The first layer (and the skip layer) act on [gamma(x), e_d]; they are split into a
        # position part and a latent part so the latent part runs once per observation.
        self.density_in_position = nn.Linear(pos_dim, H)
        self.density_in_latent = nn.Linear(config.deformation_dim, H, bias=False)
        self.density_hidden = nn.ModuleList()
        self.skip_position = self.skip_latent = None
        for i in range(1, config.num_density_layers):
            self.density_hidden.append(nn.Linear(H, H))
            if i == config.skip_layer:
                self.skip_position = nn.Linear(pos_dim, H, bias=False)
                self.skip_latent = nn.Linear(config.deformation_dim, H, bias=False)
        # sigma and F from two heads rather than one (H, 1 + F) layer: F would then be a strided slice,
        # and every matmul reading it would first copy it to contiguous memory (forward and backward).
        self.density_out = nn.Linear(H, 1)
        self.feature_out = nn.Linear(H, config.feature_dim)

        # f_rgb on [F, e_a, gamma(d)]: F per sample, e_a per observation, gamma(d) per ray.
        self.color_in_feature = nn.Linear(config.feature_dim, config.color_hidden_dim)
        self.color_in_latent = nn.Linear(config.appearance_dim, config.color_hidden_dim, bias=False)
        self.color_in_direction = (
            nn.Linear(dir_dim, config.color_hidden_dim, bias=False) if config.use_view_directions else None
        )
        self.color_out = nn.Linear(config.color_hidden_dim, 3)

    @property
    def deformation_dim(self) -> int:
        return self.config.deformation_dim

    @property
    def appearance_dim(self) -> int:
        return self.config.appearance_dim

    def _check(self, positions, directions, deformation_latent, appearance_latent):
        positions = as_float_tensor(positions, "positions")
        if positions.ndim < 2:
            raise ValueError(f"positions: expected (..., S, 3), got {tuple(positions.shape)}")
        check_last_dim(positions, 3, "positions", "xyz")
        check_last_dim(directions, 3, "directions", "unit world direction")
        check_last_dim(deformation_latent, self.config.deformation_dim, "deformation_latent", "deformation_dim")
        check_last_dim(appearance_latent, self.config.appearance_dim, "appearance_latent", "appearance_dim")
        return positions

    def density(self, positions: torch.Tensor, deformation_latent: torch.Tensor):
        """``f_den``: ``(density (..., S), feature F (..., S, feature_dim))``; depends on ``e_d`` only."""
        lead, H = positions.shape[:-1], self.config.hidden_dim
        x = (positions - self.scene_center.to(positions.dtype)) / self.config.scene_radius
        gx = self.position_encoding(x.reshape(-1, 3))  # (N, P), N = all samples
        latent_term = self.density_in_latent(deformation_latent)[..., None, :]  # (..., 1, H)
        # The samples run through the MLP as one (N, H) matrix. On a (..., S, H) input ``nn.Linear``
        # returns a view of its 2-D result, and an in-place ReLU on a view makes autograd rebuild the whole
        # base in backward (a zero fill and a copy of every hidden layer: 15 % of a step); on 2-D outputs
        # the in-place ReLUs are free and save one (N, H) buffer per layer, since no backward needs the
        # pre-activations.
        h = torch.relu_(self.density_in_position(gx).view(*lead, H) + latent_term).view(-1, H)
        for i, layer in enumerate(self.density_hidden, start=1):
            pre = layer(h)
            if i == self.config.skip_layer:
                skip = self.skip_position(gx).view(*lead, H) + self.skip_latent(deformation_latent)[..., None, :]
                h = torch.relu_(pre.view(*lead, H) + skip).view(-1, H)
            else:
                h = torch.relu_(pre)
        sigma = nn.functional.softplus(self.density_out(h).view(lead) + self.config.density_bias)
        return sigma, self.feature_out(h).view(*lead, self.config.feature_dim)

    def color(self, feature: torch.Tensor, directions: torch.Tensor, appearance_latent: torch.Tensor):
        """``f_rgb``: ``rgb (..., S, 3)`` in [0, 1] from ``F (..., S, F)``, ``d (..., 3)`` and ``e_a``."""
        lead, C = feature.shape[:-1], self.config.color_hidden_dim
        per_ray = self.color_in_latent(appearance_latent)
        if self.color_in_direction is not None:
            per_ray = per_ray + self.color_in_direction(self.direction_encoding(directions))
        # 2-D matmuls and a fresh (not view) tensor under the in-place ReLU, as in density()
        per_sample = self.color_in_feature(feature.reshape(-1, feature.shape[-1])).view(*lead, C)
        h = torch.relu_(per_sample + per_ray[..., None, :]).view(-1, C)
        return torch.sigmoid(self.color_out(h)).view(*lead, 3)

    def forward(self, positions, directions, deformation_latent, appearance_latent):
        positions = self._check(positions, directions, deformation_latent, appearance_latent)
        sigma, feature = self.density(positions, deformation_latent)
        rgb = self.color(feature, directions, appearance_latent)
        return sigma, rgb

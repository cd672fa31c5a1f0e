"""A 2-D CNN over several camera views: the image encoder of the NeRF-RL baseline.

NeRF-RL (Driess et al. 2022) learns a latent of the scene from its RGB views with a NeRF decoder, then runs
RL on that latent. :class:`MultiViewCNNEncoder` is its encoder here: one convolutional trunk shared by the
views, the views' features side by side, and two heads for the deformation and the appearance latents, so
it drops into :class:`~deformnet_rl.objectives.NeRFLoss` (as a ``TensorDictModule`` reading ``rgb``) in place
of the PointNet, with the same conditional NeRF decoding its latents.
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["MultiViewCNNEncoder"]


class MultiViewCNNEncoder(nn.Module):
    """``rgb (*B, V, H, W, 3)`` (uint8 or floats in [0, 1]) ``-> (embedding, e_d, e_a)``.

    Args:
        num_views: ``V``, fixed (the views' features are concatenated in camera order).
        deformation_dim, appearance_dim: sizes of ``e_d`` and ``e_a``; ``embedding = [e_d | e_a]``.
        channels: widths of the stride-2 4x4 convolutions (Dreamer's encoder: 32, 64, 128, 256).
        feature_dim: width of the layer that reads all views.

    Examples:
        >>> enc = MultiViewCNNEncoder(num_views=2, deformation_dim=8, appearance_dim=4, channels=(8, 16))
        >>> emb, e_d, e_a = enc(torch.randint(0, 256, (3, 2, 32, 32, 3), dtype=torch.uint8))
        >>> emb.shape, e_d.shape, e_a.shape
        (torch.Size([3, 12]), torch.Size([3, 8]), torch.Size([3, 4]))
    """

    def __init__(self, num_views: int, deformation_dim: int = 64, appearance_dim: int = 16,
                 channels: tuple[int, ...] = (32, 64, 128, 256), feature_dim: int = 512):
        super().__init__()
        if num_views < 1 or deformation_dim < 1 or appearance_dim < 1 or not channels:
            raise ValueError(f"MultiViewCNNEncoder: expected num_views, deformation_dim, appearance_dim >= 1 and "
                             f"some channels, got {num_views}, {deformation_dim}, {appearance_dim}, {channels}")
        self.num_views = int(num_views)
        self.deformation_dim, self.appearance_dim = int(deformation_dim), int(appearance_dim)
        layers, width = [], 3
        for c in channels:
            layers += [nn.Conv2d(width, c, kernel_size=4, stride=2, padding=1), nn.ELU()]
            width = c
        # a fixed 2x2 grid of each view's last feature map: any resolution, some of where things are
        self.trunk = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(2), nn.Flatten())
        self.views = nn.Sequential(nn.Linear(num_views * width * 4, feature_dim), nn.ELU())
        self.deformation_head = nn.Linear(feature_dim, deformation_dim)
        self.appearance_head = nn.Linear(feature_dim, appearance_dim)

    @property
    def embedding_dim(self) -> int:
        return self.deformation_dim + self.appearance_dim

    def forward(self, rgb: torch.Tensor):
        if rgb.ndim < 4 or rgb.shape[-1] != 3 or rgb.shape[-4] != self.num_views:
            raise ValueError(f"MultiViewCNNEncoder: expected rgb (*B, {self.num_views}, H, W, 3), got {tuple(rgb.shape)}")
        x = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
        if not bool(torch.isfinite(x).all()):
            raise ValueError("MultiViewCNNEncoder: rgb holds NaN or infinite values")
        batch = x.shape[:-4]
        V, H, W = x.shape[-4:-1]
        x = x.reshape(-1, H, W, 3).permute(0, 3, 1, 2)
        feats = self.trunk(x).reshape(*batch, -1)
        h = self.views(feats)
        e_d, e_a = self.deformation_head(h), self.appearance_head(h)
        return torch.cat([e_d, e_a], dim=-1), e_d, e_a

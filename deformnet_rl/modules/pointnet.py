"""PointNet encoder of the colored point cloud (paper, "PointNet encoder"; Qi et al. 2017).

``point_cloud (..., N, 6)`` = xyz (metres) + rgb (in [0, 1]) -> ``embedding = [e_d | e_a]``.

A shared per-point MLP (6 -> 64 -> 128 -> 1024, as in PointNet's classification network without the
input/feature transform nets, which only matter for canonicalising rotated objects; our cameras are
calibrated in a fixed world frame) is followed by a symmetric max-pool, so the embedding does not depend
on the order of the points. Two MLP heads map the pooled feature to the deformation latent ``e_d`` and to
the appearance latent ``e_a``; the embedding is their concatenation, which is the paper's "split".

Two choices differ from the classification PointNet, for this use:

* normalisation is LayerNorm over each point's channels instead of BatchNorm: the encoder runs on a
  single observation inside the MPC loop and on replay batches while training, and LayerNorm gives the
  same function in both (no batch statistics, no train/eval gap);
* the appearance head also receives the per-channel mean and standard deviation of the cloud's colors.
  Lighting changes every point's color a little; max-pooling keeps per-channel extremes, which reflect
  the brightest points rather than the overall shift, while the mean/std give ``e_a`` that shift directly.
  ``color_statistics=False`` removes this path.

By default (``geometry_sees_color=False``) the deformation head reads its own trunk that gets xyz only and
the appearance head a trunk over xyz+rgb, so ``e_d`` cannot carry the lighting at all. The paper's single
shared trunk is ``geometry_sees_color=True``. Measured on the synthetic 2 shapes x 2 lights set: with the
shared trunk the f_rgb branch also read lighting from ``F`` (which depends on ``e_d``), and a latent swap
kept much of the first observation's lighting (mean color (0.45, 0.36, 0.20) against (0.24, 0.20, 0.13) for
the target lighting and (0.62, 0.35, 0.14) for the kept one); splitting the trunks removes that path by
construction, at the price of a second per-point MLP.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from deformnet_rl._validation import as_float_tensor, check_finite

__all__ = ["PointNetEncoderConfig", "PointNetEncoder", "validate_point_cloud"]


def validate_point_cloud(point_cloud, name: str = "point_cloud") -> torch.Tensor:
    """Check a colored cloud ``(..., N, 6)`` (xyz metres, rgb in [0, 1]) and return it as a float tensor.

    Raises:
        TypeError: not a real numeric tensor.
        ValueError: wrong shape, no points, NaN/inf, or colors outside [0, 1] (e.g. uint8-scaled 0..255).
    """
    pc = as_float_tensor(point_cloud, name)
    if pc.ndim < 2 or pc.shape[-1] != 6:
        raise ValueError(f"{name}: expected shape (..., N, 6) = xyz + rgb, got {tuple(pc.shape)}")
    if pc.shape[-2] == 0:
        raise ValueError(f"{name}: empty point cloud (N = 0) in shape {tuple(pc.shape)}")
    check_finite(pc, name)
    rgb = pc[..., 3:]
    lo, hi = float(rgb.min()), float(rgb.max())
    if lo < -1e-4 or hi > 1.0 + 1e-4:
        raise ValueError(f"{name}: rgb channels must lie in [0, 1], got range [{lo:.3g}, {hi:.3g}]")
    return pc


@dataclass
class PointNetEncoderConfig:
    """Sizes of the PointNet encoder. Defaults follow PointNet (Qi et al. 2017) for the trunk."""

    deformation_dim: int = 64
    """Size of the deformation latent ``e_d`` (shape); the RSSM embeds and predicts it."""
    appearance_dim: int = 16
    """Size of the appearance latent ``e_a`` (lighting); smaller, since lighting varies little."""
    point_dims: tuple[int, ...] = (64, 128, 1024)
    """Widths of the shared per-point MLP (PointNet: 64, 128, 1024)."""
    head_dims: tuple[int, ...] = (512, 256)
    """Hidden widths of each latent head (PointNet's classifier: 512, 256)."""
    position_center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Subtracted from xyz before the MLP (metres): the workspace centre."""
    position_scale: float = 0.1
    """xyz is divided by it (metres), so workspace coordinates are about unit size like the colors."""
    color_statistics: bool = True
    """Feed the cloud's color mean and std to the appearance head (see module docstring)."""
    embedding_latents: str = "both"
    """What ``embedding`` (the dynamics' input) holds: ``"both"`` (``[e_d | e_a]``, the paper) or
    ``"deformation"`` (``e_d`` only). Lighting is drawn per episode and stays fixed within it, and no task
    cost depends on it, yet with ``"both"`` it dominated the standardised embedding (measured on
    SyntheticPoke: the start state under different lightings at a mean squared distance of 205, states one
    poke apart under one lighting at about 66), so the RSSM spent itself on it."""
    geometry_sees_color: bool = False
    """True: the paper's single trunk over xyz+rgb for both latents. False (default): ``e_d`` comes from
    an xyz-only trunk, so lighting cannot leak into the deformation latent (see module docstring)."""


# Without autograd (re-encoding a replay buffer, diagnostics, planning) the encoder takes the clouds a few at a
# time, about this many points per chunk. The last point layer's activation is (points x 1024) floats and its bias
# add, LayerNorm and max-pool are memory-bound: 4,096 points (16 MiB) stay in this CPU's 32 MiB last-level cache,
# 65,536 (64 clouds of 1,024, 256 MiB) do not. benchmarks/encoder.py measures it (360 clouds of 1,024 points:
# 1.23 s against 2.14 s by 64 clouds, the same embeddings to the bit; 1.39x at 2,048 points).
NO_GRAD_CHUNK_POINTS = 4096


def _point_mlp(in_dim: int, dims: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, d in enumerate(dims):
        layers += [nn.Linear(in_dim, d), nn.LayerNorm(d)]
        if i < len(dims) - 1:
            # the last ReLU is applied after the max-pool instead (see _pool): ReLU is monotone, so
            # relu(max(x)) == max(relu(x)), on N times fewer elements.
            layers.append(nn.ReLU())
        in_dim = d
    return nn.Sequential(*layers)


def _head(in_dim: int, dims: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for d in dims:
        layers += [nn.Linear(in_dim, d), nn.LayerNorm(d), nn.ReLU()]
        in_dim = d
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class PointNetEncoder(nn.Module):
    """PointNet over ``point_cloud (..., N, 6)`` returning ``(embedding, e_d, e_a)``.

    Args:
        config: :class:`PointNetEncoderConfig`; keyword overrides may be passed instead or on top.

    Forward args:
        point_cloud: ``(..., N, 6)`` float, xyz in metres + rgb in [0, 1]; any leading batch dims.

    Returns:
        ``embedding (..., deformation_dim + appearance_dim)``, ``deformation_latent (..., deformation_dim)``,
        ``appearance_latent (..., appearance_dim)``.

    Examples:
        >>> enc = PointNetEncoder(point_dims=(32, 64), head_dims=(32,))
        >>> emb, e_d, e_a = enc(torch.rand(4, 500, 6))
        >>> emb.shape, e_d.shape, e_a.shape
        (torch.Size([4, 80]), torch.Size([4, 64]), torch.Size([4, 16]))
        >>> module = enc.as_tensordict_module()
        >>> from tensordict import TensorDict
        >>> td = module(TensorDict(point_cloud=torch.rand(2, 3, 500, 6), batch_size=[2, 3]))
        >>> td["embedding"].shape, td["appearance_latent"].shape
        (torch.Size([2, 3, 80]), torch.Size([2, 3, 16]))
    """

    def __init__(self, config: PointNetEncoderConfig | None = None, **overrides):
        super().__init__()
        config = PointNetEncoderConfig(**overrides) if config is None else dataclasses.replace(config, **overrides)
        if config.deformation_dim <= 0 or config.appearance_dim <= 0:
            raise ValueError(
                f"PointNetEncoderConfig: latent sizes must be > 0, got deformation_dim={config.deformation_dim}, "
                f"appearance_dim={config.appearance_dim}"
            )
        if config.embedding_latents not in ("both", "deformation"):
            raise ValueError(f"PointNetEncoderConfig.embedding_latents: expected 'both' or 'deformation', got "
                             f"{config.embedding_latents!r}")
        if not config.point_dims or min(config.point_dims) <= 0:
            raise ValueError(f"PointNetEncoderConfig.point_dims: expected positive widths, got {config.point_dims}")
        if config.position_scale <= 0:
            raise ValueError(f"PointNetEncoderConfig.position_scale: expected > 0, got {config.position_scale}")
        self.config = config
        self.register_buffer(
            "position_center", torch.tensor(config.position_center, dtype=torch.float32), persistent=False
        )
        global_dim = config.point_dims[-1]
        self.trunk = _point_mlp(6 if config.geometry_sees_color else 3, config.point_dims)
        self.appearance_trunk = None if config.geometry_sees_color else _point_mlp(6, config.point_dims)
        stats_dim = 6 if config.color_statistics else 0
        self.deformation_head = _head(global_dim, config.head_dims, config.deformation_dim)
        self.appearance_head = _head(global_dim + stats_dim, config.head_dims, config.appearance_dim)
        # Standardisation of the embedding the dynamics sees (identity until fitted). Between two states one
        # primitive apart the embedding moves by ~1e-4 of its magnitude (measured on SyntheticPoke), so an
        # RSSM trained on the raw embedding fits its constant part and predicts no change.
        self.register_buffer("embedding_loc", torch.zeros(self.embedding_dim))
        self.register_buffer("embedding_scale", torch.ones(()))

    @property
    def deformation_dim(self) -> int:
        return self.config.deformation_dim

    @property
    def appearance_dim(self) -> int:
        return self.config.appearance_dim

    @property
    def embedding_dim(self) -> int:
        if self.config.embedding_latents == "deformation":
            return self.config.deformation_dim
        return self.config.deformation_dim + self.config.appearance_dim

    def _raw_embedding(self, e_d: torch.Tensor, e_a: torch.Tensor) -> torch.Tensor:
        return e_d if self.config.embedding_latents == "deformation" else torch.cat([e_d, e_a], dim=-1)

    @staticmethod
    def _pool(features: torch.Tensor) -> torch.Tensor:
        # symmetric max over points: the permutation invariance of PointNet (Qi et al., section 4.2)
        return torch.relu(features.amax(dim=-2))

    def _in_chunks(self, fn, point_cloud: torch.Tensor):
        """``fn(point_cloud)``, by chunks of about ``NO_GRAD_CHUNK_POINTS`` points when autograd is off.

        Each cloud is encoded on its own, so the result is the one of a single call (the chunks only bound the
        working set). With autograd on (training) it is one call, whose graph backward needs anyway.
        """
        if torch.is_grad_enabled() or not isinstance(point_cloud, torch.Tensor) or point_cloud.ndim < 3:
            return fn(point_cloud)
        lead, tail = point_cloud.shape[:-2], point_cloud.shape[-2:]
        per = max(1, NO_GRAD_CHUNK_POINTS // max(1, tail[0]))
        flat = point_cloud.reshape(-1, *tail)
        if flat.shape[0] <= per:
            return fn(point_cloud)
        parts = [fn(chunk) for chunk in flat.split(per)]
        if isinstance(parts[0], tuple):
            return tuple(torch.cat(p).reshape(*lead, *p[0].shape[1:]) for p in zip(*parts, strict=True))
        return torch.cat(parts).reshape(*lead, *parts[0].shape[1:])

    def forward(self, point_cloud: torch.Tensor):
        return self._in_chunks(self._forward, point_cloud)

    def _forward(self, point_cloud: torch.Tensor):
        pc = validate_point_cloud(point_cloud)
        xyz = (pc[..., :3] - self.position_center.to(pc.dtype)) / self.config.position_scale
        rgb = pc[..., 3:]
        points = torch.cat([xyz, rgb], dim=-1)
        global_geometry = self._pool(self.trunk(points if self.appearance_trunk is None else xyz))
        global_appearance = global_geometry if self.appearance_trunk is None else self._pool(self.appearance_trunk(points))
        if self.config.color_statistics:
            std, mean = torch.std_mean(rgb, dim=-2, correction=0)
            global_appearance = torch.cat([global_appearance, mean, std], dim=-1)
        e_d = self.deformation_head(global_geometry)
        e_a = self.appearance_head(global_appearance)
        embedding = (self._raw_embedding(e_d, e_a) - self.embedding_loc) / self.embedding_scale
        return embedding, e_d, e_a

    def embed(self, point_cloud: torch.Tensor) -> torch.Tensor:
        """``embedding`` alone, equal to ``forward(point_cloud)[0]``: with ``embedding_latents="deformation"``
        and the separate appearance trunk (the defaults) the appearance trunk and head, half of the work,
        are skipped. For re-encoding replay buffers and planning, where ``e_a`` is not needed."""
        return (self._raw(point_cloud) - self.embedding_loc) / self.embedding_scale

    def _raw(self, point_cloud: torch.Tensor) -> torch.Tensor:
        """The embedding before standardisation; ``e_d`` alone (without the appearance trunk) when it is."""
        if self.config.embedding_latents != "deformation" or self.appearance_trunk is None:
            return self._raw_embedding(*self(point_cloud)[1:])
        return self._in_chunks(self._raw_deformation, point_cloud)

    def _raw_deformation(self, point_cloud: torch.Tensor) -> torch.Tensor:
        pc = validate_point_cloud(point_cloud)
        xyz = (pc[..., :3] - self.position_center.to(pc.dtype)) / self.config.position_scale
        return self.deformation_head(self._pool(self.trunk(xyz)))

    @torch.no_grad()
    def fit_embedding_normalization(self, point_clouds: torch.Tensor) -> torch.Tensor:
        """Standardise ``embedding`` over these clouds: per-entry mean removed, one global scale (the RMS
        deviation) so that distances keep their geometry. ``e_d``/``e_a`` (what the NeRF decodes) are
        unchanged; :meth:`latents_from_embedding` undoes it.

        Args:
            point_clouds: ``(B, N, 6)`` with B >= 2 (e.g. every frame of the replay buffer).

        Returns:
            ``(B, embedding_dim)``: the clouds' embeddings under the fitted standardisation, equal to
            ``embed(point_clouds)`` after this call (so a caller that needs both encodes once).
        """
        if point_clouds.ndim != 3 or point_clouds.shape[0] < 2:
            raise ValueError(f"fit_embedding_normalization: expected (B >= 2, N, 6) clouds, got {tuple(point_clouds.shape)}")
        was = self.training
        self.eval()
        raw = self._raw(point_clouds)
        self.train(was)
        loc = raw.mean(0)
        scale = (raw - loc).pow(2).mean().sqrt().clamp_min(1e-8)
        self.embedding_loc.copy_(loc)
        self.embedding_scale.copy_(scale)
        return (raw - self.embedding_loc) / self.embedding_scale

    def latents_from_embedding(self, embedding: torch.Tensor):
        """``(e_d, e_a)`` of a (possibly predicted) standardised ``embedding``, for the NeRF to decode;
        ``e_a`` is None when the embedding holds ``e_d`` only."""
        raw = embedding * self.embedding_scale + self.embedding_loc
        if self.config.embedding_latents == "deformation":
            return raw, None
        return raw[..., : self.deformation_dim], raw[..., self.deformation_dim:]

    def as_tensordict_module(
        self,
        in_key="point_cloud",
        out_keys=("embedding", "deformation_latent", "appearance_latent"),
    ) -> TensorDictModule:
        """Wrap as a ``TensorDictModule`` reading ``in_key`` and writing the three ``out_keys``."""
        out_keys = list(out_keys)
        if len(out_keys) != 3:
            raise ValueError(f"out_keys: expected 3 keys (embedding, deformation, appearance), got {out_keys}")
        return TensorDictModule(self, in_keys=[in_key], out_keys=out_keys)

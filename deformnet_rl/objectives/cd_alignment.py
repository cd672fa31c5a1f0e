"""An auxiliary loss that makes the encoder's embedding distances follow the states' Chamfer distance.

DeformNet plans on the distance between embeddings (``planning.objective=embedding_distance``), but the NeRF loss
only asks the embedding to *render* a state: nothing asks two states that are far apart in CD to be far apart in
the embedding. On Push that rung was broken: the distance between the true next state's embedding and the goal's
ranked the test-goal gains at +0.07 and -0.12 (Spearman, 8 fresh trajectories), and fine-tuning the encoder on
this loss alone raised it to +0.49 and +0.66 (``scripts/cd_alignment_probe.py``, docs/learning.md, session 51).
Written here because no library offers a metric-alignment loss on a TorchRL encoder over particle sets; the CD
itself is the exact k-d-tree figure of :func:`deformnet_rl.diagnostics.pairwise_chamfer`.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from deformnet_rl._validation import check_finite

__all__ = ["ChamferAlignmentLoss", "alignment_error"]


def alignment_error(embedding: torch.Tensor, cost: torch.Tensor) -> torch.Tensor:
    """``mean_ij (d_ij / mean d - c_ij / mean c)^2`` over the pairs ``i < j`` of a batch.

    ``d`` is the Euclidean distance between embeddings, ``c`` the given ``(B, B)`` cost matrix (symmetrised). Both
    are divided by their batch means, so the loss is blind to the embedding's global scale (which the recipe's
    standardisation refits) and asks only that distances be *proportional* to the cost. A batch whose states are
    all equal (every ``c_ij = 0``) carries no ranking and gives 0, still differentiable.
    """
    if embedding.ndim != 2 or embedding.shape[0] < 3:
        raise ValueError(f"alignment_error: expected (B >= 3, D) embeddings (at least 3 pairs), got "
                         f"{tuple(embedding.shape)}")
    B = embedding.shape[0]
    if tuple(cost.shape) != (B, B):
        raise ValueError(f"alignment_error: expected a ({B}, {B}) cost matrix, got {tuple(cost.shape)}")
    iu = torch.triu_indices(B, B, 1, device=embedding.device)
    diff = embedding[iu[0]] - embedding[iu[1]]
    d = (diff.pow(2).sum(-1) + 1e-12).sqrt()  # eps: a repeated state's zero distance keeps a finite gradient
    c = (0.5 * (cost + cost.T))[iu[0], iu[1]].to(d)
    if float(c.mean()) <= 0.0:
        return 0.0 * d.sum()
    return (d / d.mean().clamp_min(1e-8) - c / c.mean()).pow(2).mean()


class ChamferAlignmentLoss(LossModule):
    """``loss_cd_alignment``: the embedding distances of a batch of states made proportional to their CD.

    For a batch of ``B >= 3`` states (point clouds and their simulator particles) it encodes the clouds with
    ``encoder.embed`` (the standardised planning embedding) and returns ``weight *`` :func:`alignment_error`
    against the ``(B, B)`` Chamfer distances between the particle sets. The recipe adds it to the NeRF loss on its
    own batch of stored states (``representation.cd_alignment``); it needs the particles, which only training data
    has, so the encoder still sees only point clouds when it plans.

    Args:
        encoder: a :class:`~deformnet_rl.modules.PointNetEncoder` (anything with ``embed(cloud) -> (B, D)``).
        weight: the loss's multiplier (> 0).
        pairwise_cost: ``(particles_a, particles_b) -> (A, B)`` array of costs in any unit (only ratios matter);
            default (None) :func:`~deformnet_rl.diagnostics.pairwise_chamfer`. Not differentiated.

    Input entries (names settable with :meth:`set_keys`): ``point_cloud (B, N, 6)``, ``particles (B, P, 3)``.

    Returns:
        TensorDict with ``loss_cd_alignment`` (weighted) and the detached ``cd_alignment_error`` (unweighted).

    Examples:
        >>> import torch
        >>> from deformnet_rl.modules import PointNetEncoder
        >>> encoder = PointNetEncoder(point_dims=(16, 32), head_dims=(16,))
        >>> loss = ChamferAlignmentLoss(encoder)
        >>> batch = TensorDict({"point_cloud": torch.rand(6, 128, 6), "particles": torch.rand(6, 64, 3)}, [6])
        >>> out = loss(batch)
        >>> out["loss_cd_alignment"].backward()
    """

    default_keys = {"point_cloud": "point_cloud", "particles": "particles"}

    def __init__(self, encoder: nn.Module, *, weight: float = 1.0,
                 pairwise_cost: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None):
        super().__init__()
        if not (isinstance(weight, (int, float)) and np.isfinite(weight) and weight > 0):
            raise ValueError(f"ChamferAlignmentLoss: weight must be a finite number > 0, got {weight!r}")
        if not hasattr(encoder, "embed"):
            raise TypeError(f"ChamferAlignmentLoss: the encoder needs an embed(point_cloud) method, "
                            f"got {type(encoder).__name__}")
        self.encoder = encoder
        self.weight = float(weight)
        if pairwise_cost is None:
            # here, not at the top: diagnostics imports the objectives package (NeRFLoss's helpers)
            from deformnet_rl.diagnostics import pairwise_chamfer as pairwise_cost
        self.pairwise_cost = pairwise_cost
        self._keys = dict(self.default_keys)

    def set_keys(self, **keys: NestedKey) -> ChamferAlignmentLoss:
        unknown = set(keys) - set(self.default_keys)
        if unknown:
            raise ValueError(f"ChamferAlignmentLoss.set_keys: unknown keys {sorted(unknown)}; "
                             f"expected some of {sorted(self.default_keys)}")
        self._keys.update(keys)
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        clouds = tensordict.get(self._keys["point_cloud"])
        particles = tensordict.get(self._keys["particles"])
        if clouds.ndim != 3 or particles.ndim != 3 or particles.shape[-1] != 3:
            raise ValueError(f"ChamferAlignmentLoss: expected (B, N, 6) clouds and (B, P, 3) particles, got "
                             f"{tuple(clouds.shape)} and {tuple(particles.shape)}")
        if clouds.shape[0] != particles.shape[0] or clouds.shape[0] < 3:
            raise ValueError(f"ChamferAlignmentLoss: expected as many clouds as particle sets and at least 3 "
                             f"(one batch of pairs), got {clouds.shape[0]} and {particles.shape[0]}")
        check_finite(particles, self._keys["particles"])
        p = particles.detach().cpu()
        cost = torch.as_tensor(np.asarray(self.pairwise_cost(p, p)), dtype=torch.float32)
        error = alignment_error(self.encoder.embed(clouds), cost.to(clouds.device))
        return TensorDict({"loss_cd_alignment": self.weight * error, "cd_alignment_error": error.detach()}, [])

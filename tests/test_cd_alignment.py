"""ChamferAlignmentLoss: embedding distances made proportional to the particles' Chamfer distance."""
import numpy as np
import pytest
import torch
from scipy.stats import spearmanr
from tensordict import TensorDict
from torch import nn

from deformnet_rl.diagnostics import pairwise_chamfer
from deformnet_rl.modules import PointNetEncoder
from deformnet_rl.objectives import ChamferAlignmentLoss
from deformnet_rl.objectives.cd_alignment import alignment_error


class _Positions(nn.Module):
    """embed(cloud) = scale * the cloud's first point's x: a 1-d embedding whose distances we choose."""

    def __init__(self, scale: float):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(scale))

    def embed(self, cloud):
        return self.scale * cloud[:, :1, 0]


def _single_points(x):
    """Particle sets of one point each at (x, 0, 0): the CD of two of them is 2 |x_i - x_j|."""
    x = torch.as_tensor(x, dtype=torch.float32)
    particles = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1)[:, None]
    clouds = torch.cat([particles, torch.full_like(particles, 0.5)], -1)
    return TensorDict({"point_cloud": clouds, "particles": particles}, [len(x)])


def test_distances_proportional_to_cd_cost_nothing_whatever_their_scale():
    batch = _single_points([0.0, 0.01, 0.03, 0.07, 0.2])
    for scale in (0.5, 3.0, 400.0):
        out = ChamferAlignmentLoss(_Positions(scale), weight=2.0)(batch)
        assert float(out["cd_alignment_error"]) < 1e-8
        assert float(out["loss_cd_alignment"].detach()) < 2e-8


def test_the_error_is_the_mean_squared_gap_of_the_normalised_pair_distances():
    emb = torch.tensor([[0.0], [1.0], [3.0]])
    cost = torch.tensor([[0.0, 1.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 0.0]])
    d = torch.tensor([1.0, 3.0, 2.0])  # pairs (0,1), (0,2), (1,2)
    expected = (d / d.mean() - 1.0).pow(2).mean()
    assert torch.allclose(alignment_error(emb, cost), expected, atol=1e-6)
    # the weight multiplies the loss, not the reported error
    batch = _single_points([0.0, 0.5, 1.5])  # CD 1, 3, 2 (twice the gaps): the same ranks, a different shape
    out = ChamferAlignmentLoss(_Positions(1.0), weight=3.0)(batch)
    assert torch.allclose(out["loss_cd_alignment"], 3.0 * out["cd_alignment_error"])


def test_a_batch_of_equal_states_gives_zero_and_a_finite_gradient():
    encoder = _Positions(1.0)
    out = ChamferAlignmentLoss(encoder)(_single_points([0.1, 0.1, 0.1, 0.1]))
    out["loss_cd_alignment"].backward()
    assert float(out["loss_cd_alignment"]) == 0.0 and torch.isfinite(encoder.scale.grad).all()
    # two equal states among different ones: the zero distance keeps the gradient finite
    encoder = _Positions(1.0)
    ChamferAlignmentLoss(encoder)(_single_points([0.1, 0.1, 0.3, 0.0]))["loss_cd_alignment"].backward()
    assert torch.isfinite(encoder.scale.grad).all()


def test_training_a_pointnet_on_it_makes_its_distances_rank_the_cd():
    """One random set of particles shifted along x by up to 10 cm, each cloud in a random colour: after the
    alignment the encoder's error has fallen by more than two thirds and its distances rank the pairs by CD."""
    gen = torch.Generator().manual_seed(0)
    n, points = 12, 64
    base = torch.rand(points, 3, generator=gen) * 0.02
    shift = torch.rand(n, generator=gen) * 0.1
    particles = base[None] + torch.stack([shift, torch.zeros(n), torch.zeros(n)], -1)[:, None]
    colours = torch.rand(n, 1, 3, generator=gen).expand(n, points, 3)
    batch = TensorDict({"point_cloud": torch.cat([particles, colours], -1), "particles": particles}, [n])
    torch.manual_seed(0)
    encoder = PointNetEncoder(point_dims=(16, 32), head_dims=(16,), deformation_dim=8, appearance_dim=4)
    loss = ChamferAlignmentLoss(encoder)
    cd = pairwise_chamfer(particles, particles)[np.triu_indices(n, 1)]

    def rho():
        with torch.no_grad():
            e = encoder.embed(batch["point_cloud"])
        return spearmanr(torch.cdist(e, e).numpy()[np.triu_indices(n, 1)], cd).statistic

    before = float(loss(batch)["cd_alignment_error"])
    optim = torch.optim.Adam(encoder.parameters(), lr=3e-3)
    for _ in range(150):
        optim.zero_grad()
        loss(batch)["loss_cd_alignment"].backward()
        optim.step()
    after = float(loss(batch)["cd_alignment_error"])
    assert after < 0.3 * before and rho() > 0.9


def test_the_keys_can_be_renamed():
    batch = _single_points([0.0, 0.01, 0.03])
    renamed = TensorDict({"cloud": batch["point_cloud"], ("next", "particles"): batch["particles"]}, [3])
    loss = ChamferAlignmentLoss(_Positions(1.0)).set_keys(point_cloud="cloud", particles=("next", "particles"))
    assert float(loss(renamed)["cd_alignment_error"]) < 1e-8
    with pytest.raises(ValueError, match=r"unknown keys \['cloudz'\]"):
        loss.set_keys(cloudz="x")


@pytest.mark.parametrize(("make", "message"), [
    (lambda b: b[:2], "at least 3"),
    (lambda b: TensorDict({"point_cloud": b["point_cloud"], "particles": b["particles"][..., :2]}, [4]),
     r"expected \(B, N, 6\) clouds and \(B, P, 3\) particles"),
    (lambda b: b.set("particles", torch.full_like(b["particles"], float("nan"))), "particles: 12 non-finite"),
])
def test_bad_batches_are_named(make, message):
    with pytest.raises(ValueError, match=message):
        ChamferAlignmentLoss(_Positions(1.0))(make(_single_points([0.0, 0.01, 0.03, 0.05])))


def test_bad_arguments_are_named():
    for weight in (0, -1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="weight must be a finite number > 0"):
            ChamferAlignmentLoss(_Positions(1.0), weight=weight)
    with pytest.raises(TypeError, match=r"needs an embed\(point_cloud\) method, got Linear"):
        ChamferAlignmentLoss(nn.Linear(3, 3))
    with pytest.raises(ValueError, match=r"expected \(B >= 3, D\) embeddings"):
        alignment_error(torch.zeros(2, 4), torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"expected a \(3, 3\) cost matrix"):
        alignment_error(torch.zeros(3, 4), torch.zeros(3, 2))

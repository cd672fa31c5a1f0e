"""NeRF-RL's image encoder: shapes, bad input, and training through NeRFLoss like the PointNet."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from deformnet_rl.cameras import intrinsics_from_fov, look_at
from deformnet_rl.modules import ConditionalNeRF, MultiViewCNNEncoder, NeRFRenderer
from deformnet_rl.objectives import NeRFLoss


def test_latents_of_several_views_and_batch_dims():
    enc = MultiViewCNNEncoder(num_views=3, deformation_dim=8, appearance_dim=4, channels=(8, 16), feature_dim=32)
    emb, e_d, e_a = enc(torch.randint(0, 256, (2, 5, 3, 24, 32, 3), dtype=torch.uint8))
    assert emb.shape == (2, 5, 12) and e_d.shape == (2, 5, 8) and e_a.shape == (2, 5, 4)
    assert torch.equal(emb, torch.cat([e_d, e_a], -1))


@pytest.mark.parametrize("rgb, match", [
    (torch.zeros(2, 2, 16, 16, 3), r"expected rgb \(\*B, 3, H, W, 3\)"),
    (torch.zeros(2, 3, 16, 16, 4), r"expected rgb \(\*B, 3, H, W, 3\)"),
    (torch.full((1, 3, 16, 16, 3), float("nan")), "NaN"),
])
def test_bad_views_are_named(rgb, match):
    with pytest.raises(ValueError, match=match):
        MultiViewCNNEncoder(num_views=3, channels=(8,))(rgb)


def test_the_nerf_loss_trains_the_image_encoder():
    torch.manual_seed(0)
    enc = MultiViewCNNEncoder(num_views=2, deformation_dim=8, appearance_dim=4, channels=(8, 16), feature_dim=32)
    module = TensorDictModule(enc, in_keys=["rgb"], out_keys=["embedding", "deformation_latent", "appearance_latent"])
    field = ConditionalNeRF(hidden_dim=16, feature_dim=16, color_hidden_dim=8, num_density_layers=2, deformation_dim=8,
                            appearance_dim=4)
    loss = NeRFLoss(module, NeRFRenderer(field, num_samples=8), num_rays=64)
    eyes = torch.tensor([[0.6, 0.0, 0.2], [-0.6, 0.0, 0.2]])
    td = TensorDict(rgb=torch.randint(0, 256, (3, 2, 16, 16, 3), dtype=torch.uint8),
                    intrinsics=intrinsics_from_fov(0.8, 16, 16).expand(3, 2, 3, 3),
                    extrinsics=look_at(eyes, torch.zeros(2, 3)).expand(3, 2, 4, 4), batch_size=[3])
    loss(td)["loss_rec"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.trunk.parameters())

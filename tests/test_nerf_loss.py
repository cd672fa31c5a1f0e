import pytest
import torch
from tensordict import TensorDict

from deformnet_rl import synthetic
from deformnet_rl.modules import ConditionalNeRF, NeRFRenderer, PointNetEncoder
from deformnet_rl.objectives import NeRFLoss


def _loss(num_rays=64, **renderer_kw):
    encoder = PointNetEncoder(point_dims=(16, 32), head_dims=(16,), deformation_dim=8, appearance_dim=4)
    field = ConditionalNeRF(hidden_dim=16, num_density_layers=2, feature_dim=16, color_hidden_dim=8,
                            deformation_dim=8, appearance_dim=4, position_frequencies=3, direction_frequencies=1)
    return NeRFLoss(encoder, NeRFRenderer(field, num_samples=8, **renderer_kw), num_rays=num_rays)


def _batch(*batch, V=2, H=12, W=16, N=100):
    K, T = synthetic.ring_cameras(num_views=V, image_width=W, image_height=H)
    cloud = torch.cat([torch.randn(*batch, N, 3) * 0.05, torch.rand(*batch, N, 3)], dim=-1)
    return TensorDict(
        point_cloud=cloud,
        rgb=torch.randint(0, 256, (*batch, V, H, W, 3), dtype=torch.uint8),
        intrinsics=K.expand(*batch, V, 3, 3).clone(),
        extrinsics=T.expand(*batch, V, 4, 4).clone(),
        batch_size=list(batch),
    )


def test_nerf_loss_gradients_reach_the_encoder_and_both_fields():
    loss = _loss(num_rays=32, num_importance_samples=4)
    out = loss(_batch(3))
    assert set(out.keys()) == {"loss_rec", "loss_rec_coarse", "psnr", "opacity"}
    (out["loss_rec"] + out["loss_rec_coarse"]).backward()
    for name in ("encoder", "renderer"):
        grads = [p.grad for p in getattr(loss, name).parameters()]
        assert all(g is not None for g in grads), name
        assert sum(float(g.abs().sum()) for g in grads) > 0, name
    assert not out["psnr"].requires_grad


def test_nerf_loss_psnr_is_minus_ten_log10_of_the_mse():
    out = _loss()(_batch(2))
    assert out["psnr"].item() == pytest.approx(-10 * torch.log10(out["loss_rec"].detach()).item(), rel=1e-6)


def test_nerf_loss_writes_the_latents_and_accepts_replay_batches_with_time_dims():
    td = _batch(2, 3)
    out = _loss()(td)
    assert out.batch_size == torch.Size([])
    assert td["embedding"].shape == (2, 3, 12)
    assert td["deformation_latent"].shape == (2, 3, 8) and td["appearance_latent"].shape == (2, 3, 4)


def test_nerf_loss_float_images_equal_their_uint8_twins():
    td = _batch(2)
    loss = _loss()
    torch.manual_seed(3)
    a = loss(td.clone())["loss_rec"]
    td_float = td.clone()
    td_float["rgb"] = td["rgb"].float() / 255.0
    torch.manual_seed(3)
    b = loss(td_float)["loss_rec"]
    assert torch.allclose(a, b)


def test_nerf_loss_reads_renamed_keys_after_set_keys():
    loss = _loss()
    td = _batch(2)
    td.rename_key_("rgb", "pixels")
    td.rename_key_("point_cloud", ("obs", "cloud"))
    with pytest.raises(KeyError, match="rgb"):
        loss(td.clone())
    loss.set_keys(rgb="pixels", point_cloud=("obs", "cloud"), deformation_latent="e_d")
    out = loss(td)
    assert torch.isfinite(out["loss_rec"])
    assert "e_d" in td.keys() and "deformation_latent" not in td.keys()
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(image="rgb")


def test_nerf_loss_uses_a_tensordict_encoder_through_its_keys():
    base = _loss()
    module = base.encoder.as_tensordict_module(out_keys=("emb", "ed", "ea"))
    loss = NeRFLoss(module, base.renderer, num_rays=16)
    with pytest.raises(KeyError, match="did not write 'deformation_latent'"):
        loss(_batch(2))
    loss.set_keys(embedding="emb", deformation_latent="ed", appearance_latent="ea")
    assert torch.isfinite(loss(_batch(2))["loss_rec"])


def test_nerf_loss_draws_rays_across_all_views():
    # one view white, one black, and a renderer that returns black: the mse is then the fraction of rays
    # drawn from the white view, which must be about half for uniform draws over all pixels of all views
    loss = _loss(num_rays=4000)
    td = _batch(1, V=2)
    td["rgb"][:, 0] = 255
    td["rgb"][:, 1] = 0

    class Constant(torch.nn.Module):
        def forward(self, o, d, e_d, e_a, s=None):
            return {"rgb": torch.zeros(*o.shape[:-1], 3), "opacity": torch.zeros(o.shape[:-1]),
                    "depth": torch.zeros(o.shape[:-1])}

    loss.renderer.forward = Constant().forward
    white_fraction = loss(td)["loss_rec"].item()
    assert white_fraction == pytest.approx(0.5, abs=0.03)


@pytest.mark.parametrize(
    "edit, error, match",
    [
        (lambda td: td.set("intrinsics", td["intrinsics"][:, :1].clone()), ValueError, "one camera per view"),
        (lambda td: td.set("extrinsics", td["extrinsics"][:, :1].clone()), ValueError, "one camera per view"),
        (lambda td: td.set("rgb", td["rgb"][:, :, ::2, ::2].clone()), ValueError, "principal point"),
        (lambda td: td.set("rgb", td["rgb"][..., :2].clone()), ValueError, r"rgb: expected shape \(\.\.\., V, H, W, 3\)"),
        (lambda td: td.set("rgb", td["rgb"].float()), ValueError, r"float images must lie in \[0, 1\]"),
        (lambda td: td["point_cloud"].__setitem__((0, 3, 0), float("nan")), ValueError, "point_cloud: 1 non-finite"),
        (lambda td: td.set("point_cloud", td["point_cloud"][..., :3].clone()), ValueError, r"point_cloud: expected shape"),
        (lambda td: td.set("extrinsics", td["extrinsics"] * 2), ValueError, "extrinsics"),
        (lambda td: td.del_("intrinsics"), KeyError, "intrinsics"),
    ],
)
def test_nerf_loss_rejects_bad_inputs(edit, error, match):
    td = _batch(2)
    edit(td)
    with pytest.raises(error, match=match):
        _loss()(td)


def test_nerf_loss_rejects_non_positive_ray_counts():
    with pytest.raises(ValueError, match="num_rays"):
        _loss(num_rays=0)


def test_nerf_loss_trains_a_separate_fine_field_with_the_fine_loss_and_the_coarse_field_with_the_coarse_loss():
    base = _loss(num_rays=32)
    coarse_field = base.renderer.field
    fine_field = ConditionalNeRF(hidden_dim=16, num_density_layers=2, feature_dim=16, color_hidden_dim=8,
                                 deformation_dim=8, appearance_dim=4, position_frequencies=3, direction_frequencies=1)
    renderer = NeRFRenderer(coarse_field, num_samples=8, num_importance_samples=8, fine_field=fine_field)
    loss = NeRFLoss(base.encoder, renderer, num_rays=32)
    out = loss(_batch(2))
    out["loss_rec"].backward()
    # the fine pass alone: the coarse field only chose where to sample (weights detached)
    assert all(p.grad is None for p in coarse_field.parameters())
    assert all(p.grad is not None for p in fine_field.parameters())
    loss.zero_grad()
    out = loss(_batch(2))
    out["loss_rec_coarse"].backward()
    assert all(p.grad is not None for p in coarse_field.parameters())
    assert all(p.grad is None for p in fine_field.parameters())

import pytest
import torch
from tensordict import TensorDict

from deformnet_rl.modules import PointNetEncoder


def _cloud(*batch, n=200):
    xyz = torch.randn(*batch, n, 3) * 0.05
    rgb = torch.rand(*batch, n, 3)
    return torch.cat([xyz, rgb], dim=-1)


def _small(**kw):
    return PointNetEncoder(point_dims=(16, 32, 64), head_dims=(32,), **kw)


def test_pointnet_embedding_is_invariant_to_point_order():
    enc = _small()
    cloud = _cloud(3)
    perm = torch.randperm(cloud.shape[-2])
    emb, _, _ = enc(cloud)
    emb_perm, _, _ = enc(cloud[:, perm])
    assert torch.allclose(emb, emb_perm, atol=1e-5)
    # and it is not a constant function: another cloud gives another embedding
    assert (enc(_cloud(3))[0] - emb).abs().max() > 1e-3


def test_pointnet_embedding_is_the_concatenation_of_the_two_latents():
    enc = _small(deformation_dim=10, appearance_dim=3)
    emb, e_d, e_a = enc(_cloud(2))
    assert emb.shape == (2, 13) and e_d.shape == (2, 10) and e_a.shape == (2, 3)
    assert torch.equal(emb, torch.cat([e_d, e_a], dim=-1))


def test_pointnet_leading_batch_dims_match_item_by_item():
    enc = _small()
    cloud = _cloud(2, 3)
    emb, _, _ = enc(cloud)
    assert emb.shape == (2, 3, 80)
    assert torch.allclose(emb[1, 2], enc(cloud[1, 2])[0], atol=1e-5)


def test_pointnet_tensordict_module_writes_overridable_keys():
    module = _small().as_tensordict_module(in_key="cloud", out_keys=("e", ("latent", "d"), ("latent", "a")))
    td = module(TensorDict(cloud=_cloud(4), batch_size=[4]))
    assert td["e"].shape == (4, 80)
    assert td["latent", "d"].shape == (4, 64) and td["latent", "a"].shape == (4, 16)
    default = _small().as_tensordict_module()
    assert default.in_keys == ["point_cloud"]
    assert default.out_keys == ["embedding", "deformation_latent", "appearance_latent"]


@pytest.mark.parametrize("shared_trunk", [False, True])
def test_pointnet_color_change_moves_the_appearance_latent(shared_trunk):
    enc = _small(geometry_sees_color=shared_trunk)
    cloud = _cloud(1)
    darker = cloud.clone()
    darker[..., 3:] *= 0.5
    _, e_d0, e_a0 = enc(cloud)
    _, _, e_a1 = enc(darker)
    assert (e_a1 - e_a0).abs().max() > 1e-3
    if shared_trunk:  # the paper's single trunk lets color into e_d as well
        assert (enc(darker)[1] - e_d0).abs().max() > 1e-4


def test_pointnet_default_deformation_latent_is_color_blind():
    enc = _small()
    cloud = _cloud(2)
    recolored = cloud.clone()
    recolored[..., 3:] = torch.rand_like(recolored[..., 3:])
    _, e_d0, e_a0 = enc(cloud)
    _, e_d1, e_a1 = enc(recolored)
    assert torch.equal(e_d0, e_d1)
    assert (e_a1 - e_a0).abs().max() > 1e-3


def test_pointnet_gradients_reach_every_parameter():
    enc = _small()
    emb, _, _ = enc(_cloud(2))
    emb.pow(2).sum().backward()
    missing = [n for n, p in enc.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert missing == []


@pytest.mark.parametrize(
    "cloud, error, match",
    [
        (torch.rand(10, 3), ValueError, r"point_cloud: expected shape \(\.\.\., N, 6\).*\(10, 3\)"),
        (torch.rand(0, 6), ValueError, "empty point cloud"),
        (torch.rand(6), ValueError, r"expected shape \(\.\.\., N, 6\)"),
        (torch.full((5, 6), float("nan")), ValueError, "non-finite"),
        (torch.cat([torch.rand(5, 3), torch.full((5, 3), 200.0)], -1), ValueError, r"rgb channels must lie in \[0, 1\]"),
        (torch.zeros(5, 6, dtype=torch.complex64), TypeError, "real numeric"),
    ],
)
def test_pointnet_rejects_bad_clouds(cloud, error, match):
    with pytest.raises(error, match=match):
        _small()(cloud)


@pytest.mark.parametrize("latents, sees_color", [("deformation", False), ("both", False), ("deformation", True)])
def test_embed_equals_the_forward_embedding(latents, sees_color):
    torch.manual_seed(0)
    enc = PointNetEncoder(point_dims=(16, 32), head_dims=(16,), embedding_latents=latents,
                          geometry_sees_color=sees_color)
    clouds = torch.rand(5, 200, 6)
    enc.fit_embedding_normalization(clouds)
    assert float(enc.embedding_scale) != 1.0
    with torch.no_grad():
        assert torch.allclose(enc.embed(clouds), enc(clouds)[0], atol=1e-6)
        assert torch.allclose(enc.embed(clouds[0]), enc(clouds[0])[0], atol=1e-6)


@pytest.mark.parametrize("latents, sees_color", [("deformation", False), ("both", False), ("deformation", True)])
def test_no_grad_chunks_give_the_single_call_values(latents, sees_color, monkeypatch):
    # without autograd the encoder takes a few clouds at a time (pointnet.NO_GRAD_CHUNK_POINTS); each cloud is
    # encoded on its own, so the chunked values are those of one call with autograd on
    import deformnet_rl.modules.pointnet as pointnet

    torch.manual_seed(0)
    enc = PointNetEncoder(point_dims=(16, 32), head_dims=(16,), embedding_latents=latents,
                          geometry_sees_color=sees_color).eval()
    clouds = torch.rand(2, 7, 50, 6)  # leading batch dims (2, 7)
    whole = [t.detach() for t in enc(clouds)]
    raw_whole = enc._raw(clouds).detach()
    monkeypatch.setattr(pointnet, "NO_GRAD_CHUNK_POINTS", 150)  # 3 clouds per chunk: 5 chunks, the last of 2
    with torch.no_grad():
        chunked = enc(clouds)
        raw_chunked = enc._raw(clouds)
    for a, b in zip(chunked, whole, strict=True):
        assert a.shape == b.shape
        assert torch.allclose(a, b, atol=1e-6)
    assert raw_chunked.shape == raw_whole.shape and torch.allclose(raw_chunked, raw_whole, atol=1e-6)
    with torch.no_grad(), pytest.raises(ValueError, match="NaN"):
        enc(torch.cat([clouds, torch.full((2, 1, 50, 6), float("nan"))], 1))


def test_fit_embedding_normalization_returns_the_fitted_embeddings():
    torch.manual_seed(0)
    enc = PointNetEncoder(point_dims=(16, 32), head_dims=(16,), embedding_latents="deformation")
    clouds = torch.rand(6, 80, 6)
    fitted = enc.fit_embedding_normalization(clouds)
    with torch.no_grad():
        assert torch.allclose(fitted, enc.embed(clouds), atol=1e-6)
    assert abs(float(fitted.mean())) < 1e-5 and abs(float(fitted.pow(2).mean().sqrt()) - 1) < 1e-4

import math

import pytest
import torch
from torch import nn

from deformnet_rl import synthetic
from deformnet_rl.modules import ConditionalNeRF, NeRFRenderer, PositionalEncoding, render_image, render_rays
from deformnet_rl.modules.rendering import sample_pdf, sample_stratified, volume_render


def _field(**kw):
    cfg = dict(hidden_dim=32, num_density_layers=3, feature_dim=32, color_hidden_dim=16,
               deformation_dim=8, appearance_dim=4, position_frequencies=4, direction_frequencies=2)
    cfg.update(kw)
    return ConditionalNeRF(**cfg)


class SolidSphereField(nn.Module):
    """Analytic field: a dense sphere of constant color; the latents scale nothing (for rendering tests)."""

    deformation_dim = 1
    appearance_dim = 1

    def __init__(self, center=(0.0, 0.0, 0.0), radius=0.1, density=2000.0, color=(0.2, 0.6, 0.9)):
        super().__init__()
        self.center = torch.tensor(center)
        self.radius = radius
        self.density_value = density
        self.rgb = torch.tensor(color)
        self.max_points_per_call = 0

    def forward(self, positions, directions, deformation_latent, appearance_latent):
        self.max_points_per_call = max(self.max_points_per_call, positions.shape[:-1].numel())
        inside = (positions - self.center).norm(dim=-1) < self.radius
        sigma = inside.to(positions.dtype) * self.density_value
        return sigma, self.rgb.expand(*positions.shape[:-1], 3)


def test_positional_encoding_matches_the_nerf_definition():
    enc = PositionalEncoding(num_frequencies=3)
    p = torch.tensor([[0.1, -0.4, 0.7]])
    out = enc(p)
    expected = [p]
    expected += [torch.sin(math.pi * 2.0**k * p) for k in range(3)]
    expected += [torch.cos(math.pi * 2.0**k * p) for k in range(3)]
    # our layout is [p, sin(all octaves), cos(all octaves)], channels inner
    assert out.shape == (1, 21)
    assert torch.allclose(out, torch.cat(expected, dim=-1), atol=1e-6)


def test_density_depends_on_the_deformation_latent_only():
    field = _field()
    x = torch.rand(2, 10, 5, 3) * 0.2
    d = nn.functional.normalize(torch.randn(2, 10, 3), dim=-1)
    e_d = torch.randn(2, 1, 8)
    sigma0, rgb0 = field(x, d, e_d, torch.randn(2, 1, 4))
    sigma1, rgb1 = field(x, d, e_d, torch.randn(2, 1, 4))
    assert torch.equal(sigma0, sigma1)  # e_a never enters f_den
    assert (rgb0 - rgb1).abs().max() > 1e-4  # but it changes color
    sigma2, _ = field(x, d, torch.randn(2, 1, 8), torch.randn(2, 1, 4))
    assert (sigma2 - sigma0).abs().max() > 1e-5


def test_factorised_first_layers_equal_a_linear_layer_on_the_concatenated_inputs():
    field = _field(num_density_layers=2, use_view_directions=True)
    x = torch.rand(3, 7, 4, 3) * 0.2
    d = nn.functional.normalize(torch.randn(3, 7, 3), dim=-1)
    e_d, e_a = torch.randn(3, 7, 8), torch.randn(3, 7, 4)
    sigma, rgb = field(x, d, e_d, e_a)
    # reference: f_den(gamma(x), e_d) and f_rgb(F, e_a, gamma(d)) with explicitly concatenated inputs
    gx = field.position_encoding((x - field.scene_center) / field.config.scene_radius)
    gd = field.direction_encoding(d)[..., None, :].expand(*x.shape[:-1], -1)
    w_in = torch.cat([field.density_in_position.weight, field.density_in_latent.weight], dim=1)
    h = torch.relu(nn.functional.linear(torch.cat([gx, e_d[..., None, :].expand(*x.shape[:-1], -1)], -1),
                                        w_in, field.density_in_position.bias))
    h = torch.relu(field.density_hidden[0](h))
    feature = field.feature_out(h)
    w_rgb = torch.cat([field.color_in_feature.weight, field.color_in_latent.weight,
                       field.color_in_direction.weight], dim=1)
    hc = torch.relu(nn.functional.linear(torch.cat([feature, e_a[..., None, :].expand(*x.shape[:-1], -1), gd], -1),
                                         w_rgb, field.color_in_feature.bias))
    assert torch.allclose(sigma, nn.functional.softplus(field.density_out(h)[..., 0] - 1.0), atol=1e-5)
    assert torch.allclose(rgb, torch.sigmoid(field.color_out(hc)), atol=1e-5)


def _graph_node_names(*outputs):
    seen, stack, names = set(), [o.grad_fn for o in outputs], []
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        names.append(type(node).__name__)
        stack.extend(next_fn for next_fn, _ in node.next_functions)
    return names


@pytest.mark.parametrize("skip_layer", [None, 2])
def test_field_backward_has_no_copy_slices_and_matches_the_out_of_place_reference(skip_layer):
    # An in-place ReLU on a view (nn.Linear's output on a >2-D input is one) makes autograd rebuild the
    # base in backward (CopySlices: a zero fill and a copy per layer); the field runs its MLP on 2-D
    # matrices so that never happens. Its gradients equal an out-of-place evaluation of the same layers.
    torch.manual_seed(0)
    field = _field(num_density_layers=3, skip_layer=skip_layer)
    x = (torch.rand(2, 5, 6, 3) * 0.2).requires_grad_()
    d = nn.functional.normalize(torch.randn(2, 5, 3), dim=-1)
    e_d, e_a = torch.randn(2, 1, 8, requires_grad=True), torch.randn(2, 1, 4, requires_grad=True)
    sigma, rgb = field(x, d, e_d, e_a)
    assert "CopySlices" not in _graph_node_names(sigma, rgb)
    grads = torch.autograd.grad((sigma.square().sum() + rgb.sum()), (x, e_d, e_a, *field.parameters()))

    def reference(x, e_d, e_a):
        gx = field.position_encoding((x - field.scene_center) / field.config.scene_radius)
        h = torch.relu(field.density_in_position(gx) + field.density_in_latent(e_d)[..., None, :])
        for i, layer in enumerate(field.density_hidden, start=1):
            pre = layer(h)
            if i == skip_layer:
                pre = pre + field.skip_position(gx) + field.skip_latent(e_d)[..., None, :]
            h = torch.relu(pre)
        s = nn.functional.softplus(field.density_out(h)[..., 0] - 1.0)
        per_ray = field.color_in_latent(e_a) + field.color_in_direction(field.direction_encoding(d))
        c = torch.sigmoid(field.color_out(torch.relu(field.color_in_feature(field.feature_out(h))
                                                     + per_ray[..., None, :])))
        return s, c

    s_ref, c_ref = reference(x, e_d, e_a)
    assert torch.allclose(sigma, s_ref, atol=1e-6) and torch.allclose(rgb, c_ref, atol=1e-6)
    ref_grads = torch.autograd.grad((s_ref.square().sum() + c_ref.sum()), (x, e_d, e_a, *field.parameters()))
    for g, r in zip(grads, ref_grads, strict=True):
        assert torch.allclose(g, r, atol=1e-5)


def test_field_rejects_latents_of_the_wrong_size():
    field = _field()
    with pytest.raises(ValueError, match=r"deformation_latent: expected last dimension 8"):
        field(torch.rand(4, 5, 3), torch.rand(4, 3), torch.rand(4, 7), torch.rand(4, 4))
    with pytest.raises(ValueError, match=r"positions: expected last dimension 3"):
        field(torch.rand(4, 5, 2), torch.rand(4, 3), torch.rand(4, 8), torch.rand(4, 4))


def test_volume_render_matches_the_closed_form_of_a_uniform_slab():
    # constant density s on [a, b] inside [near, far]: opacity = 1 - exp(-s (b - a)), eq. (2)
    near, far, a, b, s = 0.0, 1.0, 0.3, 0.5, 4.0
    t = sample_stratified(near, far, (1,), 4000, perturb=False)
    sigma = torch.where((t > a) & (t < b), torch.full_like(t, s), torch.zeros_like(t))
    rgb = torch.tensor([0.2, 0.4, 0.8]).expand(1, 4000, 3)
    out = volume_render(sigma, rgb, t, far, torch.tensor([1.0, 1.0, 1.0]))
    opacity = 1 - math.exp(-s * (b - a))
    assert out["opacity"].item() == pytest.approx(opacity, abs=2e-3)
    expected = opacity * torch.tensor([0.2, 0.4, 0.8]) + (1 - opacity)
    assert torch.allclose(out["rgb"][0], expected, atol=2e-3)
    # expected termination distance of an exponential truncated to [a, b]
    mean = a + 1 / s - (b - a) * math.exp(-s * (b - a)) / opacity
    assert out["distance"].item() == pytest.approx(mean, abs=2e-3)


def test_stratified_samples_fall_one_per_bin():
    t = sample_stratified(0.2, 0.6, (500,), 8, perturb=True)
    bins = torch.floor((t - 0.2) / 0.05)
    assert torch.equal(bins, torch.arange(8.0).expand(500, 8))
    centres = sample_stratified(0.2, 0.6, (1,), 8, perturb=False)
    assert torch.allclose(centres, 0.2 + 0.05 * (torch.arange(8.0) + 0.5))


def test_importance_samples_concentrate_where_the_coarse_weights_are():
    t = sample_stratified(0.0, 1.0, (200,), 32, perturb=False)
    weights = torch.zeros(200, 32)
    weights[:, 20] = 1.0  # all mass on the sample at t = 0.640625
    fine = sample_pdf(t, weights, 64, deterministic=False)
    # the bin of that weight spans the midpoints around it
    lo, hi = 0.5 * (t[0, 19] + t[0, 20]), 0.5 * (t[0, 20] + t[0, 21])
    inside = ((fine >= lo) & (fine <= hi)).float().mean()
    assert inside > 0.95


def _sphere_scene(H=24, W=24):
    K, T = synthetic.ring_cameras(num_views=2, image_width=W, image_height=H, fov_y=0.6)
    gt = synthetic.render_rgbd(synthetic.Sphere((0.0, 0.0, 0.0), 0.1), K, T, H, W)
    return K, T, gt


def test_rendered_depth_is_camera_z_of_the_surface():
    H = W = 24
    K, T, gt = _sphere_scene(H, W)
    renderer = NeRFRenderer(SolidSphereField(), num_samples=256).eval()
    out = render_image(renderer, K, T, H, W, torch.zeros(1), torch.zeros(1))
    mask = gt["mask"]
    # opaque where the ray hits the sphere, transparent elsewhere
    assert (out["opacity"][mask] > 0.99).all() and (out["opacity"][~mask] < 0.01).all()
    # depth is the camera-frame z, not the distance along the (oblique) ray: 256 samples over 0.6 m
    # leave a quadrature bias below one bin (2.3 mm)
    err = (out["depth"][mask] - gt["depth"][..., 0][mask]).abs()
    assert err.max() < 2.4e-3
    # (a ray-distance depth would be off by (1/cos - 1) * 0.5 m, about 7 mm at the sphere's rim)
    assert torch.allclose(out["rgb"][mask], torch.tensor([0.2, 0.6, 0.9]).expand(int(mask.sum()), 3), atol=0.01)


def test_hierarchical_sampling_locates_the_surface_better_than_the_coarse_pass():
    H = W = 24
    K, T, gt = _sphere_scene(H, W)
    mask = gt["mask"]
    coarse_only = NeRFRenderer(SolidSphereField(), num_samples=16).eval()
    both = NeRFRenderer(SolidSphereField(), num_samples=16, num_importance_samples=32).eval()
    err_coarse = (render_image(coarse_only, K, T, H, W, torch.zeros(1), torch.zeros(1))["depth"][mask]
                  - gt["depth"][..., 0][mask]).abs().mean()
    err_fine = (render_image(both, K, T, H, W, torch.zeros(1), torch.zeros(1))["depth"][mask]
                - gt["depth"][..., 0][mask]).abs().mean()
    assert err_fine < 0.5 * err_coarse


def test_chunked_rendering_equals_unchunked_and_bounds_the_field_batch():
    torch.manual_seed(0)
    field = _field()
    renderer = NeRFRenderer(field, near=0.3, far=0.9, num_samples=12, num_importance_samples=6).eval()
    K, T = synthetic.ring_cameras(num_views=2, image_width=20, image_height=15)
    e_d, e_a = torch.randn(8), torch.randn(4)
    with torch.no_grad():
        full = render_image(renderer, K, T, 15, 20, e_d, e_a, chunk_size=10**6)
        chunked = render_image(renderer, K, T, 15, 20, e_d, e_a, chunk_size=37)
    assert full["rgb"].shape == (2, 15, 20, 3) and full["depth"].shape == (2, 15, 20)
    for key in full:
        assert torch.allclose(full[key], chunked[key], atol=1e-6), key
    probe = SolidSphereField()
    render_image(NeRFRenderer(probe, num_samples=12).eval(), K, T, 15, 20, torch.zeros(1), torch.zeros(1),
                 chunk_size=37)
    assert probe.max_points_per_call == 37 * 12


def test_render_rays_keeps_gradients_across_chunks():
    field = _field()
    renderer = NeRFRenderer(field, num_samples=8)
    o = torch.zeros(30, 3)
    d = nn.functional.normalize(torch.randn(30, 3), dim=-1)
    e_d = torch.randn(8, requires_grad=True)
    out = render_rays(renderer, o, d, e_d, torch.randn(4), chunk_size=7)
    out["rgb"].sum().backward()
    assert e_d.grad is not None and e_d.grad.abs().sum() > 0


def test_renderer_rejects_bad_configs():
    with pytest.raises(ValueError, match="near < far"):
        NeRFRenderer(_field(), near=0.5, far=0.5)
    with pytest.raises(ValueError, match="background_color"):
        NeRFRenderer(_field(), background_color=(2.0, 0.0, 0.0))
    with pytest.raises(TypeError):
        NeRFRenderer(_field(), num_sample=3)
    with pytest.raises(ValueError, match="chunk_size"):
        render_rays(NeRFRenderer(_field()), torch.zeros(2, 3), torch.ones(2, 3), torch.zeros(8), torch.zeros(4),
                    chunk_size=0)

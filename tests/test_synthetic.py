"""Analytic ray-cast scenes: depth, occlusion, shading and ground-truth geometry."""
import math

import pytest
import torch

from deformnet_rl.cameras import intrinsics_from_fov, look_at, project_points, unproject_depth
from deformnet_rl.synthetic import (
    Box,
    Light,
    Sphere,
    render_rgbd,
    ring_cameras,
    sample_surface,
    signed_distance,
    surface_distance,
)


def _front_camera(distance=1.0, size=33, fov=0.6):
    """One camera on the -y axis looking at the origin along +y; world +z is image up."""
    K = intrinsics_from_fov(fov, size, size)
    T = look_at(torch.tensor([0.0, -distance, 0.0]), torch.tensor([0.0, 0.0, 0.0]))
    return K[None], T[None]


def test_ring_cameras_sit_on_the_ring_and_look_at_the_target():
    target = (0.1, -0.2, 0.05)
    K, T = ring_cameras(num_views=6, radius=0.4, height=0.3, target=target, image_width=80, image_height=60)
    assert K.shape == (6, 3, 3) and T.shape == (6, 4, 4)
    eyes = T[:, :3, 3]
    rel = eyes - torch.tensor(target)
    torch.testing.assert_close(rel[:, :2].norm(dim=-1), torch.full((6,), 0.4))
    torch.testing.assert_close(rel[:, 2], torch.full((6,), 0.3))
    # The target projects onto the principal point of every view.
    uv, z = project_points(torch.tensor([target]).expand(6, 1, 3), K, T)
    torch.testing.assert_close(uv[:, 0], torch.tensor([[39.5, 29.5]]).expand(6, 2), atol=1e-4, rtol=0)
    torch.testing.assert_close(z[:, 0], torch.full((6,), math.hypot(0.4, 0.3)), atol=1e-5, rtol=0)


def test_ring_cameras_see_world_up_as_image_up():
    K, T = ring_cameras(num_views=4)
    uv_low, _ = project_points(torch.tensor([[0.0, 0.0, 0.0]]).expand(4, 1, 3), K, T)
    uv_high, _ = project_points(torch.tensor([[0.0, 0.0, 0.05]]).expand(4, 1, 3), K, T)
    assert bool((uv_high[:, 0, 1] < uv_low[:, 0, 1] - 1.0).all())  # smaller row = higher in the image


def test_render_sphere_depth_matches_analytic_centre_and_silhouette():
    K, T = _front_camera(distance=1.0, size=33, fov=0.6)
    out = render_rgbd(Sphere((0.0, 0.0, 0.0), 0.2, (1.0, 1.0, 1.0)), K, T, 33, 33)
    # The central ray hits the sphere's nearest point: depth 1 - r.
    assert float(out["depth"][0, 16, 16, 0]) == pytest.approx(0.8, abs=1e-6)
    # Silhouette radius in pixels: f * r / sqrt(D^2 - r^2) (tangent cone), check the row through the centre.
    f = float(K[0, 0, 0])
    expected = f * 0.2 / math.sqrt(1.0 - 0.04)
    hit_cols = out["mask"][0, 16].nonzero().flatten()
    assert abs((hit_cols.max() - hit_cols.min()) / 2.0 - expected) < 1.0
    assert float(out["depth"][0][~out["mask"][0]].abs().max()) == 0.0


def test_render_nearest_shape_occludes_the_farther_one():
    K, T = _front_camera()
    near = Box((0.0, -0.3, 0.0), (0.05, 0.05, 0.05), (0.0, 1.0, 0.0))
    far = Sphere((0.0, 0.0, 0.0), 0.2, (1.0, 0.0, 0.0))
    for order in ([near, far], [far, near]):
        out = render_rgbd(order, K, T, 33, 33, light=Light(ambient=1.0, intensity=0.0))
        assert float(out["depth"][0, 16, 16, 0]) == pytest.approx(1.0 - 0.35, abs=1e-6)
        assert out["rgb"][0, 16, 16].tolist() == [0, 255, 0]


def test_render_lambertian_shading_of_a_face_facing_the_light():
    K, T = _front_camera()
    box = Box((0.0, 0.0, 0.0), (0.2, 0.2, 0.2), (0.5, 0.4, 0.2))
    # The face towards the camera has normal -y; the light comes from -y rotated 60 degrees: cos = 0.5.
    light = Light(direction=(0.0, -0.5, math.sqrt(3) / 2), color=(1.0, 0.6, 1.0), intensity=0.6, ambient=0.2)
    out = render_rgbd(box, K, T, 33, 33, light=light, background=(0.0, 0.0, 1.0))
    expected = [round(255 * c * (0.2 + 0.6 * 0.5) * lc) for c, lc in zip((0.5, 0.4, 0.2), (1.0, 0.6, 1.0), strict=True)]
    assert out["rgb"][0, 16, 16].tolist() == expected
    assert out["rgb"][0, 0, 0].tolist() == [0, 0, 255]


def test_render_depth_unprojects_onto_the_surface():
    shapes = [Sphere((0.0, 0.0, 0.06), 0.05), Box((0.03, -0.02, 0.02), (0.06, 0.04, 0.02))]
    K, T = ring_cameras(num_views=4, image_width=48, image_height=40)
    out = render_rgbd(shapes, K, T, 40, 48)
    pts = unproject_depth(out["depth"], K, T)[out["mask"]]
    assert len(pts) > 200
    # float32 depth at ~0.6 m carries ~6e-8 m of rounding; 1e-6 m leaves room without hiding errors.
    assert float(surface_distance(shapes, pts).max()) < 1e-6


def test_render_rejects_mismatched_views_and_bad_shapes():
    K, T = ring_cameras(num_views=3)
    with pytest.raises(ValueError, match="number of views"):
        render_rgbd(Sphere((0, 0, 0), 0.1), K[:2], T, 64, 64)
    with pytest.raises(ValueError, match="empty"):
        render_rgbd([], K, T, 64, 64)
    with pytest.raises(TypeError, match=r"shapes\[0\]"):
        render_rgbd(["sphere"], K, T, 64, 64)
    with pytest.raises(ValueError, match="image_height"):
        render_rgbd(Sphere((0, 0, 0), 0.1), K, T, 0, 64)


@pytest.mark.parametrize(
    "make",
    [
        lambda: Sphere((0, 0, 0), -0.1),
        lambda: Sphere((0, 0), 0.1),
        lambda: Sphere((0, 0, float("nan")), 0.1),
        lambda: Box((0, 0, 0), (0.1, 0.0, 0.1)),
        lambda: Box((0, 0, 0), (0.1, 0.1, 0.1), color=(1.2, 0, 0)),
        lambda: Light(direction=(0, 0, 0)),
        lambda: Light(ambient=-0.1),
    ],
)
def test_shapes_and_light_reject_invalid_parameters(make):
    with pytest.raises(ValueError):
        make()


def test_surface_distance_and_signed_distance_hand_computed():
    shapes = [Sphere((0.0, 0.0, 0.0), 0.1), Box((1.0, 0.0, 0.0), (0.1, 0.2, 0.3))]
    pts = torch.tensor(
        [
            [0.0, 0.0, 0.0],  # sphere centre: 0.1 inside
            [0.0, 0.0, 0.25],  # 0.15 above the sphere
            [1.0, 0.0, 0.0],  # box centre: nearest face at 0.1
            [1.3, 0.5, 0.0],  # outside the box corner edge: hypot(0.2, 0.3)
        ]
    )
    torch.testing.assert_close(
        surface_distance(shapes, pts), torch.tensor([0.1, 0.15, 0.1, math.hypot(0.2, 0.3)])
    )
    torch.testing.assert_close(
        signed_distance(shapes, pts), torch.tensor([-0.1, 0.15, -0.1, math.hypot(0.2, 0.3)])
    )
    with pytest.raises(ValueError, match="points"):
        surface_distance(shapes, torch.zeros(4, 2))


def test_sample_surface_is_on_exposed_surface_area_weighted_and_seeded():
    shapes = [Box((0.0, 0.0, 0.0), (0.1, 0.1, 0.1)), Sphere((2.0, 0.0, 0.0), 0.1)]
    pts = sample_surface(shapes, 4000, seed=3)
    assert pts.shape == (4000, 3) and pts.dtype == torch.float32
    assert float(surface_distance(shapes, pts).max()) < 1e-6
    # Area ratio box : sphere = 0.24 : 0.04 pi -> box fraction 0.6564; binomial std at n=4000 is 0.0075.
    box_fraction = float((pts[:, 0] < 1.0).float().mean())
    assert abs(box_fraction - 0.24 / (0.24 + 0.04 * math.pi)) < 0.03
    torch.testing.assert_close(sample_surface(shapes, 4000, seed=3), pts)
    assert not torch.equal(sample_surface(shapes, 4000, seed=4), pts)


def test_sample_surface_skips_parts_buried_in_another_shape():
    shapes = [Sphere((0.0, 0.0, 0.0), 0.1), Box((0.0, 0.0, -0.1), (0.2, 0.2, 0.1))]  # lower half buried
    pts = sample_surface(shapes, 2000)
    assert float(signed_distance(shapes, pts).abs().max()) < 1e-6
    on_sphere = (pts.norm(dim=-1) - 0.1).abs() < 1e-6
    assert bool((pts[on_sphere, 2] >= -1e-6).all())
    # A sphere entirely inside a box contributes no sample.
    inner = sample_surface([Sphere((0, 0, 0), 0.05), Box((0, 0, 0), (0.2, 0.2, 0.2))], 500)
    torch.testing.assert_close(inner.abs().amax(-1), torch.full((500,), 0.2))


def test_many_spheres_render_identically_to_one_sphere_at_a_time():
    from deformnet_rl import synthetic

    g = torch.Generator().manual_seed(3)
    centers = (torch.rand(150, 3, generator=g) - 0.5) * 0.1
    spheres = [synthetic.Sphere(tuple(c.tolist()), 0.006, (0.2 + 0.5 * i / 150, 0.4, 0.6)) for i, c in enumerate(centers)]
    box = synthetic.Box((0.0, 0.0, -0.06), (0.1, 0.1, 0.005), (0.5, 0.5, 0.5))
    K, T = synthetic.ring_cameras(num_views=2, radius=0.2, height=0.15, image_width=24, image_height=24)
    o, d = synthetic.camera_rays(K.double(), T.double(), 24, 24, normalize=False)
    fast = synthetic._intersect([*spheres, box], o, d)
    slow_t = torch.full(o.shape[:-1], float("inf"), dtype=o.dtype)
    slow_n = torch.zeros_like(o)
    for s in [*spheres, box]:
        t, n = synthetic._ray_sphere(o, d, s) if isinstance(s, synthetic.Sphere) else synthetic._ray_box(o, d, s)
        closer = t < slow_t
        slow_t = torch.where(closer, t, slow_t)
        slow_n = torch.where(closer[..., None], n, slow_n)
    hit = torch.isfinite(slow_t)
    assert int(hit.sum()) > 100
    torch.testing.assert_close(fast[0], slow_t)
    torch.testing.assert_close(fast[1][hit], slow_n[hit])

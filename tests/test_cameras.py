"""OpenCV pinhole maths: conventions, round trips and input checks."""
import math

import pytest
import torch

from deformnet_rl.cameras import (
    camera_rays,
    intrinsics_from_fov,
    look_at,
    pixel_coordinates,
    pixel_rays,
    project_points,
    unproject_depth,
    validate_extrinsics,
    validate_intrinsics,
)


def _random_rigid(n, generator):
    q, _ = torch.linalg.qr(torch.randn(n, 3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.linalg.det(q))[:, None, None]  # det +1
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = q
    T[:, :3, 3] = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    return T


def test_look_at_builds_opencv_frame_hand_computed():
    # Camera on +x looking at the origin with z up: forward -x, image right is world +y, image down is -z.
    T = look_at(torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 0.0]))
    expected = torch.tensor(
        [[0.0, 0.0, -1.0, 1.0], [1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    )
    torch.testing.assert_close(T, expected)


def test_look_at_puts_target_ahead_and_up_at_the_top_of_the_image():
    eyes = torch.tensor([[0.5, 0.2, 0.4], [-0.3, 0.6, 0.1], [0.0, -0.7, 0.9]])
    target = torch.tensor([0.05, -0.02, 0.03])
    T = look_at(eyes, target.expand_as(eyes))
    validate_extrinsics(T)  # orthonormal, det +1
    K = intrinsics_from_fov(0.9, 64, 48)
    uv, z = project_points(target.expand(3, 1, 3), K, T)
    torch.testing.assert_close(uv[:, 0], torch.tensor([[31.5, 23.5]]).expand(3, 2), atol=1e-4, rtol=0)
    torch.testing.assert_close(z[:, 0], (eyes - target).norm(dim=-1))
    above, _ = project_points((target + torch.tensor([0.0, 0.0, 0.02])).expand(3, 1, 3), K, T)
    assert bool((above[:, 0, 1] < uv[:, 0, 1]).all())  # smaller row = higher in the image
    # Horizontal image axis: a point to the camera's right (forward x up) has a larger column.
    fwd = target - eyes
    right = torch.linalg.cross(fwd, torch.tensor([0.0, 0.0, 1.0]).expand_as(fwd))
    right = 0.01 * right / right.norm(dim=-1, keepdim=True)
    side, _ = project_points((target + right)[:, None], K, T)
    assert bool((side[:, 0, 0] > uv[:, 0, 0]).all())


def test_look_at_rejects_degenerate_views():
    with pytest.raises(ValueError, match="coincide"):
        look_at(torch.zeros(3), torch.zeros(3))
    with pytest.raises(ValueError, match="parallel to up"):
        look_at(torch.tensor([0.0, 0.0, 1.0]), torch.zeros(3))


def test_intrinsics_from_fov_matches_field_of_view():
    K = intrinsics_from_fov(0.8, 80, 60)
    f = 30.0 / math.tan(0.4)
    torch.testing.assert_close(K, torch.tensor([[f, 0.0, 39.5], [0.0, f, 29.5], [0.0, 0.0, 1.0]]))
    # The top image edge (row -0.5) is fov/2 above the optical axis.
    _, d = pixel_rays(K, torch.eye(4), torch.tensor([[39.5, -0.5]]))
    assert float(torch.atan2(-d[0, 1], d[0, 2])) == pytest.approx(0.4, abs=1e-6)
    with pytest.raises(ValueError, match="fov_y"):
        intrinsics_from_fov(3.5, 10, 10)


def test_pixel_coordinates_are_u_column_v_row():
    uv = pixel_coordinates(2, 3)
    assert uv.shape == (2, 3, 2)
    assert uv[1, 2].tolist() == [2.0, 1.0]
    with pytest.raises(ValueError, match="image size"):
        pixel_coordinates(0, 3)


def test_unproject_depth_hand_computed():
    K = torch.tensor([[100.0, 0.0, 1.0], [0.0, 200.0, 0.5], [0.0, 0.0, 1.0]])
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    depth = torch.full((2, 3), 2.0)
    pts = unproject_depth(depth, K, T)
    assert pts.shape == (2, 3, 3)
    # Pixel (row 1, column 2): x = (2 - 1) / 100 * 2, y = (1 - 0.5) / 200 * 2, z = 2, then + t.
    torch.testing.assert_close(pts[1, 2], torch.tensor([1.02, 2.005, 5.0]))
    torch.testing.assert_close(unproject_depth(depth[..., None], K, T), pts)


def test_project_inverts_unproject_for_random_cameras():
    g = torch.Generator().manual_seed(0)
    V, Hh, Ww = 3, 7, 11  # non-square on purpose
    T = _random_rigid(V, g)
    K = torch.tensor([[90.0, 0.05, 4.0], [0.0, 80.0, 2.5], [0.0, 0.0, 1.0]], dtype=torch.float64).expand(V, 3, 3)
    depth = 0.3 + torch.rand(V, Hh, Ww, 1, generator=g, dtype=torch.float64)
    pts = unproject_depth(depth, K, T)
    uv, z = project_points(pts.reshape(V, -1, 3), K, T)
    torch.testing.assert_close(uv, pixel_coordinates(Hh, Ww, dtype=torch.float64).reshape(1, -1, 2).expand(V, -1, 2))
    torch.testing.assert_close(z, depth.reshape(V, -1))


def test_rays_hit_unprojected_points_at_their_depth():
    g = torch.Generator().manual_seed(1)
    T = _random_rigid(2, g).float()
    K = intrinsics_from_fov(1.0, 6, 4).expand(2, 3, 3)
    depth = 0.5 + torch.rand(2, 4, 6, generator=g)
    o, d = camera_rays(K, T, 4, 6, normalize=False)
    assert o.shape == d.shape == (2, 4, 6, 3)
    torch.testing.assert_close(o + depth[..., None] * d, unproject_depth(depth, K, T))
    _, d_unit = camera_rays(K, T, 4, 6)
    torch.testing.assert_close(d_unit.norm(dim=-1), torch.ones(2, 4, 6))
    torch.testing.assert_close(d_unit, d / d.norm(dim=-1, keepdim=True))


def test_unproject_depth_is_differentiable():
    depth = torch.full((1, 2, 2), 1.0, requires_grad=True)
    K = intrinsics_from_fov(1.0, 2, 2)[None]
    pts = unproject_depth(depth, K, torch.eye(4)[None])
    pts[..., 2].sum().backward()
    torch.testing.assert_close(depth.grad, torch.ones(1, 2, 2))


@pytest.mark.parametrize(
    ("K", "match"),
    [
        (torch.eye(4), r"intrinsics: expected shape \(\.\.\., 3, 3\), got \(4, 4\)"),
        (torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 1, 1]]), "last row"),
        (torch.tensor([[-1.0, 0, 0], [0, 1, 0], [0, 0, 1]]), "focal lengths"),
        (torch.tensor([[1.0, 0, 0], [0.5, 1, 0], [0, 0, 1]]), "skew"),
        (torch.tensor([[float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]]), "non-finite"),
    ],
)
def test_validate_intrinsics_rejects_ill_formed_matrices(K, match):
    with pytest.raises(ValueError, match=match):
        validate_intrinsics(K)


@pytest.mark.parametrize(
    ("T", "match"),
    [
        (torch.eye(3), r"extrinsics: expected shape \(\.\.\., 4, 4\) camera-to-world, got \(3, 3\)"),
        (torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]), "last row"),
        (torch.diag(torch.tensor([1.0, 1.0, 1.1, 1.0])), "not orthonormal"),
        (torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0])), "reflection"),
        (torch.full((4, 4), float("inf")), "non-finite"),
    ],
)
def test_validate_extrinsics_rejects_ill_formed_matrices(T, match):
    with pytest.raises(ValueError, match=match):
        validate_extrinsics(T)


def test_validate_rejects_non_numeric_input():
    with pytest.raises(TypeError, match="intrinsics"):
        validate_intrinsics("K")

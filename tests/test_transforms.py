"""RGBDToPointCloud / fuse_rgbd on analytically ray-cast scenes (deformnet_rl.synthetic)."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs

from deformnet_rl.cameras import look_at
from deformnet_rl.synthetic import (
    Box,
    Light,
    Sphere,
    _intersect,
    render_rgbd,
    ring_cameras,
    sample_surface,
    surface_distance,
)
from deformnet_rl.transforms import RGBDToPointCloud, farthest_point_sample, fuse_rgbd

# A red sphere resting on a blue box on a grey slab, seen by 4 ring cameras and one oblique camera with an
# off-centre principal point and a non-square image (catches u/v swaps and principal-point mistakes).
SPHERE = Sphere((0.0, 0.0, 0.09), 0.05, (0.9, 0.2, 0.1))
BOX = Box((0.02, -0.01, 0.02), (0.07, 0.05, 0.02), (0.1, 0.3, 0.9))
FLAT = Light(ambient=1.0, intensity=0.0)  # shade = albedo exactly, so colors can be checked against shapes
H, W = 60, 80
BOUNDS = ([-0.1, -0.1, -0.001], [0.1, 0.1, 0.2])


def _cameras():
    K, T = ring_cameras(num_views=4, radius=0.35, height=0.25, target=(0.0, 0.0, 0.04), image_width=W, image_height=H)
    K5 = torch.tensor([[70.0, 0.0, 30.0], [0.0, 72.0, 35.0], [0.0, 0.0, 1.0]])
    T5 = look_at(torch.tensor([0.15, 0.25, 0.3]), torch.tensor([0.01, 0.0, 0.05]))
    return torch.cat([K, K5[None]]), torch.cat([T, T5[None]])


@pytest.fixture(scope="module")
def scene():
    K, T = _cameras()
    obs = render_rgbd([SPHERE, BOX], K, T, H, W, light=FLAT, background=(0.0, 1.0, 0.0))
    return {"rgb": obs["rgb"], "depth": obs["depth"], "intrinsics": K, "extrinsics": T, "mask": obs["mask"]}


def _td(scene, prefix=""):
    return TensorDict({prefix + k: scene[k] for k in ("rgb", "depth", "intrinsics", "extrinsics")})


def test_fused_points_lie_on_the_true_surface(scene):
    points, colors = fuse_rgbd(scene["rgb"], scene["depth"], scene["intrinsics"], scene["extrinsics"])
    assert points.shape == (int(scene["mask"].sum()), 3) and colors.shape == points.shape
    # The ray caster stores the exact camera z of each pixel-centre hit in float32, so the only error left
    # is float32 rounding of coordinates of ~0.5 m (ulp 6e-8): 1e-5 m is 0.3% of the ~3.5 mm pixel
    # footprint at that depth and would still catch any half-pixel or convention error (>= 1 mm).
    err = surface_distance([SPHERE, BOX], points)
    assert float(err.max()) < 1e-5


def test_fusion_of_a_hand_computed_tilted_plane():
    # Depth built without deformnet_rl.cameras: camera at the origin looking along +z (identity
    # extrinsics), pixel (row v, column u) has the ray r = ((u - cx) / fx, (v - cy) / fy, 1), and the plane
    # n . x = c is hit at depth c / (n . r). A half-pixel or u/v mistake moves points off the plane.
    Hh, Ww, fx, fy, cx, cy = 20, 30, 40.0, 45.0, 13.0, 9.5
    n, c = torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64), 0.8
    v, u = torch.meshgrid(torch.arange(Hh, dtype=torch.float64), torch.arange(Ww, dtype=torch.float64), indexing="ij")
    r = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)
    depth = (c / (r @ n)).float()[None, ..., None]
    rgb = torch.zeros(1, Hh, Ww, 3, dtype=torch.uint8)
    rgb[0, :, :, 0] = u.to(torch.uint8)  # red channel = column, to check the pixel each point came from
    rgb[0, :, :, 1] = v.to(torch.uint8)
    K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([0.1, 0.2, 0.3])  # camera-to-world: the camera centre is at t
    pts, colors = fuse_rgbd(rgb, depth, K[None], T[None])
    assert len(pts) == Hh * Ww
    residual = (pts.double() - T[:3, 3].double()) @ n - c
    assert float(residual.abs().max()) < 1e-5
    # Recover each point's pixel from its color and check x grows with the column, y with the row.
    col, row = (colors[:, 0] * 255).round(), (colors[:, 1] * 255).round()
    cam = pts.double() - T[:3, 3].double()
    torch.testing.assert_close(cam[:, 0] / cam[:, 2], (col.double() - cx) / fx)
    torch.testing.assert_close(cam[:, 1] / cam[:, 2], (row.double() - cy) / fy)


def test_fused_colors_match_the_shape_they_lie_on(scene):
    points, colors = fuse_rgbd(scene["rgb"], scene["depth"], scene["intrinsics"], scene["extrinsics"])
    d_sphere = surface_distance([SPHERE], points)
    d_box = surface_distance([BOX], points)
    on_sphere = (d_sphere < 1e-5) & (d_box > 1e-3)
    on_box = (d_box < 1e-5) & (d_sphere > 1e-3)
    assert int(on_sphere.sum()) > 200 and int(on_box.sum()) > 200
    # uint8 rounding: at most half a level off the albedo.
    tol = 0.5 / 255 + 1e-6
    assert float((colors[on_sphere] - torch.tensor(SPHERE.color)).abs().max()) <= tol
    assert float((colors[on_box] - torch.tensor(BOX.color)).abs().max()) <= tol
    # The green background never enters the cloud.
    assert not bool(((colors - torch.tensor([0.0, 1.0, 0.0])).abs().amax(-1) < 1e-3).any())


def test_fused_cloud_covers_every_visible_surface_sample(scene):
    K, T = scene["intrinsics"], scene["extrinsics"]
    points, _ = fuse_rgbd(scene["rgb"], scene["depth"], K, T)
    shapes = [SPHERE, BOX]
    samples = sample_surface(shapes, 1500, seed=1).double()
    best_bound = torch.full((len(samples),), math.inf, dtype=torch.float64)
    for v in range(len(K)):
        eye = T[v, :3, 3].double()
        # Exact visibility: the first hit on the segment eye -> sample is the sample itself (t = 1).
        t, n, _ = _intersect(shapes, eye.expand_as(samples), samples - eye)
        visible = (t - 1.0).abs() < 1e-7
        cam = (samples - eye) @ T[v, :3, :3].double()  # camera frame
        z = cam[:, 2]
        u = K[v, 0, 0] * cam[:, 0] / z + K[v, 0, 2]
        w = K[v, 1, 1] * cam[:, 1] / z + K[v, 1, 2]
        inside = (u > 0.5) & (u < W - 1.5) & (w > 0.5) & (w < H - 1.5)
        view = (eye - samples) / (eye - samples).norm(dim=-1, keepdim=True)
        cos = (n * view).sum(-1)
        ok = visible & inside & (cos > 0.3)
        # The nearest pixel centre is within sqrt(2)/2 px of the sample's projection; on a locally flat
        # surface that is (sqrt(2)/2) * z / f / cos(theta) away on the surface. One full footprint / cos
        # leaves room for curvature and the ~1.5 px near occluding edges.
        f = float(min(K[v, 0, 0], K[v, 1, 1]))
        bound = torch.where(ok, z / f / cos.clamp_min(0.3), torch.full_like(z, math.inf))
        best_bound = torch.minimum(best_bound, bound)
    seen = torch.isfinite(best_bound)
    assert int(seen.sum()) > 800  # most of the exposed surface is seen by at least one of the 5 cameras
    nearest = torch.cdist(samples[seen].float(), points).amin(-1).double()
    ratio = nearest / best_bound[seen]
    assert float(ratio.max()) <= 1.0, float(ratio.max())


def test_transform_output_shape_crop_and_determinism(scene):
    lo, hi = torch.tensor([-0.03, -0.2, 0.0]), torch.tensor([0.2, 0.2, 0.2])
    t = RGBDToPointCloud(700, bounds=(lo, hi), seed=3)
    pc = t(_td(scene))["point_cloud"]
    assert pc.shape == (700, 6) and pc.dtype == torch.float32
    assert bool(((pc[:, :3] >= lo) & (pc[:, :3] <= hi)).all())
    # FPS picks distinct points: no duplicate rows when enough points survive the crop.
    assert len(torch.unique(pc, dim=0)) == 700
    # The crop removed a real part of the scene (the sphere's and box's x < -0.03 side).
    full, _ = fuse_rgbd(scene["rgb"], scene["depth"], scene["intrinsics"], scene["extrinsics"])
    assert float(full[:, 0].min()) < -0.05
    again = RGBDToPointCloud(700, bounds=(lo, hi), seed=3)(_td(scene))["point_cloud"]
    torch.testing.assert_close(again, pc)


def test_fps_spreads_points_better_than_random(scene):
    td = _td(scene)
    full, _ = fuse_rgbd(scene["rgb"], scene["depth"], scene["intrinsics"], scene["extrinsics"])
    def coverage(pc):  # how far the worst-covered fused point is from the sample
        return float(torch.cdist(full, pc[:, :3]).amin(-1).max())
    fps = RGBDToPointCloud(256)(td.clone())["point_cloud"]
    rnd = RGBDToPointCloud(256, sampling="random")(td.clone())["point_cloud"]
    assert coverage(fps) < 0.6 * coverage(rnd)


def test_open3d_and_torch_fps_agree_on_cover_radius(scene):
    td = _td(scene)
    full, _ = fuse_rgbd(scene["rgb"], scene["depth"], scene["intrinsics"], scene["extrinsics"])
    radii = []
    for backend in ("open3d", "torch"):
        pc = RGBDToPointCloud(300, fps_backend=backend)(td.clone())["point_cloud"]
        assert len(torch.unique(pc, dim=0)) == 300
        assert float(surface_distance([SPHERE, BOX], pc[:, :3]).max()) < 1e-5
        radii.append(float(torch.cdist(full, pc[:, :3]).amin(-1).max()))
    # Greedy FPS is a 2-approximation of the optimal cover radius, whatever the start point.
    assert max(radii) < 2.0 * min(radii)


def test_farthest_point_sample_hand_computed_and_masked():
    pts = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [1.0, 0, 0], [0.5, 0, 0], [9.0, 9, 9]])
    valid = torch.tensor([True, True, True, True, False])
    assert farthest_point_sample(pts, 4, valid=valid).tolist() == [0, 2, 3, 1]
    assert farthest_point_sample(pts[None].expand(2, 5, 3), 2, start=torch.tensor([2, 4])).tolist() == [[2, 4], [4, 0]]
    with pytest.raises(ValueError, match="valid points"):
        farthest_point_sample(pts, 5, valid=valid)
    with pytest.raises(ValueError, match="start"):
        farthest_point_sample(pts, 2, valid=valid, start=torch.tensor(4))


def test_too_few_points_are_resampled_with_replacement(scene):
    lo, hi = torch.tensor([-0.1, -0.1, 0.135]), torch.tensor([0.1, 0.1, 0.2])  # only the sphere's cap
    full, _ = fuse_rgbd(scene["rgb"], scene["depth"], scene["intrinsics"], scene["extrinsics"], bounds=(lo, hi))
    m = len(full)
    assert 0 < m < 400
    for sampling in ("fps", "random"):
        pc = RGBDToPointCloud(400, bounds=(lo, hi), sampling=sampling)(_td(scene))["point_cloud"]
        assert pc.shape == (400, 6)
        uniq = torch.unique(pc, dim=0)
        assert len(uniq) == m  # every surviving point is kept, the rest are repeats
        assert torch.equal(torch.unique(torch.cat([full, pc[:, :3]]), dim=0), torch.unique(full, dim=0))


def test_invalid_depth_values_are_dropped(scene):
    td = _td(scene)
    depth = td["depth"].clone()
    hit = scene["mask"]
    flat = depth.view(-1)
    idx = hit.reshape(-1).nonzero().flatten()
    flat[idx[0::3]] = float("nan")
    flat[idx[1::3]] = float("inf")
    td["depth"] = depth
    pts, _ = fuse_rgbd(td["rgb"], td["depth"], td["intrinsics"], td["extrinsics"])
    assert len(pts) == len(idx) - len(idx[0::3]) - len(idx[1::3])
    pc = RGBDToPointCloud(256)(td)["point_cloud"]
    assert bool(torch.isfinite(pc).all())
    assert float(surface_distance([SPHERE, BOX], pc[:, :3]).max()) < 1e-5


def test_statistical_outlier_removal_drops_floating_points(scene):
    td = _td(scene)
    depth = td["depth"].clone()
    # Ten scattered background pixels of view 0 get depths that put them in mid-air, isolated from each
    # other and far from every surface: what stray depth returns of a real sensor look like.
    bg = (~scene["mask"][0]).nonzero()
    bg = bg[torch.randperm(len(bg), generator=torch.Generator().manual_seed(0))[:10]]
    depth[0, bg[:, 0], bg[:, 1], 0] = torch.linspace(0.15, 0.3, 10)
    td["depth"] = depth
    plain = RGBDToPointCloud(2000, sampling="random")(td.clone())["point_cloud"]
    far = surface_distance([SPHERE, BOX], plain[:, :3]) > 0.01
    assert int(far.sum()) > 0  # the floaters are in the cloud without the filter
    cleaned = RGBDToPointCloud(2000, sampling="random", outlier_removal={"nb_neighbors": 8, "std_ratio": 2.0})
    pc = cleaned(td.clone())["point_cloud"]
    assert float(surface_distance([SPHERE, BOX], pc[:, :3]).max()) < 1e-5


def test_leading_batch_dims_fuse_each_element_independently(scene):
    shifted = render_rgbd(
        [Sphere((0.03, 0.0, 0.09), 0.05, SPHERE.color), BOX], scene["intrinsics"], scene["extrinsics"], H, W, light=FLAT
    )
    td_a = _td(scene)
    td_b = td_a.clone()
    td_b["rgb"], td_b["depth"] = shifted["rgb"], shifted["depth"]
    batch = torch.stack([torch.stack([td_a, td_b]), torch.stack([td_b, td_a])])  # batch dims (2, 2)
    t = RGBDToPointCloud(300, fps_backend="torch")
    pc = t(batch)["point_cloud"]
    assert pc.shape == (2, 2, 300, 6)
    shifted_shapes = [Sphere((0.03, 0.0, 0.09), 0.05), BOX]
    for i, j, shapes in ((0, 0, [SPHERE, BOX]), (0, 1, shifted_shapes), (1, 0, shifted_shapes), (1, 1, [SPHERE, BOX])):
        assert float(surface_distance(shapes, pc[i, j, :, :3]).max()) < 1e-5
    # Camera matrices without the batch dims are broadcast.
    batch2 = TensorDict(
        rgb=batch["rgb"], depth=batch["depth"], intrinsics=scene["intrinsics"], extrinsics=scene["extrinsics"]
    )
    assert RGBDToPointCloud(300)(batch2)["point_cloud"].shape == (2, 2, 300, 6)


def test_goal_keys_are_fused_with_their_own_or_shared_cameras(scene):
    goal_shapes = [Box((0.0, 0.0, 0.03), (0.04, 0.04, 0.03), (0.2, 0.8, 0.2))]
    goal = render_rgbd(goal_shapes, scene["intrinsics"], scene["extrinsics"], H, W, light=FLAT)
    td = _td(scene)
    td["goal_rgb"], td["goal_depth"] = goal["rgb"], goal["depth"]
    out = RGBDToPointCloud(200)(td)
    assert out["goal_point_cloud"].shape == (200, 6)
    assert float(surface_distance(goal_shapes, out["goal_point_cloud"][:, :3]).max()) < 1e-5
    torch.testing.assert_close(out["goal_point_cloud"][:, 3:], torch.tensor([[0.2, 0.8, 0.2]]).expand(200, 3), atol=0.5 / 255 + 1e-6, rtol=0)
    # Dedicated goal cameras take precedence over the current ones.
    K2, T2 = ring_cameras(num_views=3, radius=0.3, height=0.3, image_width=40, image_height=30)
    goal2 = render_rgbd(goal_shapes, K2, T2, 30, 40, light=FLAT)
    td2 = _td(scene)
    td2.update({"goal_rgb": goal2["rgb"], "goal_depth": goal2["depth"], "goal_intrinsics": K2, "goal_extrinsics": T2})
    pc2 = RGBDToPointCloud(200)(td2)["goal_point_cloud"]
    assert float(surface_distance(goal_shapes, pc2[:, :3]).max()) < 1e-5
    # Without goal keys nothing is written; with goal_prefix=None they are ignored.
    assert "goal_point_cloud" not in RGBDToPointCloud(50)(_td(scene)).keys()
    assert "goal_point_cloud" not in RGBDToPointCloud(50, goal_prefix=None)(_td(scene).update(td2.select("goal_rgb", "goal_depth"))).keys()


def test_custom_keys_and_next_entry_of_replay_samples(scene):
    td = TensorDict(K=scene["intrinsics"], T=scene["extrinsics"])
    td["cams", "color"], td["cams", "z"] = scene["rgb"], scene["depth"]
    td["next"] = td.clone()
    t = RGBDToPointCloud(100, in_keys=[("cams", "color"), ("cams", "z"), "K", "T"], out_keys=[("cams", "cloud")])
    out = t(td)
    assert out["cams", "cloud"].shape == (100, 6)
    assert out["next", "cams", "cloud"].shape == (100, 6)


def test_observation_spec_gets_point_cloud_specs(scene):
    spec = Composite(
        rgb=Unbounded(shape=(3, 5, H, W, 3), dtype=torch.uint8),
        depth=Unbounded(shape=(3, 5, H, W, 1)),
        goal_rgb=Unbounded(shape=(3, 5, H, W, 3), dtype=torch.uint8),
        shape=(3,),
    )
    out = RGBDToPointCloud(128, bounds=BOUNDS).transform_observation_spec(spec.clone())
    assert isinstance(out["point_cloud"], Bounded) and out["point_cloud"].shape == (3, 128, 6)
    torch.testing.assert_close(out["point_cloud"].space.low[0, 0], torch.tensor([-0.1, -0.1, -0.001, 0.0, 0.0, 0.0]))
    torch.testing.assert_close(out["point_cloud"].space.high[0, 0], torch.tensor([0.1, 0.1, 0.2, 1.0, 1.0, 1.0]))
    assert out["goal_point_cloud"].shape == (3, 128, 6)
    free = RGBDToPointCloud(64).transform_observation_spec(spec.clone())
    assert isinstance(free["point_cloud"], Unbounded) and free["point_cloud"].dtype == torch.float32
    bad = Composite(rgb=Unbounded(shape=(5, H, W, 3), dtype=torch.float32))
    with pytest.raises(TypeError, match="uint8"):
        RGBDToPointCloud(64).transform_observation_spec(bad)
    with pytest.raises(KeyError, match="rgb"):
        RGBDToPointCloud(64).transform_observation_spec(Composite(depth=Unbounded(shape=(5, H, W, 1))))


class _RGBDEnv(EnvBase):
    """A tiny env whose sphere moves along x with the action; observations are ray-cast RGB-D views."""

    def __init__(self):
        super().__init__(batch_size=())
        self.K, self.T = ring_cameras(num_views=4, radius=0.35, height=0.25, image_width=32, image_height=24)
        self.observation_spec = Composite(
            rgb=Bounded(0, 255, shape=(4, 24, 32, 3), dtype=torch.uint8),
            depth=Unbounded(shape=(4, 24, 32, 1)),
            intrinsics=Unbounded(shape=(4, 3, 3)),
            extrinsics=Unbounded(shape=(4, 4, 4)),
            goal_rgb=Bounded(0, 255, shape=(4, 24, 32, 3), dtype=torch.uint8),
            goal_depth=Unbounded(shape=(4, 24, 32, 1)),
        )
        self.action_spec = Bounded(-0.01, 0.01, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self.x = 0.0

    def _obs(self):
        views = render_rgbd([Sphere((self.x, 0.0, 0.05), 0.05, (1.0, 0.5, 0.0)), BOX], self.K, self.T, 24, 32)
        goal = render_rgbd([Sphere((0.03, 0.0, 0.05), 0.05, (1.0, 0.5, 0.0)), BOX], self.K, self.T, 24, 32)
        return TensorDict(
            rgb=views["rgb"], depth=views["depth"], intrinsics=self.K, extrinsics=self.T,
            goal_rgb=goal["rgb"], goal_depth=goal["depth"],
        )

    def _reset(self, tensordict=None):
        self.x = 0.0
        return self._obs().update({"done": torch.zeros(1, dtype=torch.bool), "terminated": torch.zeros(1, dtype=torch.bool)})

    def _step(self, tensordict):
        self.x += float(tensordict["action"])
        out = self._obs()
        out["reward"] = torch.tensor([-abs(self.x - 0.03)])
        out["done"] = torch.zeros(1, dtype=torch.bool)
        out["terminated"] = torch.zeros(1, dtype=torch.bool)
        return out

    def _set_seed(self, seed):
        return seed


def test_transformed_env_passes_check_env_specs():
    env = TransformedEnv(_RGBDEnv(), RGBDToPointCloud(128, bounds=([-0.15, -0.15, -0.01], [0.15, 0.15, 0.2])))
    check_env_specs(env)
    roll = env.rollout(3)
    assert roll["next", "point_cloud"].shape == (3, 128, 6)
    assert roll["goal_point_cloud"].shape == (3, 128, 6)
    assert env.observation_spec["point_cloud"].is_in(roll["next", "point_cloud"][0])


# ------------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("change", "exc", "match"),
    [
        (lambda s: {"rgb": s["rgb"].float()}, TypeError, r"rgb: expected dtype torch.uint8.*float32"),
        (lambda s: {"rgb": s["rgb"].float()}, ValueError, r"rgb: expected dtype torch.uint8"),
        (lambda s: {"depth": (s["depth"] * 1000).to(torch.int32)}, ValueError, r"depth: expected a floating dtype"),
        (lambda s: {"rgb": s["rgb"][..., :2].contiguous()}, ValueError, r"rgb: expected shape \(\.\.\., V, H, W, 3\)"),
        (lambda s: {"depth": s["depth"][:, :-1]}, ValueError, r"depth: image size \(59, 80\) does not match rgb"),
        (lambda s: {"intrinsics": s["intrinsics"][:4]}, ValueError, r"intrinsics: expected one matrix per view.*\(4, 3, 3\)"),
        (lambda s: {"extrinsics": s["extrinsics"][:3]}, ValueError, r"extrinsics: expected one matrix per view.*\(3, 4, 4\)"),
        (lambda s: {"extrinsics": s["extrinsics"] @ torch.diag(torch.tensor([2.0, 1, 1, 1]))}, ValueError, r"extrinsics: rotation block is not orthonormal"),
        (lambda s: {"extrinsics": s["extrinsics"][:, :3]}, ValueError, r"extrinsics: expected shape \(\.\.\., 4, 4\)"),
        (lambda s: {"intrinsics": s["intrinsics"] * torch.tensor([-1.0, 1, 1])[:, None]}, ValueError, r"intrinsics: focal lengths"),
        (lambda s: {"intrinsics": torch.full_like(s["intrinsics"], float("nan"))}, ValueError, r"intrinsics: .*non-finite"),
        (lambda s: {"depth": torch.zeros_like(s["depth"])}, ValueError, r"depth: empty point cloud"),
    ],
)
def test_transform_errors_name_the_key_and_shape(scene, change, exc, match):
    data = {k: scene[k] for k in ("rgb", "depth", "intrinsics", "extrinsics")}
    data.update(change(scene))
    with pytest.raises(exc, match=match):
        RGBDToPointCloud(64)(TensorDict(data))


def test_view_count_mismatch_between_rgb_and_depth_is_an_error(scene):
    with pytest.raises(ValueError, match=r"depth: shape \(4, 60, 80, 1\) does not match the views of rgb .*view count"):
        fuse_rgbd(scene["rgb"], scene["depth"][:4], scene["intrinsics"], scene["extrinsics"])


def test_empty_cloud_after_cropping_is_an_error(scene):
    far = ([1.0, 1.0, 1.0], [2.0, 2.0, 2.0])
    with pytest.raises(ValueError, match=r"depth: empty point cloud.*bounds=\(lo=\[1.0, 1.0, 1.0\]"):
        RGBDToPointCloud(64, bounds=far)(_td(scene))
    with pytest.raises(ValueError, match="empty point cloud"):
        fuse_rgbd(scene["rgb"], scene["depth"], scene["intrinsics"], scene["extrinsics"], bounds=far)
    # One empty element in a batch is reported too.
    td = torch.stack([_td(scene), _td(scene)])
    td["depth"][1] = 0.0
    with pytest.raises(ValueError, match="batch element 1"):
        RGBDToPointCloud(64)(td)


def test_goal_errors_name_the_goal_key(scene):
    td = _td(scene)
    td["goal_rgb"], td["goal_depth"] = scene["rgb"].float(), scene["depth"]
    with pytest.raises(TypeError, match="goal_rgb"):
        RGBDToPointCloud(64)(td)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_points": 0}, "num_points"),
        ({"num_points": 8, "bounds": ([0, 0, 0], [1, -1, 1])}, "lo < hi"),
        ({"num_points": 8, "bounds": ([0, 0], [1, 1])}, r"bounds: expected \(lo \(3,\), hi \(3,\)\)"),
        ({"num_points": 8, "sampling": "grid"}, "sampling"),
        ({"num_points": 8, "fps_backend": "cuda"}, "fps_backend"),
        ({"num_points": 8, "fps_candidates": 4}, "fps_candidates"),
        ({"num_points": 8, "outlier_removal": {"nb_neighbors": 8}}, "outlier_removal"),
        ({"num_points": 8, "outlier_removal": {"nb_neighbors": 0, "std_ratio": 1.0}}, "outlier_removal"),
        ({"num_points": 8, "in_keys": ["rgb", "depth"]}, "in_keys"),
    ],
)
def test_constructor_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RGBDToPointCloud(**kwargs)


def test_missing_key_raises_key_error(scene):
    td = _td(scene).exclude("depth")
    with pytest.raises(KeyError, match="depth"):
        RGBDToPointCloud(64)(td)


def test_fps_candidates_subset_keeps_points_on_surface(scene):
    t = RGBDToPointCloud(200, fps_candidates=400)
    pc = t(_td(scene))["point_cloud"]
    assert pc.shape == (200, 6) and len(torch.unique(pc, dim=0)) == 200
    assert float(surface_distance([SPHERE, BOX], pc[:, :3]).max()) < 1e-5


def test_replay_buffer_sample_gets_point_clouds(scene):
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    frames = torch.stack([_td(scene)] * 4)
    frames["next"] = frames.clone()
    rb = ReplayBuffer(storage=LazyTensorStorage(8), batch_size=3, transform=RGBDToPointCloud(64, bounds=BOUNDS))
    rb.extend(frames)
    sample = rb.sample()
    assert sample["point_cloud"].shape == (3, 64, 6)
    assert sample["next", "point_cloud"].shape == (3, 64, 6)
    assert float(surface_distance([SPHERE, BOX], sample["point_cloud"][..., :3].reshape(-1, 3)).max()) < 1e-5


def test_batched_env_fuses_every_worker():
    from torchrl.envs import SerialEnv

    env = TransformedEnv(SerialEnv(2, _RGBDEnv), RGBDToPointCloud(64, fps_backend="torch"))
    assert env.observation_spec["point_cloud"].shape == (2, 64, 6)
    check_env_specs(env)
    roll = env.rollout(2)
    assert roll["next", "point_cloud"].shape == (2, 2, 64, 6)


def test_voxel_size_keeps_one_measured_point_per_occupied_voxel(scene):
    full, _ = fuse_rgbd(scene["rgb"], scene["depth"], scene["intrinsics"], scene["extrinsics"])
    size = 0.01
    # float32 like the transform: the box faces sit exactly on voxel boundaries (x = -0.05).
    occupied = {tuple(c) for c in torch.floor(full / size).long().tolist()}
    assert 50 < len(occupied) < 1000
    # Asking for more points than voxels returns every voxel's representative once, then repeats.
    pc = RGBDToPointCloud(1000, sampling="random", voxel_size=size)(_td(scene))["point_cloud"]
    uniq = torch.unique(pc[:, :3], dim=0)
    assert len(uniq) == len(occupied)
    assert {tuple(c) for c in torch.floor(uniq / size).long().tolist()} == occupied
    assert float(surface_distance([SPHERE, BOX], uniq).max()) < 1e-5  # measured points, not voxel means
    fps = RGBDToPointCloud(50, voxel_size=size, fps_backend="torch")(torch.stack([_td(scene)] * 2))["point_cloud"]
    assert fps.shape == (2, 50, 6) and len(torch.unique(fps[0], dim=0)) == 50
    with pytest.raises(ValueError, match="voxel_size"):
        RGBDToPointCloud(8, voxel_size=0.0)

"""TorchRL transforms of DeformNet observations: multi-view RGB-D to one colored point cloud.

The PointNet encoder of DeformNet reads a single colored point cloud ``P = (c_p, x_p)`` fused from the
RGB-D views of a time step with the camera parameters (paper, Sec. III-A). :class:`RGBDToPointCloud` does
that fusion as a :class:`~torchrl.envs.transforms.Transform`, so it sits in a ``TransformedEnv``, in a
replay buffer or runs standalone on a TensorDict; :func:`fuse_rgbd` is the same fusion as a plain function,
and :func:`farthest_point_sample` the batched torch sampler behind ``fps_backend="torch"``.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _set_missing_tolerance

from deformnet_rl._validation import as_float_tensor, check_finite
from deformnet_rl.cameras import unproject_depth, validate_extrinsics, validate_intrinsics
from deformnet_rl.seeding import mixed_seed

__all__ = ["RGBDToPointCloud", "fuse_rgbd", "farthest_point_sample"]


class _DtypeError(TypeError, ValueError):
    """A wrong dtype of an observation: a ``TypeError`` that ``except ValueError`` also catches."""


def _key_name(key: NestedKey) -> str:
    return key if isinstance(key, str) else ".".join(key)


def _check_bounds(bounds) -> torch.Tensor | None:
    """``bounds = (lo (3,), hi (3,))`` -> a ``(2, 3)`` float32 tensor, or None."""
    if bounds is None:
        return None
    if isinstance(bounds, (tuple, list)) and len(bounds) == 2:
        lo = as_float_tensor(bounds[0], "bounds[0]").to(torch.float32).cpu()
        hi = as_float_tensor(bounds[1], "bounds[1]").to(torch.float32).cpu()
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError(
                f"bounds: expected (lo (3,), hi (3,)), got shapes {tuple(lo.shape)} and {tuple(hi.shape)}"
            )
        b = torch.stack([lo, hi])
    else:
        b = as_float_tensor(bounds, "bounds").to(torch.float32).cpu()
    if b.shape != (2, 3):
        raise ValueError(f"bounds: expected (lo (3,), hi (3,)) i.e. shape (2, 3), got shape {tuple(b.shape)}")
    check_finite(b, "bounds")
    if bool((b[0] >= b[1]).any()):
        raise ValueError(f"bounds: expected lo < hi on every axis, got lo={b[0].tolist()}, hi={b[1].tolist()}")
    return b


def _check_rgbd(rgb, depth, intrinsics, extrinsics, names: Sequence[str]):
    """Validate one set of views with leading batch dims ``B``; return tensors broadcast to ``(*B, V, ...)``.

    Returns ``(rgb (*B, V, H, W, 3) uint8, depth (*B, V, H, W) float, K (*B, V, 3, 3), T (*B, V, 4, 4))``.
    """
    n_rgb, n_depth, n_k, n_t = names
    rgb = torch.from_numpy(rgb) if isinstance(rgb, np.ndarray) else rgb
    depth = torch.from_numpy(depth) if isinstance(depth, np.ndarray) else depth
    if not isinstance(rgb, torch.Tensor):
        raise _DtypeError(f"{n_rgb}: expected a uint8 torch.Tensor (..., V, H, W, 3), got {type(rgb).__name__}")
    if rgb.dtype != torch.uint8:
        raise _DtypeError(f"{n_rgb}: expected dtype torch.uint8 (0..255), got {rgb.dtype} with shape {tuple(rgb.shape)}")
    if rgb.ndim < 4 or rgb.shape[-1] != 3:
        raise ValueError(f"{n_rgb}: expected shape (..., V, H, W, 3), got {tuple(rgb.shape)}")
    if not isinstance(depth, torch.Tensor):
        raise _DtypeError(f"{n_depth}: expected a float torch.Tensor (..., V, H, W, 1), got {type(depth).__name__}")
    if not depth.is_floating_point():
        raise _DtypeError(
            f"{n_depth}: expected a floating dtype (metres), got {depth.dtype} with shape {tuple(depth.shape)}"
        )
    *batch, V, H, W, _ = rgb.shape
    expected = (*rgb.shape[:-1], 1)
    d = depth[..., 0] if depth.ndim == rgb.ndim and depth.shape[-1] == 1 else depth
    if d.shape != rgb.shape[:-1]:
        if d.ndim == rgb.ndim - 1 and tuple(d.shape[-2:]) != (H, W):
            raise ValueError(
                f"{n_depth}: image size {tuple(d.shape[-2:])} does not match {n_rgb} image size {(H, W)} "
                f"({n_depth} shape {tuple(depth.shape)}, {n_rgb} shape {tuple(rgb.shape)})"
            )
        raise ValueError(
            f"{n_depth}: shape {tuple(depth.shape)} does not match the views of {n_rgb} {tuple(rgb.shape)} "
            f"(view count or batch dims differ); expected {expected}"
        )
    # Half-precision depth would lose millimetres at a metre; unproject in at least float32.
    depth = d.to(torch.promote_types(d.dtype, torch.float32))
    K = validate_intrinsics(intrinsics, n_k)
    T = validate_extrinsics(extrinsics, n_t)
    for name, M, size in ((n_k, K, 3), (n_t, T, 4)):
        if M.ndim < 3 or M.shape[-3] != V:
            raise ValueError(
                f"{name}: expected one matrix per view, shape (..., {V}, {size}, {size}) for the {V} views of "
                f"{n_rgb} {tuple(rgb.shape)}, got {tuple(M.shape)}"
            )
    try:
        K = K.to(depth.dtype).expand(*batch, V, 3, 3)
        T = T.to(depth.dtype).expand(*batch, V, 4, 4)
    except RuntimeError as err:
        raise ValueError(
            f"{n_k} {tuple(K.shape)} / {n_t} {tuple(T.shape)}: leading dims do not broadcast to the batch "
            f"dims {tuple(batch)} of {n_rgb} {tuple(rgb.shape)}"
        ) from err
    return rgb, depth, K.to(depth.device), T.to(depth.device)


def _fuse_batched(rgb, depth, K, T, bounds):
    """Unproject every pixel of validated views: ``(points (*B, V*H*W, 3), colors (*B, V*H*W, 3), valid)``.

    ``valid (*B, V*H*W)`` is True for finite, positive depth inside ``bounds``; invalid rows hold zeros.
    """
    *batch, V, H, W = depth.shape
    pts = unproject_depth(depth, K, T).reshape(*batch, V * H * W, 3)
    d = depth.reshape(*batch, V * H * W)
    valid = torch.isfinite(d) & (d > 0)
    # Zero (not NaN) rows let distance computations over padded arrays stay finite.
    pts = torch.where(valid[..., None], pts, torch.zeros((), dtype=pts.dtype, device=pts.device))
    if bounds is not None:
        b = bounds.to(device=pts.device, dtype=pts.dtype)
        valid = valid & ((pts >= b[0]) & (pts <= b[1])).all(-1)
    colors = rgb.reshape(*batch, V * H * W, 3).to(torch.float32) / 255.0
    return pts.to(torch.float32), colors, valid


def _empty_error(n_depth, depth_shape, bounds, what="after dropping invalid depth and cropping to bounds"):
    b = "None" if bounds is None else f"(lo={bounds[0].tolist()}, hi={bounds[1].tolist()})"
    return ValueError(
        f"{n_depth}: empty point cloud {what} (depth shape {tuple(depth_shape)}, bounds={b}); "
        "check the depth units (metres), the extrinsics (camera-to-world) and the bounds"
    )


def fuse_rgbd(rgb, depth, intrinsics, extrinsics, bounds=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Fuse the RGB-D views of one scene into a colored world-frame point cloud.

    Every pixel with valid depth (finite and > 0) is lifted to the world frame with its camera's
    intrinsics and camera-to-world extrinsics; points outside ``bounds`` are dropped.

    Args:
        rgb: ``(V, H, W, 3)`` uint8.
        depth: ``(V, H, W, 1)`` (or ``(V, H, W)``) float, camera-frame z in metres; 0/NaN/inf = invalid.
        intrinsics: ``(V, 3, 3)`` pinhole matrices (``(3, 3)`` is shared by all views).
        extrinsics: ``(V, 4, 4)`` camera-to-world transforms.
        bounds: optional ``(lo (3,), hi (3,))`` inclusive world-frame crop box in metres.

    Returns:
        ``(points (M, 3), colors (M, 3))`` float32; colors in [0, 1]. Points are in view-major, row-major
        pixel order.

    Raises:
        ValueError: mis-shaped inputs, mismatched view counts or image sizes, ill-formed matrices, or no
            point left after dropping invalid depth and cropping (also a ``TypeError`` for wrong dtypes).

    Examples:
        >>> from deformnet_rl.synthetic import Sphere, render_rgbd, ring_cameras
        >>> K, T = ring_cameras(num_views=4, image_width=32, image_height=32)
        >>> obs = render_rgbd(Sphere((0.0, 0.0, 0.0), 0.1, (1.0, 0.0, 0.0)), K, T, 32, 32)
        >>> points, colors = fuse_rgbd(obs["rgb"], obs["depth"], K, T)
        >>> points.shape[1], colors.shape[1], int(obs["mask"].sum()) == points.shape[0]
        (3, 3, True)
    """
    names = ("rgb", "depth", "intrinsics", "extrinsics")
    rgb = torch.from_numpy(rgb) if isinstance(rgb, np.ndarray) else rgb
    if isinstance(rgb, torch.Tensor) and rgb.ndim != 4:
        raise ValueError(f"rgb: expected (V, H, W, 3) for one scene, got {tuple(rgb.shape)}")
    intrinsics = validate_intrinsics(intrinsics)
    if intrinsics.ndim == 2 and isinstance(rgb, torch.Tensor):
        intrinsics = intrinsics.expand(rgb.shape[0], 3, 3)
    rgb, depth, K, T = _check_rgbd(rgb, depth, intrinsics, extrinsics, names)
    b = _check_bounds(bounds)
    pts, colors, valid = _fuse_batched(rgb, depth, K, T, b)
    if not bool(valid.any()):
        raise _empty_error("depth", depth.shape, b)
    return pts[valid], colors[valid]


def farthest_point_sample(points, num_samples: int, *, valid=None, start=None) -> torch.Tensor:
    """Batched farthest point sampling in torch; returns indices ``(..., num_samples)`` into ``points``.

    Greedy: start at ``start`` and repeatedly take the point farthest from the ones already taken. One
    loop of ``num_samples`` steps serves the whole batch, each step costing ``O(B * M)``; open3d's C++
    ``farthest_point_down_sample`` is faster for a single cloud on a CPU (see ``benchmarks/fusion.py``),
    this one wins for large batches and runs on any device.

    Args:
        points: ``(..., M, 3)`` float; rows excluded by ``valid`` must be finite (e.g. zeros).
        num_samples: how many indices to draw; each cloud needs at least that many valid points.
        valid: optional ``(..., M)`` bool mask of the points that may be chosen.
        start: optional ``(...,)`` long index of the first point (must be valid); the first valid point
            when None.

    Returns:
        ``(..., num_samples)`` long indices of distinct valid points.

    Examples:
        >>> pts = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [1.0, 0, 0], [0.5, 0, 0]])
        >>> farthest_point_sample(pts, 3).tolist()
        [0, 2, 3]
    """
    pts = as_float_tensor(points, "points")
    if pts.ndim < 2 or pts.shape[-1] != 3:
        raise ValueError(f"points: expected shape (..., M, 3), got {tuple(pts.shape)}")
    *batch, M, _ = pts.shape
    flat = pts.reshape(-1, M, 3)
    B = flat.shape[0]
    if valid is None:
        mask = torch.ones(B, M, dtype=torch.bool, device=pts.device)
    else:
        if valid.shape != (*batch, M):
            raise ValueError(f"valid: expected shape {(*batch, M)}, got {tuple(valid.shape)}")
        mask = valid.reshape(B, M).to(pts.device)
    counts = mask.sum(-1)
    if int(num_samples) != num_samples or num_samples < 1:
        raise ValueError(f"num_samples: expected a positive integer, got {num_samples}")
    if bool((counts < num_samples).any()):
        raise ValueError(
            f"points: farthest point sampling of {num_samples} needs as many valid points, the smallest "
            f"cloud has {int(counts.min())}"
        )
    if start is None:
        cur = mask.to(torch.int8).argmax(-1)
    else:
        cur = torch.as_tensor(start, device=pts.device).reshape(B).long()
    rows = torch.arange(B, device=pts.device)
    if not bool(mask[rows, cur].all()):
        raise ValueError("start: every start index must point at a valid point")
    # Invalid points keep distance -1 so argmax never picks them; chosen points fall to 0.
    dist = torch.where(mask, torch.full_like(flat[..., 0], float("inf")), torch.full_like(flat[..., 0], -1.0))
    out = torch.empty(B, int(num_samples), dtype=torch.long, device=pts.device)
    # Coordinate-major (B, 3, M) layout with in-place updates measured ~3x faster per step than
    # reducing over a trailing dim of 3.
    planar = flat.transpose(1, 2).contiguous()
    for i in range(int(num_samples)):
        out[:, i] = cur
        centre = planar.gather(2, cur.view(B, 1, 1).expand(B, 3, 1))
        d = torch.sub(planar, centre).square_().sum(1)
        torch.minimum(dist, d, out=dist)
        cur = dist.argmax(-1)
    return out.reshape(*batch, int(num_samples))


class RGBDToPointCloud(Transform):
    """Fuse multi-view RGB-D observations into a fixed-size colored point cloud (DeformNet, Sec. III-A).

    Reads ``rgb (*B, V, H, W, 3)`` uint8, ``depth (*B, V, H, W, 1)`` metres (camera-frame z),
    ``intrinsics (*B, V, 3, 3)`` and ``extrinsics (*B, V, 4, 4)`` camera-to-world, and writes
    ``point_cloud (*B, num_points, 6)`` float32: world-frame xyz in metres then rgb in [0, 1]. ``*B`` are
    any leading batch dims (a batched env, a replay-buffer sample); camera matrices with fewer leading
    dims are broadcast. Per cloud:

    1. pixels with invalid depth (0, NaN, inf) are dropped and the rest unprojected (:func:`fuse_rgbd`);
    2. points outside ``bounds`` are dropped;
    3. optionally, statistical outliers are removed with open3d's ``remove_statistical_outlier``, and the
       cloud is thinned to one measured point per voxel (``voxel_size``);
    4. the cloud is resampled to exactly ``num_points``: farthest point sampling (``"fps"``, default) or
       uniform sampling without replacement (``"random"``). **If fewer than num_points points remain,
       all of them are kept and the rest is drawn uniformly with replacement from them**, so the output
       repeats points rather than inventing any.

    The same is applied to the goal twins when present: ``goal_rgb``, ``goal_depth`` (and
    ``goal_intrinsics`` / ``goal_extrinsics`` if present, otherwise the current camera matrices) give
    ``goal_point_cloud``. The goal keys are the in/out keys with ``goal_prefix`` prepended to their last
    element.

    Randomness (FPS start point, random sampling, candidate subsets) comes from a private generator
    seeded with ``seed`` at construction: a fixed sequence of calls gives the same clouds run after run,
    while successive calls on the same frame draw different (equally valid) subsets.

    Args:
        num_points: points per output cloud.
        bounds: optional ``(lo (3,), hi (3,))`` world-frame crop box in metres (inclusive). With bounds the
            output spec is ``Bounded`` (xyz in the box, rgb in [0, 1]), otherwise ``Unbounded``.

    Keyword Args:
        in_keys: ``[rgb, depth, intrinsics, extrinsics]`` keys, default
            ``["rgb", "depth", "intrinsics", "extrinsics"]``.
        out_keys: ``[point_cloud]`` key, default ``["point_cloud"]``.
        sampling: ``"fps"`` or ``"random"``.
        seed: seed of the private generator.
        outlier_removal: None, or ``dict(nb_neighbors=int, std_ratio=float)`` passed to open3d's
            ``remove_statistical_outlier`` (a point is dropped when its mean distance to its
            ``nb_neighbors`` nearest neighbours exceeds the global mean by ``std_ratio`` std).
        goal_prefix: prefix of the goal keys; None disables the goal pass.
        fps_backend: ``"open3d"`` (``farthest_point_down_sample``, one cloud at a time, measured faster on a
            CPU) or ``"torch"`` (:func:`farthest_point_sample`, the whole batch at once, any device).
        fps_candidates: if set, FPS runs on a uniform random subset of at most this many points. FPS costs
            ``O(num_points * M)``; at the paper's 8 x 256 x 256 views (M up to 524k) this subset (e.g.
            ``16 * num_points``) cuts the cost, at some loss of spread. None (default) = exact FPS on all
            points.
        voxel_size: if set (metres), keep one randomly chosen measured point per occupied voxel of this edge
            before resampling (both samplings). On 8 x 256 x 256 views (~290k points in the crop) a 3 mm
            grid made open3d FPS of 1024 points 5-8x faster while the cover radius grew ~12%
            (``fps_candidates=16 * num_points``, at a similar cost, grew it ~54%); see
            ``benchmarks/fusion.py``. Applied after the crop and the outlier removal.

    Raises:
        ValueError: (at call time, naming the key and shape) mismatched view counts between keys,
            image-size mismatch between rgb and depth, ill-formed camera matrices, an empty cloud after
            cropping; wrong dtypes (rgb not uint8, depth not float) raise an error that is both a
            ``TypeError`` and a ``ValueError``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from deformnet_rl.synthetic import Box, Sphere, render_rgbd, ring_cameras
        >>> shapes = [Sphere((0.0, 0.0, 0.05), 0.05, (0.9, 0.2, 0.1)), Box((0.0, 0.0, 0.0), (0.1, 0.1, 0.01))]
        >>> K, T = ring_cameras(num_views=4, image_width=48, image_height=48)
        >>> obs = render_rgbd(shapes, K, T, 48, 48)
        >>> td = TensorDict(rgb=obs["rgb"], depth=obs["depth"], intrinsics=K, extrinsics=T)
        >>> fuse = RGBDToPointCloud(512, bounds=([-0.2, -0.2, -0.05], [0.2, 0.2, 0.2]))
        >>> fuse(td)["point_cloud"].shape
        torch.Size([512, 6])
        >>> batch = torch.stack([td, td])  # leading batch dims work the same
        >>> fuse(batch)["point_cloud"].shape
        torch.Size([2, 512, 6])
    """

    def __init__(
        self,
        num_points: int,
        bounds=None,
        *,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        sampling: str = "fps",
        seed: int = 0,
        outlier_removal: dict | None = None,
        goal_prefix: str | None = "goal_",
        fps_backend: str = "open3d",
        fps_candidates: int | None = None,
        voxel_size: float | None = None,
    ):
        if in_keys is None:
            in_keys = ["rgb", "depth", "intrinsics", "extrinsics"]
        if out_keys is None:
            out_keys = ["point_cloud"]
        in_keys = [unravel_key(k) for k in in_keys]
        out_keys = [unravel_key(k) for k in ([out_keys] if isinstance(out_keys, (str, tuple)) else out_keys)]
        if len(in_keys) != 4:
            raise ValueError(f"in_keys: expected 4 keys [rgb, depth, intrinsics, extrinsics], got {in_keys}")
        if len(out_keys) != 1:
            raise ValueError(f"out_keys: expected 1 key [point_cloud], got {out_keys}")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        if isinstance(num_points, bool) or int(num_points) != num_points or num_points < 1:
            raise ValueError(f"num_points: expected a positive integer, got {num_points}")
        self.num_points = int(num_points)
        b = _check_bounds(bounds)
        self.bounds = b  # (2, 3) float32 or None
        if sampling not in ("fps", "random"):
            raise ValueError(f"sampling: expected 'fps' or 'random', got {sampling!r}")
        self.sampling = sampling
        if fps_backend not in ("open3d", "torch"):
            raise ValueError(f"fps_backend: expected 'open3d' or 'torch', got {fps_backend!r}")
        self.fps_backend = fps_backend
        if fps_candidates is not None and (int(fps_candidates) != fps_candidates or fps_candidates < num_points):
            raise ValueError(f"fps_candidates: expected None or an integer >= num_points, got {fps_candidates}")
        self.fps_candidates = None if fps_candidates is None else int(fps_candidates)
        if voxel_size is not None and not (isinstance(voxel_size, (int, float)) and 0 < voxel_size < float("inf")):
            raise ValueError(f"voxel_size: expected None or a positive voxel edge in metres, got {voxel_size!r}")
        self.voxel_size = None if voxel_size is None else float(voxel_size)
        if outlier_removal is not None:
            if not isinstance(outlier_removal, dict) or set(outlier_removal) != {"nb_neighbors", "std_ratio"}:
                raise ValueError(
                    f"outlier_removal: expected None or dict(nb_neighbors=int, std_ratio=float), got {outlier_removal!r}"
                )
            nb, sr = outlier_removal["nb_neighbors"], outlier_removal["std_ratio"]
            if int(nb) != nb or nb < 1 or not float(sr) > 0:
                raise ValueError(
                    f"outlier_removal: expected nb_neighbors >= 1 and std_ratio > 0, got {outlier_removal!r}"
                )
            outlier_removal = {"nb_neighbors": int(nb), "std_ratio": float(sr)}
        self.outlier_removal = outlier_removal
        self.goal_prefix = goal_prefix
        self.seed = int(seed)
        self._generator = torch.Generator().manual_seed(self.seed)

    def reseed(self, seed: int) -> None:
        """Restart the subset generator from ``seed`` mixed with the transform's own ``seed``
        (:func:`deformnet_rl.seeding.mixed_seed`): the clouds fused in an episode then depend on its seed alone,
        not on what the transform fused before. :func:`deformnet_rl.seeding.reseed_episode` calls it before each
        evaluation episode; TorchRL's ``set_seed`` does not reach transforms."""
        self._generator.manual_seed(mixed_seed(self.seed, seed))

    # ------------------------------------------------------------------ keys
    def _prefixed(self, key: NestedKey) -> NestedKey:
        if isinstance(key, str):
            return self.goal_prefix + key
        return (*key[:-1], self.goal_prefix + key[-1])

    @property
    def goal_in_keys(self) -> list[NestedKey]:
        """``[goal_rgb, goal_depth, goal_intrinsics, goal_extrinsics]`` (the last two fall back to the current ones)."""
        return [self._prefixed(k) for k in self.in_keys] if self.goal_prefix else []

    @property
    def goal_out_key(self) -> NestedKey | None:
        """``goal_point_cloud``, or None when the goal pass is disabled."""
        return self._prefixed(self.out_keys[0]) if self.goal_prefix else None

    # ---------------------------------------------------------------- fusion
    def _fuse_views(self, rgb, depth, intrinsics, extrinsics, names) -> torch.Tensor:
        """``(*B, V, H, W, 3)`` views -> ``(*B, num_points, 6)`` clouds."""
        rgb, depth, K, T = _check_rgbd(rgb, depth, intrinsics, extrinsics, names)
        batch = rgb.shape[:-4]
        pts, colors, valid = _fuse_batched(rgb, depth, K, T, self.bounds)
        n_pix = pts.shape[-2]
        pts, colors, valid = pts.reshape(-1, n_pix, 3), colors.reshape(-1, n_pix, 3), valid.reshape(-1, n_pix)
        counts = valid.sum(-1)
        if bool((counts == 0).any()):
            bad = int((counts == 0).nonzero()[0, 0])
            raise _empty_error(names[1], depth.shape, self.bounds, f"for batch element {bad} (flattened)")
        if self.outlier_removal is not None:
            valid = self._remove_outliers(pts, valid, names[1], depth.shape)
        if self.voxel_size is not None:
            valid = self._voxel_subset(pts, valid, self.voxel_size)
        out = torch.empty(pts.shape[0], self.num_points, 6, dtype=torch.float32, device=pts.device)
        full = valid.sum(-1) >= self.num_points
        use_fps = self.sampling == "fps"
        if use_fps and self.fps_candidates is not None:
            valid = self._random_subset(valid, self.fps_candidates)
        if use_fps and self.fps_backend == "torch" and bool(full.any()):
            rows = full.nonzero().flatten()
            out[rows] = self._torch_fps(pts[rows], colors[rows], valid[rows])
        for b in range(pts.shape[0]):
            if use_fps and self.fps_backend == "torch" and bool(full[b]):
                continue
            idx = valid[b].nonzero().flatten()
            m = len(idx)
            if m < self.num_points:
                extra = idx[torch.randint(m, (self.num_points - m,), generator=self._generator).to(idx.device)]
                idx = torch.cat([idx, extra])
                out[b] = torch.cat([pts[b, idx], colors[b, idx]], -1)
            elif use_fps:
                out[b] = self._open3d_fps(pts[b, idx], colors[b, idx])
            else:
                pick = torch.randperm(m, generator=self._generator)[: self.num_points].to(idx.device)
                idx = idx[pick]
                out[b] = torch.cat([pts[b, idx], colors[b, idx]], -1)
        return out.reshape(*batch, self.num_points, 6)

    def _voxel_subset(self, pts: torch.Tensor, valid: torch.Tensor, size: float) -> torch.Tensor:
        """Keep one randomly chosen valid point per occupied voxel of edge ``size`` in each cloud.

        Hand-written rather than open3d's ``voxel_down_sample``, which averages the points (and colors) of a
        voxel into a new point off the surface; here every kept point is a measured one.
        """
        b_idx, m_idx = valid.nonzero(as_tuple=True)
        cell = torch.floor(pts[b_idx, m_idx] / size).long()
        cell = cell - cell.amin(0)
        extent = cell.amax(0) + 1
        if float(extent.double().prod()) * valid.shape[0] >= 2.0**62:
            raise ValueError(f"voxel_size: {size} m gives too many cells ({extent.tolist()} per axis); use a larger one")
        key = ((b_idx * extent[0] + cell[:, 0]) * extent[1] + cell[:, 1]) * extent[2] + cell[:, 2]
        # A random order makes the first point met in each voxel a uniform choice among its points.
        perm = torch.randperm(len(key), generator=self._generator).to(key.device)
        uniq, inverse = torch.unique(key[perm], return_inverse=True)
        position = torch.arange(len(key), device=key.device)
        first = torch.full((len(uniq),), len(key), dtype=torch.long, device=key.device)
        first = first.scatter_reduce(0, inverse, position, reduce="amin")
        keep = perm[first]
        out = torch.zeros_like(valid)
        out[b_idx[keep], m_idx[keep]] = True
        return out

    def _random_subset(self, valid: torch.Tensor, k: int) -> torch.Tensor:
        """Keep a uniform random subset of at most ``k`` valid entries per row of ``valid (B, M)``."""
        counts = valid.sum(-1)
        if not bool((counts > k).any()):
            return valid
        # Rank valid entries by i.i.d. uniform keys; the k smallest are a uniform subset.
        keys = torch.rand(valid.shape, generator=self._generator).to(valid.device)
        keys = torch.where(valid, keys, torch.full_like(keys, 2.0))
        kth = keys.kthvalue(k, dim=-1, keepdim=True).values
        return valid & (keys <= kth)

    def _remove_outliers(self, pts, valid, n_depth, depth_shape) -> torch.Tensor:
        import open3d as o3d  # heavy import, only when outlier removal is asked for

        valid = valid.clone()
        for b in range(pts.shape[0]):
            idx = valid[b].nonzero().flatten()
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[b, idx].double().cpu().numpy()))
            _, keep = cloud.remove_statistical_outlier(**self.outlier_removal)
            keep = torch.as_tensor(np.asarray(keep, dtype=np.int64), device=idx.device)
            if keep.numel() == 0:
                raise _empty_error(n_depth, depth_shape, self.bounds, f"after outlier removal (batch element {b})")
            valid[b] = False
            valid[b, idx[keep]] = True
        return valid

    def _start_indices(self, counts: torch.Tensor) -> torch.Tensor:
        u = torch.rand(counts.shape, generator=self._generator, dtype=torch.float64)
        return (u * counts.cpu().double()).long().clamp_max(counts.cpu() - 1)

    def _open3d_fps(self, pts: torch.Tensor, colors: torch.Tensor) -> torch.Tensor:
        import open3d as o3d

        start = int(self._start_indices(torch.tensor([len(pts)]))[0])
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.double().cpu().numpy()))
        cloud.colors = o3d.utility.Vector3dVector(colors.double().cpu().numpy())
        down = cloud.farthest_point_down_sample(self.num_points, start)
        xyz = torch.from_numpy(np.asarray(down.points)).to(torch.float32)
        rgb = torch.from_numpy(np.asarray(down.colors)).to(torch.float32)
        return torch.cat([xyz, rgb], -1).to(pts.device)

    def _torch_fps(self, pts, colors, valid) -> torch.Tensor:
        # Compact the valid points of every cloud to the front so the loop runs over (B, max count).
        order = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)
        m = int(valid.sum(-1).max())
        order = order[:, :m]
        p = pts.gather(1, order[..., None].expand(-1, -1, 3))
        c = colors.gather(1, order[..., None].expand(-1, -1, 3))
        v = valid.gather(1, order)
        start = self._start_indices(v.sum(-1)).to(pts.device)
        idx = farthest_point_sample(p, self.num_points, valid=v, start=start)
        return torch.cat([p.gather(1, idx[..., None].expand(-1, -1, 3)), c.gather(1, idx[..., None].expand(-1, -1, 3))], -1)

    # ------------------------------------------------------------ TorchRL API
    def _apply_to(self, td: TensorDictBase, keys, out_key, required: bool) -> None:
        rgb_key, depth_key, k_key, t_key = keys
        rgb, depth = td.get(rgb_key, None), td.get(depth_key, None)
        if rgb is None or depth is None:
            if required and not self.missing_tolerance:
                missing = rgb_key if rgb is None else depth_key
                raise KeyError(f"{type(self).__name__}: key {missing!r} not found in tensordict {td}")
            return
        main_k, main_t = self.in_keys[2], self.in_keys[3]
        K = td.get(k_key, None)
        T = td.get(t_key, None)
        if K is None:
            k_key, K = main_k, td.get(main_k, None)
        if T is None:
            t_key, T = main_t, td.get(main_t, None)
        if K is None or T is None:
            missing = k_key if K is None else t_key
            raise KeyError(f"{type(self).__name__}: key {missing!r} not found in tensordict {td}")
        names = (_key_name(rgb_key), _key_name(depth_key), _key_name(k_key), _key_name(t_key))
        td.set(out_key, self._fuse_views(rgb, depth, K, T, names))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._apply_to(next_tensordict, self.in_keys, self.out_keys[0], required=True)
        if self.goal_prefix:
            self._apply_to(next_tensordict, self.goal_in_keys, self.goal_out_key, required=False)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Fuse the views of ``tensordict`` (and of its ``"next"`` entry when it holds views, as replay-buffer
        samples do)."""
        self._call(tensordict)
        nxt = tensordict.get("next", None)
        if isinstance(nxt, TensorDictBase) and self.in_keys[0] in nxt.keys(include_nested=True):
            tensordict.set("next", self._call(nxt))
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            tensordict_reset = self._call(tensordict_reset)
        return tensordict_reset

    def _cloud_spec(self, observation_spec: Composite, rgb_key: NestedKey):
        rgb_spec = observation_spec[rgb_key]
        if rgb_spec.dtype != torch.uint8:
            raise _DtypeError(f"{_key_name(rgb_key)}: expected a uint8 spec, got dtype {rgb_spec.dtype}")
        if len(rgb_spec.shape) < 4 or rgb_spec.shape[-1] != 3:
            raise ValueError(f"{_key_name(rgb_key)}: expected a spec of shape (..., V, H, W, 3), got {tuple(rgb_spec.shape)}")
        shape = (*rgb_spec.shape[:-4], self.num_points, 6)
        device = rgb_spec.device
        if self.bounds is None:
            return Unbounded(shape=shape, dtype=torch.float32, device=device)
        low = torch.cat([self.bounds[0], torch.zeros(3)]).expand(shape)
        high = torch.cat([self.bounds[1], torch.ones(3)]).expand(shape)
        return Bounded(low=low.clone(), high=high.clone(), shape=shape, dtype=torch.float32, device=device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add ``point_cloud (*B, num_points, 6)`` (and ``goal_point_cloud`` when ``goal_rgb`` is observed)."""
        rgb_key = self.in_keys[0]
        keys = observation_spec.keys(include_nested=True)
        if rgb_key not in keys:
            raise KeyError(f"{type(self).__name__}: observation spec has no {rgb_key!r} entry: {list(keys)}")
        observation_spec[self.out_keys[0]] = self._cloud_spec(observation_spec, rgb_key)
        if self.goal_prefix:
            goal_rgb = self.goal_in_keys[0]
            if goal_rgb in keys:
                observation_spec[self.goal_out_key] = self._cloud_spec(observation_spec, goal_rgb)
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_points={self.num_points}, bounds={None if self.bounds is None else self.bounds.tolist()}, "
            f"sampling={self.sampling!r}, fps_backend={self.fps_backend!r}, in_keys={self.in_keys}, out_keys={self.out_keys})"
        )

"""Time multi-view RGB-D fusion (deformnet_rl.transforms.RGBDToPointCloud) on ray-cast scenes.

Two sizes: 4 views of 64 x 64 (the CPU preset) and 8 views of 256 x 256 (the paper's encoder input,
Sec. IV). For each, the scene (a sphere on a box on a table slab, ring cameras, workspace crop) is
rendered once by :mod:`deformnet_rl.synthetic`, then every variant fuses the same views in the same
process:

* ``fuse_rgbd``: unprojection + invalid-depth drop + crop only (no resampling);
* FPS with open3d's ``farthest_point_down_sample`` (the default backend, the baseline of each group);
* FPS with the batched torch loop (``fps_backend="torch"``), one cloud and (small size only) a batch of
  8 clouds, per cloud;
* FPS on a random subset of ``16 * num_points`` candidates (``fps_candidates``), both backends;
* FPS after thinning to one measured point per 3 mm voxel (``voxel_size``), both backends;
* uniform random resampling, with and without the voxel thinning.

Prints a markdown table with median ms per fused cloud and the ratio against the open3d FPS baseline of
the same size (``x`` > 1 = slower), plus the cover radius of each output (the largest distance from a
fused point to its nearest sampled point, mm; smaller = better spread), which shows what the faster
variants give up.

Usage:
    python benchmarks/fusion.py [--num-points 1024] [--repeats 3] [--threads 2] [--quick]
"""
from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
from tensordict import TensorDict

from deformnet_rl.synthetic import Box, Sphere, render_rgbd, ring_cameras
from deformnet_rl.transforms import RGBDToPointCloud, fuse_rgbd

SHAPES = [
    Sphere((0.0, 0.0, 0.09), 0.05, (0.9, 0.2, 0.1)),
    Box((0.02, -0.01, 0.02), (0.07, 0.05, 0.02), (0.1, 0.3, 0.9)),
    Box((0.0, 0.0, -0.01), (0.3, 0.3, 0.01), (0.6, 0.6, 0.5)),  # table slab, mostly cropped away
]
BOUNDS = ([-0.15, -0.15, -0.005], [0.15, 0.15, 0.25])


def scene(views: int, size: int) -> TensorDict:
    K, T = ring_cameras(num_views=views, radius=0.35, height=0.3, target=(0.0, 0.0, 0.04), image_width=size,
                        image_height=size, fov_y=0.7)
    obs = render_rgbd(SHAPES, K, T, size, size)
    return TensorDict(rgb=obs["rgb"], depth=obs["depth"], intrinsics=K, extrinsics=T)


def median_ms(fn, repeats: int) -> tuple[float, torch.Tensor]:
    out = fn()  # warm-up (imports, allocator)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), out


def cover_radius_mm(full: torch.Tensor, cloud: torch.Tensor) -> float:
    d = torch.cat([torch.cdist(chunk, cloud[:, :3]).amin(-1) for chunk in full.split(8192)])
    return 1e3 * float(d.max())


def run(views: int, size: int, num_points: int, repeats: int, batch: int) -> list[tuple]:
    td = scene(views, size)
    full, _ = fuse_rgbd(td["rgb"], td["depth"], td["intrinsics"], td["extrinsics"], bounds=BOUNDS)
    label = f"{views} x {size}^2, M={len(full)}"
    rows = []
    fuse_ms, _ = median_ms(lambda: fuse_rgbd(td["rgb"], td["depth"], td["intrinsics"], td["extrinsics"],
                                             bounds=BOUNDS), repeats)
    variants = [
        ("FPS open3d (baseline)", dict(fps_backend="open3d"), 1),
        ("FPS torch", dict(fps_backend="torch"), 1),
    ]
    if batch > 1:
        variants += [
            (f"FPS torch, batch of {batch}", dict(fps_backend="torch"), batch),
            (f"FPS open3d, batch of {batch}", dict(fps_backend="open3d"), batch),
        ]
    variants += [
        (f"FPS open3d on {16 * num_points} random candidates", dict(fps_candidates=16 * num_points), 1),
        (f"FPS torch on {16 * num_points} random candidates", dict(fps_backend="torch", fps_candidates=16 * num_points), 1),
        ("FPS open3d, voxel_size 3 mm", dict(voxel_size=0.003), 1),
        ("FPS torch, voxel_size 3 mm", dict(fps_backend="torch", voxel_size=0.003), 1),
        ("random", dict(sampling="random"), 1),
        ("random, voxel_size 3 mm", dict(sampling="random", voxel_size=0.003), 1),
    ]
    baseline = None
    rows.append((label, "fuse_rgbd (no resampling)", fuse_ms, None, None))
    for name, kwargs, b in variants:
        t = RGBDToPointCloud(num_points, bounds=BOUNDS, **kwargs)
        data = td if b == 1 else torch.stack([td] * b)
        ms, out = median_ms(lambda t=t, data=data: t(data.clone())["point_cloud"], repeats)
        ms /= b
        cloud = out if b == 1 else out[0]
        baseline = ms if baseline is None else baseline
        rows.append((label, name, ms, ms / baseline, cover_radius_mm(full, cloud)))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-points", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="only the 4 x 64^2 size")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sizes = [(4, 64)] if args.quick else [(4, 64), (8, 256)]
    print(f"# RGB-D fusion, num_points={args.num_points}, torch {torch.__version__}, {args.threads} threads, "
          f"{platform.processor() or platform.machine()}")
    print("| views x size, fused points M | variant | ms / cloud | x baseline | cover radius (mm) |")
    print("|---|---|---:|---:|---:|")
    for views, size in sizes:
        # Batches of the paper's size would take minutes per variant: batching is measured on the small size.
        batch = args.batch if views * size * size <= 4 * 64 * 64 else 1
        for label, name, ms, ratio, cover in run(views, size, args.num_points, args.repeats, batch):
            r = "" if ratio is None else f"{ratio:.2f}"
            c = "" if cover is None else f"{cover:.2f}"
            print(f"| {label} | {name} | {ms:.1f} | {r} | {c} |", flush=True)


if __name__ == "__main__":
    main()

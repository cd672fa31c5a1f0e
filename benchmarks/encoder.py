"""Re-encoding a replay buffer with the PointNet encoder: by chunks that fit the cache, against one big batch.

Between training blocks the recipe re-encodes every stored frame (``refresh_embeddings``: the current, next and
goal clouds, 3 x 360 clouds of 1,024 points at the end of the quickstart, 3 x 700 in ``preset=cpu_long``). Without
autograd :class:`deformnet_rl.modules.PointNetEncoder` takes about ``NO_GRAD_CHUNK_POINTS`` points at a time; the
baseline, in the same process, is the same encoder with the chunk set past the whole batch (one call per 64
clouds, what ``refresh_embeddings`` did before). The script prints both times, their ratio and the largest
difference between the two sets of embeddings.

Usage::

    .venv/bin/python benchmarks/encoder.py                      # 360 clouds of 1,024 points, 3 repeats
    .venv/bin/python benchmarks/encoder.py --clouds 700 --points 2048

Measured 2026-12-21 on the idle 2-core machine (2 threads): 1.23 s against 2.14 s (1.74x), the embeddings the same
to the bit; 180 clouds of 2,048 points 1.39x. In the quickstart it does not show: 12 min 3 s against 12 min 1 s back
to back (README, "Two commands").
"""
from __future__ import annotations

import argparse
import time

import torch

import deformnet_rl.modules.pointnet as pointnet
from deformnet_rl.modules.pointnet import PointNetEncoder


def _time(encoder: PointNetEncoder, clouds: torch.Tensor, batch: int) -> tuple[float, torch.Tensor]:
    t0 = time.perf_counter()
    with torch.no_grad():
        out = torch.cat([encoder.embed(clouds[i:i + batch]) for i in range(0, len(clouds), batch)])
    return time.perf_counter() - t0, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clouds", type=int, default=360)
    parser.add_argument("--points", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=64, help="clouds per call, as the caller passes them")
    args = parser.parse_args()
    if min(args.clouds, args.points, args.repeats, args.batch) < 1:
        parser.error("--clouds, --points, --repeats and --batch must be at least 1")
    torch.manual_seed(0)
    encoder = PointNetEncoder(deformation_dim=64, appearance_dim=16, embedding_latents="deformation").eval()
    clouds = torch.rand(args.clouds, args.points, 6)
    chunk = pointnet.NO_GRAD_CHUNK_POINTS
    times = {"chunked": [], "one call": []}
    outs = {}
    _time(encoder, clouds[:8], args.batch)  # warm-up
    for _ in range(args.repeats):  # interleaved, so both see the same machine
        pointnet.NO_GRAD_CHUNK_POINTS = chunk
        dt, outs["chunked"] = _time(encoder, clouds, args.batch)
        times["chunked"].append(dt)
        pointnet.NO_GRAD_CHUNK_POINTS = args.batch * args.points + 1
        dt, outs["one call"] = _time(encoder, clouds, args.batch)
        times["one call"].append(dt)
    pointnet.NO_GRAD_CHUNK_POINTS = chunk
    best = {k: min(v) for k, v in times.items()}
    print(f"{args.clouds} clouds of {args.points} points, {args.batch} per call, best of {args.repeats}, "
          f"{torch.get_num_threads()} threads")
    print("| path | seconds | clouds/s |\n|---|---|---|")
    print(f"| chunked ({chunk} points per chunk) | {best['chunked']:.2f} | {args.clouds / best['chunked']:.0f} |")
    print(f"| one call per {args.batch} clouds (baseline) | {best['one call']:.2f} | {args.clouds / best['one call']:.0f} |")
    print(f"speed-up {best['one call'] / best['chunked']:.2f}x; largest difference between the embeddings "
          f"{float((outs['chunked'] - outs['one call']).abs().max()):.2e}")


if __name__ == "__main__":
    main()

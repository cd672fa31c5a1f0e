"""Time deformnet_rl.metrics at N = M = 2048 against the alternatives, in the same process.

Prints a markdown table: for each metric the library doing the work, the median wall time over several
runs, the ratio against the baseline of its row group (``x`` > 1 means slower than the baseline), and the
value each implementation computed (they must agree). Targets on a 2-core CPU: CD <= 50 ms, exact
EMD <= 2 s.

Usage:
    python benchmarks/metrics.py [--n 2048] [--repeats 5] [--emd-repeats 3] [--threads 2]
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import ot
import scipy
import torch
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from deformnet_rl.metrics import chamfer_distance, d2cd, earth_movers_distance, soft_iou

TARGETS_S = {"CD": 0.050, "EMD": 2.0}


def median_time(fn, repeats: int, warmup: bool) -> tuple[float, float, float]:
    """Median wall and process CPU time (s) of ``fn()`` over ``repeats`` runs, and its value.

    On a shared machine the CPU time of a single-threaded solver is the steadier figure: it is close to
    the wall time the same call takes on an idle machine.
    """
    value = float(fn()) if warmup else float("nan")
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        value = float(fn())
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return statistics.median(wall), statistics.median(cpu), value


def _format_s(seconds: float) -> str:
    return f"{seconds * 1e3:.1f} ms" if seconds < 1.0 else f"{seconds:.2f} s"


def make_clouds(n: int, m: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A 10 cm cube of particles and a goal of the same material pinched into a taller, thinner block."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, generator=g) * 0.1
    y = torch.rand(m, 3, generator=g) * torch.tensor([0.06, 0.06, 0.25]) + torch.tensor([0.03, 0.02, 0.0])
    return x, y


def torch_cdist_chamfer(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    d = torch.cdist(x, y)
    return d.min(dim=1).values.mean() + d.min(dim=0).values.mean()


def lsa_emd(x: np.ndarray, y: np.ndarray) -> float:
    cost = cdist(x, y)
    rows, cols = linear_sum_assignment(cost)
    return cost[rows, cols].mean()


def dense_grid_soft_iou(x: np.ndarray, y: np.ndarray, lo, hi, res: int) -> float:
    """PlasticineLab's formula on dense res^3 count grids (np.histogramdd), the straightforward way."""
    edges = [np.linspace(lo[i], hi[i], res + 1) for i in range(3)]
    a, _ = np.histogramdd(x, bins=edges)
    b, _ = np.histogramdd(y, bins=edges)
    intersection = (a * b).sum() / (a.max() * b.max())
    union = a.sum() / a.max() + b.sum() / b.max()
    return intersection / (union - intersection)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2048, help="points per set (N = M)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs of the fast metrics")
    parser.add_argument("--emd-repeats", type=int, default=3, help="timed runs of each EMD solver")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    x, y = make_clouds(args.n, args.n)
    x64, y64 = x.double(), y.double()
    xn, yn = x64.numpy(), y64.numpy()
    lo, hi = [0.0, 0.0, 0.0], [0.1, 0.1, 0.25]
    bounds = (lo, hi)

    def sphere_sdf(p):
        return (p - torch.tensor([0.06, 0.05, 0.12], dtype=p.dtype)).norm(dim=-1) - 0.05

    r, e = args.repeats, args.emd_repeats

    def siou_dense():
        return dense_grid_soft_iou(xn, yn, lo, hi, 64)

    def d2cd_dense():
        return torch.cdist(x, y).min(dim=1).values.mean()

    rows = [
        # (metric, implementation, callable, timed runs); "(baseline)" marks the reference of a metric
        ("CD", "deformnet_rl.chamfer_distance (scipy cKDTree, float64)", lambda: chamfer_distance(x, y), r),
        ("CD", "torch.cdist + min, float32 (baseline)", lambda: torch_cdist_chamfer(x, y), r),
        ("CD", "torch.cdist + min, float64", lambda: torch_cdist_chamfer(x64, y64), r),
        ("EMD", "deformnet_rl.earth_movers_distance (POT ot.emd2)", lambda: earth_movers_distance(x, y), e),
        ("EMD", "scipy cdist + linear_sum_assignment (baseline)", lambda: lsa_emd(xn, yn), e),
        ("SIoU", "deformnet_rl.soft_iou (numpy sparse counts, res 64)", lambda: soft_iou(x, y, bounds), r),
        ("SIoU", "np.histogramdd dense grid, res 64 (baseline)", siou_dense, r),
        ("D2CD", "deformnet_rl.d2cd, points (scipy cKDTree)", lambda: d2cd(x, y), r),
        ("D2CD", "torch.cdist + min, float32 (baseline)", d2cd_dense, r),
        ("D2CD (SDF)", "deformnet_rl.d2cd, SDF (torch, analytic sphere)", lambda: d2cd(x, sphere_sdf), r),
    ]

    print(
        f"N = M = {args.n}; torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"scipy {scipy.__version__}, POT {ot.__version__}, numpy {np.__version__}; "
        f"{platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; "
        f"medians of {r} runs after a warm-up, {e} for EMD\n"
    )
    print("| metric | implementation | median wall | median CPU | wall ratio to baseline | value |")
    print("|---|---|---:|---:|---:|---:|")
    results = []
    for metric, name, fn, repeats in rows:
        # EMD solves take seconds and have nothing to warm up; the fast metrics get one warm-up run.
        wall, cpu, value = median_time(fn, repeats, warmup=metric != "EMD")
        results.append((metric, name, wall, cpu, value))
    baselines = {m: wall for m, name, wall, _, _ in results if "(baseline)" in name}
    for metric, name, wall, cpu, value in results:
        ratio = f"{wall / baselines[metric]:.2f}x" if metric in baselines else "n/a"
        print(f"| {metric} | {name} | {_format_s(wall)} | {_format_s(cpu)} | {ratio} | {value:.6f} |")

    print()
    for metric, target in TARGETS_S.items():
        wall, cpu = next((w, c) for m, n, w, c, _ in results if m == metric and n.startswith("deformnet_rl"))
        verdict = "met" if wall <= target else "NOT met"
        print(
            f"target {metric} <= {_format_s(target)}: wall {_format_s(wall)}, CPU {_format_s(cpu)}: {verdict}"
        )


if __name__ == "__main__":
    main()

"""Cost of one NeRFLoss training step (forward + backward) on this machine.

Setup: the default (paper-sized) PointNet encoder and ConditionalNeRF (4 x 256 density MLP, 256-d feature F,
gamma(x) with 10 octaves, gamma(d) with 4), one observation with 8 views of 128 x 128 images and a cloud of
2,048 points, 1,024 rays x 64 stratified samples, float32 on the CPU.

Printed per variant and allocator: ms per step (median over every timed step), matmul FLOPs per step
(counted by ``torch.utils.flop_counter.FlopCounterMode``, forward + backward; elementwise work is not
counted), achieved GFLOP/s, the fraction of this machine's dense float32 matmul throughput (a 2048^3 sgemm
timed just before each step, in the same process), the minor page faults of a step, and its peak memory
(RSS high-water mark over the first two steps above the RSS before them).

Variants:

* ``concat``: the textbook formulation, the baseline: per-sample concatenation of ``[gamma(x), e_d]`` and
  ``[F, e_a, gamma(d)]`` (latents and direction encodings repeated for every sample), separate sin and cos;
* ``factorised``: the library's :class:`~deformnet_rl.modules.ConditionalNeRF`: the latent and direction
  terms of the first layers run once per observation / ray and are broadcast (same function);
* ``compiled``: ``factorised`` with the field under ``torch.compile`` (inductor, CPU), with ``--compile``;
* ``bf16``: ``factorised`` under CPU autocast to bfloat16, with ``--bf16``; its fraction is against a
  bfloat16 sgemm of the same size (reported separately, it is another peak).

Each variant runs under two allocator settings, each cell in its own fresh process (rounds alternate the
order): ``malloc`` = glibc's defaults, where every block above its mmap threshold (at most 32 MiB) is a
fresh mmap, page-faulted in on every step; ``heap`` = :func:`deformnet_rl.allocator.retain_freed_memory`
(what ``deformnet-rl`` runs with), where freed blocks stay on the heap and are reused.

Usage::

    .venv/bin/python benchmarks/nerf.py            # concat vs factorised, each under both allocators
    .venv/bin/python benchmarks/nerf.py --compile --bf16 --repeats 5 --steps 3
    .venv/bin/python benchmarks/nerf.py --device cuda --bf16   # on a GPU (never run here)

The machine may be shared: medians over repeats damp the noise, and only ratios measured in the same run
mean anything.

Measured here (2 cores, torch 2.13 CPU, 2026-12-17, the machine's other jobs paused; sgemm 282-312
GFLOP/s): ``factorised`` with the retained heap 0.70 s per step, **0.577** of the sgemm (870 page faults a
step); under glibc's defaults 1.00 s, 0.464 (287k page faults); the textbook ``concat`` 0.403 -> 0.546 with
the heap. Before the field ran its MLP on 2-D matrices (an in-place ReLU on the view ``nn.Linear`` returns
for a >2-D input made autograd rebuild each hidden layer in backward) the same step ran at 0.31-0.37
(443k-459k page faults). Earlier, on a loaded machine: ``torch.compile`` of the field compiled in 45 s and
gave 0.97x (0.90x on 2026-12-17); bfloat16 autocast ran 1.42x faster than fp32.
"""
from __future__ import annotations

import argparse
import functools
import json
import resource
import statistics
import subprocess
import sys
import time

import torch
from tensordict import TensorDict
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from deformnet_rl.allocator import retain_freed_memory
from deformnet_rl.cameras import intrinsics_from_fov, look_at
from deformnet_rl.modules import ConditionalNeRF, NeRFRenderer, PointNetEncoder
from deformnet_rl.objectives import NeRFLoss

NUM_RAYS, NUM_SAMPLES, VIEWS, IMAGE, POINTS = 1024, 64, 8, 128, 2048


class ConcatField(nn.Module):
    """The per-sample concatenation formulation of the same field, sharing the library field's weights."""

    def __init__(self, field: ConditionalNeRF):
        super().__init__()
        self.field = field
        f = field
        self.density_in = nn.Linear(f.density_in_position.in_features + f.deformation_dim, f.config.hidden_dim)
        self.color_in = nn.Linear(
            f.color_in_feature.in_features + f.appearance_dim
            + (f.color_in_direction.in_features if f.color_in_direction is not None else 0),
            f.config.color_hidden_dim,
        )
        with torch.no_grad():
            self.density_in.weight.copy_(torch.cat([f.density_in_position.weight, f.density_in_latent.weight], 1))
            self.density_in.bias.copy_(f.density_in_position.bias)
            parts = [f.color_in_feature.weight, f.color_in_latent.weight]
            if f.color_in_direction is not None:
                parts.append(f.color_in_direction.weight)
            self.color_in.weight.copy_(torch.cat(parts, 1))
            self.color_in.bias.copy_(f.color_in_feature.bias)
        self.deformation_dim, self.appearance_dim = f.deformation_dim, f.appearance_dim

    @staticmethod
    def _encode(p, num_frequencies):
        freqs = torch.pi * 2.0 ** torch.arange(num_frequencies, dtype=p.dtype, device=p.device)
        scaled = (p[..., None, :] * freqs[:, None]).flatten(-2)
        return torch.cat([p, torch.sin(scaled), torch.cos(scaled)], dim=-1)

    def forward(self, positions, directions, deformation_latent, appearance_latent):
        f = self.field
        lead = positions.shape[:-1]
        x = (positions - f.scene_center) / f.config.scene_radius
        gx = self._encode(x, f.config.position_frequencies)
        h = torch.relu(self.density_in(torch.cat([gx, deformation_latent[..., None, :].expand(*lead, -1)], -1)))
        for layer in f.density_hidden:
            h = torch.relu(layer(h))
        sigma = nn.functional.softplus(f.density_out(h)[..., 0] + f.config.density_bias)
        parts = [f.feature_out(h), appearance_latent[..., None, :].expand(*lead, -1)]
        if f.color_in_direction is not None:
            gd = self._encode(directions, f.config.direction_frequencies)
            parts.append(gd[..., None, :].expand(*lead, -1))
        rgb = torch.sigmoid(f.color_out(torch.relu(self.color_in(torch.cat(parts, -1)))))
        return sigma, rgb


def make_batch() -> TensorDict:
    g = torch.Generator().manual_seed(0)
    angles = torch.arange(VIEWS) * (2 * torch.pi / VIEWS)
    eyes = torch.stack([0.5 * torch.cos(angles), 0.5 * torch.sin(angles), torch.full_like(angles, 0.35)], -1)
    cloud = torch.cat([torch.randn(1, POINTS, 3, generator=g) * 0.05, torch.rand(1, POINTS, 3, generator=g)], -1)
    return TensorDict(
        point_cloud=cloud,
        rgb=torch.randint(0, 256, (1, VIEWS, IMAGE, IMAGE, 3), dtype=torch.uint8, generator=g),
        intrinsics=intrinsics_from_fov(0.8, IMAGE, IMAGE).expand(1, VIEWS, 3, 3).clone(),
        extrinsics=look_at(eyes, torch.zeros(VIEWS, 3))[None],
        batch_size=[1],
    )


def make_loss(variant: str) -> NeRFLoss:
    torch.manual_seed(0)
    field = ConditionalNeRF()
    if variant == "concat":
        field = ConcatField(field)
    elif variant == "compiled":
        field = torch.compile(field, dynamic=False)
    renderer = NeRFRenderer(field, num_samples=NUM_SAMPLES)
    return NeRFLoss(PointNetEncoder(), renderer, num_rays=NUM_RAYS)


def step(loss: NeRFLoss, batch: TensorDict, variant: str) -> None:
    loss.zero_grad(set_to_none=True)
    with torch.autocast(batch.device.type, dtype=torch.bfloat16, enabled=variant == "bf16"):
        out = loss(batch.clone())
    out["loss_rec"].backward()


def matmul_gflops(dtype=torch.float32, n: int = 2048, repeats: int = 5, device: str = "cpu") -> float:
    a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(repeats))
    return 2 * n**3 / best / 1e9


def _sync() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def _timed(fn) -> float:
    """Wall time of ``fn``; on CUDA the queued kernels are waited for on both sides."""
    _sync()
    t = time.perf_counter()
    fn()
    _sync()
    return time.perf_counter() - t


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


ALLOCATORS = ("malloc", "heap")


def set_allocator(name: str) -> None:
    """In a fresh process: ``malloc`` leaves glibc's defaults untouched, ``heap`` retains freed memory."""
    if name == "heap" and not retain_freed_memory(True):
        raise SystemExit("the heap setting needs Linux with glibc (deformnet_rl.allocator)")


def _minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def worker(allocator: str, variant: str, steps: int, device: str = "cpu") -> dict:
    """One fresh process, one allocator, one variant: a warm-up step, then ``steps`` timed steps, each
    beside an sgemm of the same moment; the peak memory of the first two steps (RSS high-water mark above
    the RSS before them; on CUDA the device's peak allocation above its allocation before them)."""
    set_allocator(allocator)
    batch, loss = make_batch().to(device), make_loss(variant).to(device)
    base = torch.cuda.memory_allocated() if device == "cuda" else _rss_bytes()
    first = _timed(functools.partial(step, loss, batch, variant))  # includes compilation if any
    step(loss, batch, variant)
    if device == "cuda":  # like the RSS one: above what the weights and the batch held before the steps
        peak = torch.cuda.max_memory_allocated() - base
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base
    with FlopCounterMode(display=False) as counter:
        step(loss, batch, variant)
    rows = []
    for _ in range(steps):
        sgemm = matmul_gflops(torch.bfloat16 if variant == "bf16" else torch.float32, repeats=2, device=device)
        f0 = _minor_faults()
        dt = _timed(functools.partial(step, loss, batch, variant))
        rows.append(dict(s=dt, faults=_minor_faults() - f0, sgemm_gflops=sgemm))
    return dict(flops=counter.get_total_flops(), first_step_s=first, peak_bytes=peak, steps=rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3,
                        help="rounds; each runs one fresh process per variant and allocator (order alternating)")
    parser.add_argument("--steps", type=int, default=2, help="timed steps per variant in each process")
    parser.add_argument("--compile", action="store_true", help="also time the torch.compile'd field")
    parser.add_argument("--bf16", action="store_true", help="also time bfloat16 autocast")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                        help="where the step runs (cuda: never run here, no GPU); the fraction is then of the "
                             "device's own sgemm")
    parser.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args()
    if args.worker:
        allocator, variant, steps, device = args.worker
        print(json.dumps(worker(allocator, variant, int(steps), device)))
        return

    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA device (torch.cuda.is_available() is False)")
    variants = ["concat", "factorised"] + (["compiled"] if args.compile else []) + (["bf16"] if args.bf16 else [])
    where = torch.cuda.get_device_name() if args.device == "cuda" else f"{torch.get_num_threads()} threads"
    print(f"torch {torch.__version__}, {args.device} ({where}); {NUM_RAYS} rays x {NUM_SAMPLES} samples, "
          f"{VIEWS} views of {IMAGE}^2, {POINTS} points; {args.repeats} rounds x {args.steps} steps")
    # the two formulations compute the same function
    ref, fac = make_loss("concat"), make_loss("factorised")
    o, d = torch.zeros(4, 3), nn.functional.normalize(torch.randn(4, 3), dim=-1)
    x = o[:, None] + torch.rand(4, 8, 1) * d[:, None]
    e_d, e_a = torch.randn(4, 64), torch.randn(4, 16)
    assert torch.allclose(ref.renderer.field(x, d, e_d, e_a)[1], fac.renderer.field(x, d, e_d, e_a)[1], atol=1e-5)

    # Rounds alternate the allocators' order so that load from other processes on a shared machine hits
    # both alike; every step's fraction uses the sgemm measured just before it in the same process.
    cells = [(v, a) for v in variants for a in ALLOCATORS]
    runs = {c: [] for c in cells}
    for r in range(args.repeats):
        for v, a in (cells if r % 2 == 0 else cells[::-1]):
            proc = subprocess.run([sys.executable, __file__, "--worker", a, v, str(args.steps), args.device],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                raise SystemExit(f"worker {v}/{a} failed:\n{proc.stderr[-2000:]}")
            runs[(v, a)].append(json.loads(proc.stdout.strip().splitlines()[-1]))
    rows = []
    for v in variants:
        for a in ALLOCATORS:
            done = runs[(v, a)]
            flops = done[0]["flops"]
            steps = [st for run in done for st in run["steps"]]
            ms = statistics.median(st["s"] for st in steps) * 1e3
            frac = statistics.median(flops / st["s"] / 1e9 / st["sgemm_gflops"] for st in steps)
            mem = statistics.median(run["peak_bytes"] for run in done) / 2**20
            rows.append(dict(variant=v, allocator=a, ms=ms, ms_min=min(st["s"] for st in steps) * 1e3,
                             gflop=flops / 1e9, gflops=flops / (ms / 1e3) / 1e9, fraction=frac, peak_mib=mem,
                             sgemm_gflops=statistics.median(st["sgemm_gflops"] for st in steps),
                             minor_faults=int(statistics.median(st["faults"] for st in steps)),
                             first_step_s=statistics.median(run["first_step_s"] for run in done)))
            r = rows[-1]
            print(f"{v:>10} {a:>6}: {ms:8.1f} ms/step (min {r['ms_min']:.1f}), {r['gflop']:6.2f} GFLOP, "
                  f"{r['gflops']:6.1f} GFLOP/s, sgemm {r['sgemm_gflops']:6.1f} GFLOP/s, fraction of the sgemm "
                  f"{frac:.3f}, {r['minor_faults']:7d} page faults/step, peak memory {mem:7.1f} MiB", flush=True)
    base = rows[0]
    for r in rows[1:]:
        print(f"{r['variant']}/{r['allocator']} vs {base['variant']}/{base['allocator']}: "
              f"{base['ms'] / r['ms']:.2f}x faster, fraction {r['fraction'] / base['fraction']:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(rows=rows), f, indent=2)


if __name__ == "__main__":
    main()

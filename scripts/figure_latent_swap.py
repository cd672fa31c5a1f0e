"""Train the DeformNet representation briefly on synthetic scenes and draw the latent swap (paper Fig. 2(c)).

Two shapes are rendered under two lighting conditions by :mod:`deformnet_rl.synthetic`; a PointNet encoder
and a conditional NeRF are trained with :class:`~deformnet_rl.objectives.NeRFLoss` on all four observations.
The figure then shows, per shape: the observation under light A, the observation of the *other* shape under
light B (source of e_a), the render with e_d of the first and e_a of the second, and the true image of the
first shape under light B for reference.

Usage::

    .venv/bin/python scripts/figure_latent_swap.py --iterations 300 --out docs/figures/latent_swap.png
"""
from __future__ import annotations

import argparse
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from deformnet_rl.modules import ConditionalNeRF, NeRFRenderer, PointNetEncoder  # noqa: E402
from deformnet_rl.objectives import NeRFLoss  # noqa: E402
from deformnet_rl.representation import latent_swap, render_views, synthetic_observations  # noqa: E402
from deformnet_rl.synthetic import Box, Light, Sphere, ring_cameras  # noqa: E402

# Light grey albedo and two clearly different lights, so that the transferred lighting is visible.
SCENES = [
    [Sphere((0.03, 0.03, -0.02), 0.055, (0.85, 0.8, 0.75))],
    [Box((-0.03, -0.03, 0.03), (0.03, 0.03, 0.08), (0.85, 0.8, 0.75))],
]
LIGHTS = [
    Light(direction=(0.3, 0.2, 1.0), color=(1.0, 0.8, 0.55), intensity=1.0, ambient=0.25),
    Light(direction=(-0.6, 0.4, 0.4), color=(0.45, 0.65, 1.0), intensity=1.1, ambient=0.3),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--size", type=int, default=24, help="image height = width in pixels")
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--out", default="docs/figures/latent_swap.png")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    S = args.size
    K, T = ring_cameras(args.views, image_width=S, image_height=S, fov_y=0.45)
    data = synthetic_observations(SCENES, LIGHTS, K, T, S, S, num_points=192, seed=args.seed)

    encoder = PointNetEncoder(point_dims=(16, 32, 64), head_dims=(32,))
    # CPU-sized: a few minutes on 2 cores; the paper-sized defaults need a GPU for this many steps
    field = ConditionalNeRF(hidden_dim=48, num_density_layers=2, feature_dim=48, color_hidden_dim=16,
                            position_frequencies=5, direction_frequencies=1)
    renderer = NeRFRenderer(field, near=0.45, far=0.8, num_samples=16)
    loss = NeRFLoss(encoder, renderer, num_rays=192)
    optim = torch.optim.Adam(loss.parameters(), lr=5e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, args.iterations, eta_min=3e-4)
    start = time.time()
    for it in range(args.iterations):
        out = loss(data.clone())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optim.zero_grad()
        total.backward()
        optim.step()
        sched.step()
        if it % 50 == 0 or it == args.iterations - 1:
            print(f"iter {it:4d}  loss_rec {out['loss_rec'].item():.5f}  psnr {out['psnr'].item():5.2f} dB  "
                  f"{time.time() - start:6.1f} s", flush=True)

    # observation index = scene * len(LIGHTS) + light
    view = 0
    fig, axes = plt.subplots(2, 5, figsize=(12.5, 6.0))
    for row, (shape_obs, light_obs, reference) in enumerate([(0, 3, 1), (2, 1, 3)]):
        swap = latent_swap(encoder, renderer, data[shape_obs]["point_cloud"], data[light_obs]["point_cloud"],
                           K, T, S, S)
        own = render_views(encoder, renderer, data[shape_obs]["point_cloud"], K, T, S, S)
        panels = [
            (data[shape_obs]["rgb"][view], "observation 1 (shape, light A)"),
            (data[light_obs]["rgb"][view], "observation 2 (light B)"),
            (own["rgb"][view], "render: e_d 1, e_a 1"),
            (swap["rgb"][view], "swap: e_d 1, e_a 2"),
            (data[reference]["rgb"][view], "truth: shape 1, light B"),
        ]
        for ax, (img, title) in zip(axes[row], panels, strict=True):
            img = img.float() / 255.0 if img.dtype == torch.uint8 else img
            ax.imshow(img.clamp(0, 1).numpy(), interpolation="nearest")
            ax.set_title(title, fontsize=9)
            ax.axis("off")
    fig.suptitle(f"DeformNet latent swap (lighting transfer), {args.iterations} iterations on "
                 f"{len(SCENES)} shapes x {len(LIGHTS)} lights, {args.views} views of {S}x{S}", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

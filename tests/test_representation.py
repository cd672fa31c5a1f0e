"""End-to-end checks of the representation: a short CPU training run on synthetic multi-view scenes.

Data: 2 shapes (a sphere, a tall box) x 2 lighting conditions (warm white from above, dim blue from the
side), 6 training views of 16 x 16 on a ring; held-out views sit halfway between the training cameras.
One module-scoped training run (about 200 Adam steps) feeds all tests below.

Thresholds, measured on this setup (seed 0, 200 steps; 33 s for the whole file on a lightly
loaded 2-core machine, up to 8 min when other jobs saturate it) and set with margin:

* held-out PSNR beats the mean-color baseline (each held-out image predicted by its own mean color, an
  oracle the model does not get) by ``MIN_PSNR_GAIN_DB`` = 3 dB; measured gains: 4.1 to 6.9 dB;
* the training loss (mean of the last 10 steps) falls below half of its first 10 (measured: 0.25x);
* the swap's silhouette (opacity > 0.5) has IoU > 0.4 with the shape observation's true mask (measured
  0.68: 16-pixel images after a short run are blurry) and beats the IoU with the other shape's mask
  (measured 0.125; the two true masks overlap with IoU 0.10) by 0.25;
* the swap's mean surface color (rgb / opacity) is less than half as far from the truth (the same shape
  under the other light) as from the lighting it replaces, both against the model's own renders of the
  two observations (measured ratios 0.00, 0.12, 0.19) and against the true images (0.06, 0.21, 0.14).
"""
import math

import pytest
import torch

from deformnet_rl.modules import ConditionalNeRF, NeRFRenderer, PointNetEncoder
from deformnet_rl.objectives import NeRFLoss
from deformnet_rl.representation import latent_swap, render_views, synthetic_observations
from deformnet_rl.synthetic import Box, Light, Sphere, ring_cameras

SIZE, VIEWS, ITERATIONS = 16, 6, 200
MIN_PSNR_GAIN_DB = 3.0
SCENES = [
    [Sphere((0.03, 0.03, -0.02), 0.055, (0.9, 0.55, 0.25))],
    [Box((-0.03, -0.03, 0.03), (0.03, 0.03, 0.08), (0.9, 0.55, 0.25))],
]
LIGHTS = [
    Light(direction=(0.3, 0.2, 1.0), color=(1.0, 0.95, 0.85), intensity=1.0, ambient=0.25),
    Light(direction=(-0.6, 0.4, 0.4), color=(0.35, 0.55, 1.0), intensity=0.8, ambient=0.35),
]


def _rotate_z(T, angle):
    c, s = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    return R @ T


@pytest.fixture(scope="module")
def trained():
    torch.manual_seed(0)
    K, T = ring_cameras(VIEWS, image_width=SIZE, image_height=SIZE, fov_y=0.45)
    data = synthetic_observations(SCENES, LIGHTS, K, T, SIZE, SIZE, num_points=128)
    T_held = _rotate_z(T, math.pi / VIEWS)
    held = synthetic_observations(SCENES, LIGHTS, K, T_held, SIZE, SIZE, num_points=128)
    encoder = PointNetEncoder(point_dims=(16, 32, 64), head_dims=(32,))
    field = ConditionalNeRF(hidden_dim=32, num_density_layers=2, feature_dim=32, color_hidden_dim=16,
                            position_frequencies=4, direction_frequencies=1)
    # tight bounds around the objects (cameras are 0.61 m from the target): fewer samples suffice
    renderer = NeRFRenderer(field, near=0.45, far=0.8, num_samples=16)
    loss = NeRFLoss(encoder, renderer, num_rays=128)
    optim = torch.optim.Adam(loss.parameters(), lr=5e-3)
    history = []
    for _ in range(ITERATIONS):
        out = loss(data.clone())
        optim.zero_grad()
        out["loss_rec"].backward()
        optim.step()
        history.append(out["loss_rec"].item())
    return dict(encoder=encoder, renderer=renderer, data=data, held=held, K=K, T=T, T_held=T_held,
                history=history)


def _psnr(a, b):
    return float(-10 * torch.log10(((a - b) ** 2).mean()))


def _iou(a, b):
    return float((a & b).sum() / (a | b).sum())


def test_training_lowers_the_reconstruction_loss(trained):
    h = trained["history"]
    first, last = sum(h[:10]) / 10, sum(h[-10:]) / 10
    assert last < 0.5 * first, (first, last)


def test_held_out_views_beat_the_mean_color_baseline(trained):
    gains = []
    for i in range(len(trained["held"])):
        obs = trained["held"][i]
        gt = obs["rgb"].float() / 255.0
        # encode the training-view cloud of the same scene; render the unseen cameras
        cloud = trained["data"][i]["point_cloud"]
        pred = render_views(trained["encoder"], trained["renderer"], cloud, obs["intrinsics"], obs["extrinsics"],
                            SIZE, SIZE)["rgb"]
        baseline = gt.reshape(-1, 3).mean(0).expand_as(gt)
        gains.append(_psnr(pred, gt) - _psnr(baseline, gt))
    assert min(gains) > MIN_PSNR_GAIN_DB, gains


def test_latent_swap_keeps_the_silhouette_of_the_shape_observation(trained):
    data, K, T = trained["data"], trained["K"], trained["T"]
    # shape from the box under light A (index 2), appearance from the sphere under light B (index 1)
    swap = latent_swap(trained["encoder"], trained["renderer"], data[2]["point_cloud"], data[1]["point_cloud"],
                       K, T, SIZE, SIZE)
    own = render_views(trained["encoder"], trained["renderer"], data[2]["point_cloud"], K, T, SIZE, SIZE)
    # density reads e_d only: the geometry of the swap is exactly that of the shape observation
    assert torch.equal(swap["opacity"], own["opacity"]) and torch.equal(swap["depth"], own["depth"])
    silhouette = swap["opacity"] > 0.5
    box_mask = data[2]["rgb"].float().sum(-1) > 0
    sphere_mask = data[1]["rgb"].float().sum(-1) > 0
    iou_box, iou_sphere = _iou(silhouette, box_mask), _iou(silhouette, sphere_mask)
    assert iou_box > 0.4 and iou_box > iou_sphere + 0.25, (iou_box, iou_sphere)


@pytest.mark.parametrize("shape_index, light_index, truth_index", [(0, 1, 1), (2, 1, 3), (3, 0, 2)])
def test_latent_swap_takes_the_color_statistics_of_the_light_observation(trained, shape_index, light_index,
                                                                         truth_index):
    data, K, T = trained["data"], trained["K"], trained["T"]
    enc, ren = trained["encoder"], trained["renderer"]
    swap = latent_swap(enc, ren, data[shape_index]["point_cloud"], data[light_index]["point_cloud"], K, T,
                       SIZE, SIZE)
    # the truth observation shows the same shape under the other light
    kept = render_views(enc, ren, data[shape_index]["point_cloud"], K, T, SIZE, SIZE)
    truth = render_views(enc, ren, data[truth_index]["point_cloud"], K, T, SIZE, SIZE)
    # Over a black background a short run leaves partial opacity (rgb = opacity x surface color), which
    # darkens the renders; dividing by the opacity compares surface colors. Pixels: inside the true mask
    # and the rendered silhouette.
    mask = (data[shape_index]["rgb"].float().sum(-1) > 0) & (swap["opacity"] > 0.5)
    assert mask.sum() > 20

    def surface_mean(out):
        return (out["rgb"][mask] / out["opacity"][mask, None]).mean(0)

    mean_swap = surface_mean(swap)
    # against the model's own renders of both lightings: the swap is the re-lit render
    to_truth = (mean_swap - surface_mean(truth)).norm()
    to_kept = (mean_swap - surface_mean(kept)).norm()
    assert to_truth < 0.5 * to_kept, (float(to_truth), float(to_kept))
    # against the images: nearer to the true re-lit image than to the observation it was built from
    gt_truth = (data[truth_index]["rgb"].float() / 255.0)[mask].mean(0)  # masks agree: same shape
    gt_kept = (data[shape_index]["rgb"].float() / 255.0)[mask].mean(0)
    assert (mean_swap - gt_truth).norm() < 0.5 * (mean_swap - gt_kept).norm(), (mean_swap, gt_truth, gt_kept)

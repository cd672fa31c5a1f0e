"""Per-episode reseeding (deformnet_rl.seeding): the generators TorchRL's set_seed does not reach."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, TransformedEnv

from deformnet_rl.planners import ICEMPlanner
from deformnet_rl.planners.control_problems import PendulumSwingUpEnv
from deformnet_rl.seeding import mixed_seed, reseed_episode, seeded_modules
from deformnet_rl.synthetic import Box, Sphere, render_rgbd, ring_cameras
from deformnet_rl.transforms import RGBDToPointCloud


def test_mixed_seed_is_a_pure_function_of_both_seeds():
    assert mixed_seed(0, 1000) == mixed_seed(0, 1000)
    seeds = {mixed_seed(own, episode) for own in (0, 1, -1) for episode in range(1000, 1010)}
    assert len(seeds) == 30  # no two (own, episode) pairs share a stream
    assert all(0 <= s < 2**63 for s in seeds)
    for bad in (1.5, "3", True, None):
        with pytest.raises(ValueError, match="episode seed: expected an integer"):
            mixed_seed(0, bad)
    with pytest.raises(ValueError, match="own seed: expected an integer"):
        mixed_seed(0.5, 3)


def _views():
    shapes = [Sphere((0.0, 0.0, 0.05), 0.05, (0.9, 0.2, 0.1)), Box((0.0, 0.0, 0.0), (0.1, 0.1, 0.01))]
    K, T = ring_cameras(num_views=2, image_width=32, image_height=32)
    obs = render_rgbd(shapes, K, T, 32, 32)
    return TensorDict(rgb=obs["rgb"], depth=obs["depth"], intrinsics=K, extrinsics=T)


@pytest.mark.parametrize("sampling", ["random", "fps"])
def test_fusion_reseed_repeats_an_episode_whatever_ran_before(sampling):
    td = _views()
    fuse = RGBDToPointCloud(128, bounds=([-0.2, -0.2, -0.05], [0.2, 0.2, 0.2]), sampling=sampling, seed=3)
    fuse.reseed(1000)
    first = fuse(td.clone())["point_cloud"]
    fuse(td.clone())  # another episode's frames draw from the same generator
    assert not torch.equal(fuse(td.clone())["point_cloud"], first)  # without a reseed: another subset
    fuse.reseed(1000)
    assert torch.equal(fuse(td.clone())["point_cloud"], first)
    fuse.reseed(1001)
    assert not torch.equal(fuse(td.clone())["point_cloud"], first)
    other = RGBDToPointCloud(128, bounds=([-0.2, -0.2, -0.05], [0.2, 0.2, 0.2]), sampling=sampling, seed=4)
    other.reseed(1000)  # the transform's own seed still counts
    assert not torch.equal(other(td.clone())["point_cloud"], first)


def test_planner_reseed_repeats_its_candidates():
    env = PendulumSwingUpEnv()

    def episode(planner, seed=None):
        torch.manual_seed(0)  # the same start state every time
        planner.reset()  # no warm start: rollout on a model env writes no is_init
        if seed is not None:
            planner.reseed(seed)
        return env.rollout(3, planner)["action"]

    planner = ICEMPlanner(env, 6, 2, 16, 4, seed=7)
    first = episode(planner, 1000)
    assert not torch.equal(episode(planner), first)  # the generator moved on
    assert torch.equal(episode(planner, 1000), first)
    assert torch.equal(episode(ICEMPlanner(env, 6, 2, 16, 4, seed=7), 1000), first)  # a new planner, same seeds
    assert not torch.equal(episode(planner, 1001), first)
    assert not torch.equal(episode(ICEMPlanner(env, 6, 2, 16, 4, seed=8), 1000), first)  # its own seed counts


class _Policy(torch.nn.Module):
    def __init__(self, planner):
        super().__init__()
        self.planner = planner


def test_reseed_episode_finds_the_transforms_of_nested_envs_and_the_policy_planner():
    fuse = RGBDToPointCloud(64, seed=0)
    inner = TransformedEnv(PendulumSwingUpEnv(), Compose(fuse, InitTracker()))
    env = TransformedEnv(inner, InitTracker(), auto_unwrap=False)  # as evaluate_policy wraps it (the primer)
    planner = ICEMPlanner(PendulumSwingUpEnv(), 4, 2, 8, 2, seed=0)
    found = seeded_modules(env, _Policy(planner))
    assert found == [fuse, planner]
    assert seeded_modules(env, None) == [fuse]
    (copied,) = seeded_modules(TransformedEnv(inner, InitTracker()), None)  # TorchRL unwraps it, copying the transform
    assert isinstance(copied, RGBDToPointCloud)
    reseed_episode(env, _Policy(planner), 12)
    a = (torch.rand(2), torch.rand(2, generator=fuse._generator), torch.rand(2, generator=planner._generator))
    reseed_episode(env, _Policy(planner), 12)
    b = (torch.rand(2), torch.rand(2, generator=fuse._generator), torch.rand(2, generator=planner._generator))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    for bad in (-1, 2.0, None):
        with pytest.raises(ValueError, match="seed: expected a non-negative integer"):
            reseed_episode(env, None, bad)

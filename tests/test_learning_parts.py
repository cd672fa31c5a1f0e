"""The parts added to make the chain learn: box-clipped rays, masked and depth-supervised NeRF loss,
standardised embeddings, hindsight goal relabeling, the terminal objective, action encoding, the prior
prediction loss, the diagnostics and the sim oracle."""
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from deformnet_rl.cameras import intrinsics_from_fov, look_at
from deformnet_rl.diagnostics import (
    dynamics_diagnostics,
    encoder_diagnostics,
    encoder_rank_difference,
    goal_distance_diagnostics,
    imagined_diagnostics,
    nerf_diagnostics,
    one_step_error_norm,
    pairwise_chamfer,
    pairwise_soft_iou,
    reward_diagnostics,
)
from deformnet_rl.latent_dynamics import LatentDynamicsEnsemble
from deformnet_rl.metrics import chamfer_distance, d2cd, soft_iou
from deformnet_rl.modules import ConditionalNeRF, NeRFRenderer, PointNetEncoder
from deformnet_rl.modules.rendering import ray_box_intersection, sample_stratified
from deformnet_rl.objectives.dynamics_loss import DeformNetDynamicsLoss
from deformnet_rl.objectives.nerf_loss import NeRFLoss, object_mask
from deformnet_rl.relabeling import GoalRelabeler
from deformnet_rl.world_model import DeformNetLatentEnv, DeformNetWorldModel

BOX = [[-0.05, -0.05, -0.05], [0.05, 0.05, 0.05]]


def _views(B=2, V=2, R=12):
    eyes = torch.tensor([[0.3, 0.0, 0.2], [-0.3, 0.0, 0.2]])[:V]
    T = look_at(eyes, torch.zeros(V, 3)).expand(B, V, 4, 4)
    K = intrinsics_from_fov(0.8, R, R).expand(B, V, 3, 3)
    rgb = torch.randint(0, 256, (B, V, R, R, 3), dtype=torch.uint8)
    depth = torch.full((B, V, R, R, 1), 0.36)  # ~ the box centre along the optical axis
    depth[..., : R // 2, :, :] = 0.0  # no return on the upper half
    return rgb, depth, K, T


def test_ray_box_intersection_clips_to_the_box_and_empties_missing_rays():
    o = torch.tensor([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    t0, t1 = ray_box_intersection(o, d, torch.tensor(BOX[0]), torch.tensor(BOX[1]))
    assert float(t0[0]) == pytest.approx(0.95) and float(t1[0]) == pytest.approx(1.05)
    assert float(t1[1] - t0[1]) == 0.0  # misses the box: an empty interval
    t = sample_stratified(t0, t1, (2,), 8, perturb=True)
    assert bool(((t >= 0.95 - 1e-6) & (t <= 1.05 + 1e-6))[0].all()) and float(t[1].max() - t[1].min()) == 0.0


def test_a_renderer_with_bounds_shows_the_background_on_rays_that_miss_the_box():
    field = ConditionalNeRF(hidden_dim=16, feature_dim=16, color_hidden_dim=8, num_density_layers=1)
    renderer = NeRFRenderer(field, near=0.0, far=2.0, num_samples=8, bounds=BOX,
                            background_color=(0.2, 0.4, 0.6)).eval()
    o, d = torch.tensor([[1.0, 1.0, 1.0]]), torch.tensor([[0.0, 0.0, -1.0]])
    with torch.no_grad():
        out = renderer(o, d, torch.zeros(1, 64), torch.zeros(1, 16))
    assert float(out["opacity"]) == 0.0 and out["rgb"][0].tolist() == pytest.approx([0.2, 0.4, 0.6])
    with pytest.raises(ValueError, match="bounds"):
        NeRFRenderer(field, bounds=[[0, 0, 0], [0, 1, 1]])


def test_object_mask_marks_pixels_whose_depth_lands_in_the_box():
    rgb, depth, K, T = _views(B=1)
    from deformnet_rl.cameras import pixel_coordinates
    from deformnet_rl.modules.rendering import rays_through_pixels

    uv = pixel_coordinates(12, 12).reshape(-1, 2)
    o, d, s = rays_through_pixels(K[0], T[0], uv)
    mask = object_mask(depth[0].reshape(2, -1), o, d, s, BOX)
    assert not bool(mask.reshape(2, 12, 12)[:, :6].any())  # no depth return
    assert bool(mask.reshape(2, 12, 12)[:, 6:].any())


def test_nerf_loss_masks_the_background_and_supervises_depth():
    rgb, depth, K, T = _views()
    encoder = PointNetEncoder(point_dims=(16, 32), head_dims=(16,))
    field = ConditionalNeRF(hidden_dim=16, feature_dim=16, color_hidden_dim=8, num_density_layers=1)
    renderer = NeRFRenderer(field, near=0.1, far=0.8, num_samples=8, bounds=BOX)
    loss = NeRFLoss(encoder, renderer, num_rays=64, workspace_bounds=BOX, object_ray_fraction=1.0,
                    depth_weight=1.0)
    td = TensorDict(point_cloud=torch.rand(2, 50, 6) * 0.05, rgb=rgb, depth=depth, intrinsics=K, extrinsics=T,
                    batch_size=[2])
    out = loss(td)
    assert {"loss_rec", "loss_depth", "object_fraction"} <= set(out.keys())
    assert 0 < float(out["object_fraction"]) < 0.5
    (out["loss_rec"] + out["loss_depth"]).backward()
    with pytest.raises(ValueError, match="workspace_bounds"):
        NeRFLoss(encoder, renderer, object_ray_fraction=0.5)
    with pytest.raises(ValueError, match="object_ray_fraction"):
        NeRFLoss(encoder, renderer, workspace_bounds=BOX, object_ray_fraction=1.5)


def test_embedding_standardisation_gives_unit_rms_deviation_and_round_trips_the_latents():
    encoder = PointNetEncoder(point_dims=(16, 32), head_dims=(16,)).eval()
    clouds = torch.rand(8, 40, 6)
    encoder.fit_embedding_normalization(clouds)
    embedding, e_d, e_a = encoder(clouds)
    assert float(embedding.mean(0).abs().max()) < 1e-4
    assert float(embedding.pow(2).mean().sqrt()) == pytest.approx(1.0, rel=1e-3)
    d, a = encoder.latents_from_embedding(embedding)
    assert torch.allclose(d, e_d, atol=1e-5) and torch.allclose(a, e_a, atol=1e-5)
    with pytest.raises(ValueError, match="B >= 2"):
        encoder.fit_embedding_normalization(clouds[:1])


def test_goal_relabeler_rewrites_goal_and_reward_from_the_cost_matrix():
    relabel = GoalRelabeler(fraction=1.0, reward_scale=100.0, seed=0)
    goals = torch.eye(3)
    costs = torch.tensor([[0.01, 0.02, 0.03], [0.04, 0.05, 0.06]])
    relabel.set_pool(goals, costs)
    batch = TensorDict({"frame_index": torch.tensor([[0, 1], [1, 0]]), "goal_embedding": torch.zeros(2, 2, 3),
                        "next": {"reward": torch.zeros(2, 2, 1)}}, [2, 2])
    out = relabel(batch)
    for b in range(2):
        g = int(out["goal_embedding"][b, 0].argmax())
        assert torch.equal(out["goal_embedding"][b, 1], goals[g])
        expected = -costs[batch["frame_index"][b], g] * 100.0
        assert torch.allclose(out["next", "reward"][b, :, 0], expected)
    with pytest.raises(ValueError, match="frame_index"):
        relabel(TensorDict({"goal_embedding": torch.zeros(1, 2, 3), "next": {"reward": torch.zeros(1, 2, 1)}},
                           [1, 2]))
    with pytest.raises(ValueError, match="beyond"):
        relabel(TensorDict({"frame_index": torch.tensor([[5, 6]]), "goal_embedding": torch.zeros(1, 2, 3),
                            "next": {"reward": torch.zeros(1, 2, 1)}}, [1, 2]))
    with pytest.raises(ValueError, match="fraction"):
        GoalRelabeler(fraction=2.0)


def test_goal_relabeler_future_goals_are_the_sequences_own_last_state():
    relabel = GoalRelabeler(fraction=0.0, future_fraction=1.0, reward_scale=100.0, cost_fn=chamfer_distance)
    particles = torch.rand(3, 4, 10, 3)  # (B, T, P, 3) next states
    embedding = torch.randn(3, 4, 5)
    batch = TensorDict({"goal_embedding": torch.zeros(3, 4, 5),
                        "next": {"reward": torch.ones(3, 4, 1), "particles": particles, "embedding": embedding}},
                       [3, 4])
    out = relabel(batch)
    assert torch.equal(out["goal_embedding"], embedding[:, -1:].expand(-1, 4, -1))
    assert torch.allclose(out["next", "reward"][:, -1, 0], torch.zeros(3), atol=1e-6)  # the goal itself
    expected = -chamfer_distance(particles[1, 0], particles[1, -1]) * 100.0
    assert torch.isclose(out["next", "reward"][1, 0, 0], expected)
    assert bool((out["next", "reward"][:, :-1] < 0).all())
    with pytest.raises(ValueError, match="particles"):
        relabel(batch.exclude(("next", "particles")))
    with pytest.raises(ValueError, match="cost_fn"):
        GoalRelabeler(future_fraction=0.5)
    with pytest.raises(ValueError, match="at most 1"):
        GoalRelabeler(fraction=0.7, future_fraction=0.5, cost_fn=chamfer_distance)


def test_pairwise_soft_iou_equals_the_metric_for_every_pair_and_names_an_empty_grid():
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(6, 300, 3, generator=g) * 0.1, torch.rand(4, 300, 3, generator=g) * 0.12
    bounds = ([0.0, 0.0, 0.0], [0.1, 0.1, 0.1])
    pairs = pairwise_soft_iou(a, b, bounds, resolution=8)
    assert pairs.shape == (6, 4)
    expected = np.array([[float(soft_iou(x, y, bounds, 8)) for y in b] for x in a])
    np.testing.assert_allclose(pairs, expected, atol=1e-9)
    np.testing.assert_allclose(pairwise_soft_iou(b, a, bounds, 8), pairs.T, atol=1e-12)  # symmetric
    with pytest.raises(ValueError, match=r"particles_b\[1\] lies inside bounds"):
        pairwise_soft_iou(a, torch.stack([b[0], b[1] + 1.0]), bounds, 8)
    with pytest.raises(ValueError, match=r"\(n, P, 3\)"):
        pairwise_soft_iou(a[0], b, bounds, 8)


def test_relabeling_costs_follow_the_task_metric():
    from types import SimpleNamespace

    from omegaconf import OmegaConf

    from deformnet_recipes.deformnet.deformnet import relabel_costs

    bounds = np.array([[0.0, 0.0, 0.0], [0.1, 0.1, 0.1]])
    env = SimpleNamespace(_env=SimpleNamespace(unwrapped=SimpleNamespace(soft_iou_grid=(bounds, 8))))
    g = torch.Generator().manual_seed(1)
    x, y = torch.rand(3, 200, 3, generator=g) * 0.1, torch.rand(3, 200, 3, generator=g) * 0.1
    pairwise, batched = relabel_costs(OmegaConf.create({"task": {"metrics": ["soft_iou"]}}), env)
    np.testing.assert_allclose(np.diag(pairwise(x, y)), 1.0 - soft_iou(x, y, bounds, 8).numpy(), atol=1e-6)
    np.testing.assert_allclose(batched(x, y).numpy(), 1.0 - soft_iou(x, y, bounds, 8).numpy())
    pairwise, batched = relabel_costs(OmegaConf.create({"task": {"metrics": ["chamfer_distance"]}}), env)
    np.testing.assert_allclose(np.diag(pairwise(x, y)), chamfer_distance(x, y).numpy(), rtol=1e-5)
    # a region goal (D2CD) is not a state: no relabeling, unless a stored state's grains serve as the target set
    off = OmegaConf.create({"task": {"metrics": ["d2cd"]}, "dynamics": {"relabel_regions": False}})
    assert relabel_costs(off, env) is None
    pairwise, batched = relabel_costs(OmegaConf.merge(off, {"dynamics": {"relabel_regions": True}}), env)
    matrix = pairwise(x, y)
    expected = np.array([[float(d2cd(x[i], y[j])) for j in range(3)] for i in range(3)])
    np.testing.assert_allclose(matrix, expected, rtol=1e-5)
    assert not np.allclose(matrix, matrix.T)  # not symmetric: from the state to the goal's grains
    np.testing.assert_allclose(batched(x, y).numpy(), np.diag(expected), rtol=1e-5)
    np.testing.assert_allclose(pairwise(x, x).diagonal(), 0.0, atol=1e-12)  # a state is its own goal at cost 0


def _wm(**kwargs):
    torch.manual_seed(0)
    return DeformNetWorldModel(embedding_dim=6, action_dim=2, belief_dim=8, hidden_dim=16, num_categoricals=4,
                               num_classes=4, **kwargs)


def test_reward_compare_head_reads_the_predicted_embedding_against_the_goal():
    wm = _wm(reward_compare=True)
    names = [n for n, _ in wm.named_parameters()]
    assert len(names) == len(set(names)) and not any(n.startswith("reward_predictor._compare") for n in names)
    belief, state = torch.randn(5, 8), torch.randn(5, 16)
    goal = wm.embedding_predictor(belief, state).detach()
    # moving the goal away from the predicted embedding changes the reward through the comparison path too
    head = wm.reward_predictor
    base = head(belief, state, goal)
    assert base.shape == (5, 1)
    loss = head(belief, state, goal + 1.0).sum()
    loss.backward()
    assert wm.embedding_predictor.net[0].weight.grad is not None  # the comparison reaches e^
    restored = _wm(reward_compare=True)
    restored.load_state_dict(wm.state_dict())
    torch.testing.assert_close(restored.reward_predictor(belief, state, goal), base)
    with pytest.raises(ValueError, match="must match"):
        DeformNetWorldModel(embedding_dim=6, action_dim=2, goal_embedding_dim=4, belief_dim=8, hidden_dim=16,
                            num_categoricals=4, num_classes=4, reward_compare=True)


def test_terminal_objective_sums_to_the_final_reward_minus_the_start_reward():
    wm = _wm(imagine_mode="mode")
    latent = TensorDict({"state": torch.zeros(3, 16), "belief": torch.zeros(3, 8), "goal_embedding": torch.randn(3, 6)},
                        [3])
    actions = torch.rand(3, 4, 2) * 2 - 1
    summed = DeformNetLatentEnv(wm, Bounded(-1.0, 1.0, shape=(2,)), objective="sum")
    terminal = DeformNetLatentEnv(wm, Bounded(-1.0, 1.0, shape=(2,)), objective="terminal")
    policy = lambda t: lambda td: td.set("action", actions[:, next(t)])  # noqa: E731
    r_sum = summed.rollout(4, policy(iter(range(4))), tensordict=latent.clone(), auto_reset=False)["next", "reward"]
    r_term = terminal.rollout(4, policy(iter(range(4))), tensordict=latent.clone(), auto_reset=False)["next", "reward"]
    start = wm.reward_predictor(latent["belief"], latent["state"], latent["goal_embedding"])
    assert torch.allclose(r_term.sum(1), r_sum[:, -1] - start, atol=1e-5)
    with pytest.raises(ValueError, match="objective"):
        DeformNetLatentEnv(wm, Bounded(-1.0, 1.0, shape=(2,)), objective="final")


def test_embedding_distance_objective_is_minus_the_predicted_embeddings_distance_to_the_goal():
    wm = _wm(imagine_mode="mode")
    goal = torch.randn(3, 6)
    latent = TensorDict({"state": torch.zeros(3, 16), "belief": torch.zeros(3, 8), "goal_embedding": goal}, [3])
    actions = torch.rand(3, 2, 2) * 2 - 1
    env = DeformNetLatentEnv(wm, Bounded(-1.0, 1.0, shape=(2,)), objective="embedding_distance")
    steps = iter(range(2))
    out = env.rollout(2, lambda td: td.set("action", actions[:, next(steps)]), tensordict=latent.clone(),
                      auto_reset=False)
    predicted = wm.embedding_predictor(out["next", "belief"], out["next", "state"])
    expected = -(predicted - goal[:, None]).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(out["next", "reward"], expected)
    stepped = env.step(latent.clone().set("action", actions[:, 0]))  # the generic path agrees
    torch.testing.assert_close(stepped["next", "reward"], expected[:, 0])
    other = DeformNetWorldModel(embedding_dim=6, action_dim=2, goal_embedding_dim=4, belief_dim=8, hidden_dim=16,
                                num_categoricals=4, num_classes=4)
    with pytest.raises(ValueError, match="embedding's size"):
        DeformNetLatentEnv(other, Bounded(-1.0, 1.0, shape=(2,)), objective="embedding_distance")


def test_action_encoding_widens_the_recurrent_input_and_keeps_the_interface():
    wm = _wm(action_frequencies=3)
    assert wm.prior.encode_action(torch.zeros(5, 2)).shape == (5, 2 * 7)
    data = TensorDict({"embedding": torch.randn(2, 3, 6), "action": torch.rand(2, 3, 2),
                       "goal_embedding": torch.randn(2, 3, 6),
                       "next": {"embedding": torch.randn(2, 3, 6), "reward": -torch.rand(2, 3, 1)}}, [2, 3])
    losses = DeformNetDynamicsLoss(wm, lambda_prior=1.0)(data)
    assert "loss_prior" in losses.keys() and float(losses["loss_prior"]) > 0
    sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
    assert wm.prior.action_state_projector[0].weight.grad is not None
    with pytest.raises(ValueError, match="imagine_mode"):
        _wm(imagine_mode="mean")


def test_decode_initial_reconstructs_e_t_from_each_initial_posterior_and_trains_it():
    torch.manual_seed(0)
    wm = _wm()
    data = TensorDict({"embedding": torch.randn(2, 4, 6), "action": torch.rand(2, 4, 2),
                       "goal_embedding": torch.randn(2, 4, 6),
                       "is_init": torch.tensor([[True, False, True, False], [False, False, False, False]])[..., None],
                       "next": {"embedding": torch.randn(2, 4, 6), "reward": -torch.rand(2, 4, 1)}}, [2, 4])
    torch.manual_seed(1)
    plain = DeformNetDynamicsLoss(wm)(data)
    assert "loss_initial" not in plain.keys()
    torch.manual_seed(1)  # the posterior samples its states: the same seed, the same latents
    losses = DeformNetDynamicsLoss(wm, decode_initial=True, lambda_embedding=2.0)(data)
    # by hand: slice starts (t = 0 of both rows) and the restart at t = 2 of row 0, summed over time
    with torch.no_grad():
        torch.manual_seed(1)
        out = wm.observe(data)
        error = (wm.embedding_predictor(out["belief"], out["state"]) - data["embedding"]).pow(2).sum(-1)
        expected = 2.0 * (error[0, 0] + error[0, 2] + error[1, 0]) / 2
    torch.testing.assert_close(losses["loss_initial"].detach(), expected)
    torch.testing.assert_close(losses["initial_embedding_mse"], (error[0, 0] + error[0, 2] + error[1, 0]) / 3)
    for key in ("loss_embedding", "loss_reward", "loss_kl"):  # the other terms are unchanged
        torch.testing.assert_close(losses[key], plain[key] * (2.0 if key == "loss_embedding" else 1.0))
    losses["loss_initial"].backward()  # reaches the initial-posterior network
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in wm.parameters())
    with pytest.raises(TypeError, match="decode_initial: expected a bool"):
        DeformNetDynamicsLoss(wm, decode_initial=1)


def test_diagnostics_measure_each_rung_against_its_baseline():
    rgb, depth, K, T = _views(B=2)
    encoder = PointNetEncoder(point_dims=(16, 32), head_dims=(16,))
    field = ConditionalNeRF(hidden_dim=16, feature_dim=16, color_hidden_dim=8, num_density_layers=1)
    renderer = NeRFRenderer(field, near=0.1, far=0.8, num_samples=8, bounds=BOX)
    nerf = nerf_diagnostics(encoder, renderer, torch.rand(2, 50, 6) * 0.05, rgb, depth, K, T, BOX)
    assert nerf["mask_iou_background"] == 0.0 and 0 <= nerf["mask_iou"] <= 1 and np.isfinite(nerf["object_psnr"])
    with pytest.raises(ValueError, match="no pixel"):
        nerf_diagnostics(encoder, renderer, torch.rand(2, 50, 6), rgb, torch.zeros_like(depth), K, T, BOX)
    # an "encoder" that reads the shape exactly ranks pairs perfectly
    offsets = torch.linspace(0, 0.05, 5)
    particles = torch.rand(1, 30, 3).expand(5, -1, -1) + offsets[:, None, None]
    clouds = torch.cat([particles, torch.zeros(5, 30, 3)], -1)
    exact = lambda pc: (pc[..., :3].mean(-2), pc[..., :3].mean(-2), pc[..., :1, 0])  # noqa: E731
    exact.eval = exact.train = lambda *a: None
    exact.training = False
    assert encoder_diagnostics(exact, clouds, particles)["embedding_cd_spearman"] > 0.9
    with pytest.raises(ValueError, match="at least 3"):
        encoder_diagnostics(exact, clouds[:2], particles[:2])
    # two encoders on the same states: the paired difference of their rho, with a bootstrap interval over states
    offsets = torch.linspace(0, 0.05, 12)
    particles = torch.rand(1, 30, 3).expand(12, -1, -1) + offsets[:, None, None]
    clouds = torch.cat([particles, torch.zeros(12, 30, 3)], -1)
    noise = torch.randn(12, 3, generator=torch.Generator().manual_seed(0))
    blind = lambda pc: (noise, noise, noise[:, :1])  # noqa: E731 - ignores the shape
    blind.eval = blind.train = lambda *a: None
    blind.training = False
    same = encoder_rank_difference(exact, exact, clouds, particles, samples=200)
    assert same["difference"] == same["low"] == same["high"] == 0.0 and same["states"] == 12
    better = encoder_rank_difference(blind, exact, clouds, particles, samples=500)
    assert better["rho_b"] > 0.9 > better["rho_a"]
    assert 0 < better["low"] <= better["difference"] <= better["high"]
    worse = encoder_rank_difference(exact, blind, clouds, particles, samples=500)
    assert worse["high"] < 0 and worse["difference"] == pytest.approx(-better["difference"])
    with pytest.raises(ValueError, match="at least 4"):
        encoder_rank_difference(exact, blind, clouds[:3], particles[:3])
    with pytest.raises(ValueError, match="at least 100 resamples"):
        encoder_rank_difference(exact, blind, clouds, particles, samples=10)
    # the planner's objective on observed states: distance to the goal's embedding against the true cost
    gen = torch.Generator().manual_seed(0)
    states, goals = torch.rand(20, 3, generator=gen), torch.rand(4, 3, generator=gen)
    cost = torch.cdist(states, goals).numpy() ** 2  # any increasing function of the distance ranks the same
    near = goal_distance_diagnostics(states, goals, cost)
    assert near["goal_spearman_within_goal"] == pytest.approx(1.0) and near["pairs"] == 80
    assert goal_distance_diagnostics(states, goals, -cost)["goal_spearman_within_goal"] == pytest.approx(-1.0)
    assert abs(goal_distance_diagnostics(torch.rand(20, 3, generator=gen), goals, cost)["goal_spearman"]) < 0.5
    with pytest.raises(ValueError, match=r"true_costs: expected shape \(20, 4\)"):
        goal_distance_diagnostics(states, goals, cost[:, :3])
    with pytest.raises(ValueError, match="expected embeddings"):
        goal_distance_diagnostics(states, torch.rand(4, 2), cost)
    wm = _wm()
    dyn = dynamics_diagnostics(wm, torch.randn(3, 4, 6), torch.rand(3, 3, 2))
    assert {"rssm_error_k1", "copy_error_k3", "rssm_over_copy"} <= set(dyn)
    with pytest.raises(ValueError, match="actions"):
        dynamics_diagnostics(wm, torch.randn(3, 4, 6), torch.rand(3, 2, 2))
    rew = reward_diagnostics(wm, torch.randn(3, 4, 6), torch.rand(3, 3, 2), torch.randn(2, 6), np.random.rand(3, 3, 2))
    assert -1 <= rew["reward_spearman"] <= 1 and rew["pairs"] == 18
    # the one-step error's length: sqrt(E * mean squared error per entry) = the RMS norm of the error vectors
    embeddings, actions = torch.randn(5, 3, 6), torch.rand(5, 2, 2)
    torch.manual_seed(3)  # the same prior draws in both rollouts
    dyn = dynamics_diagnostics(wm, embeddings, actions)
    wm.eval()
    torch.manual_seed(3)
    with torch.no_grad():
        error = wm.open_loop(embeddings[:, 0], actions)[:, 0] - embeddings[:, 1]
    assert one_step_error_norm(dyn, 6) == pytest.approx(float(error.pow(2).sum(-1).mean().sqrt()), rel=1e-5)
    with pytest.raises(ValueError, match="no 'rssm_error_k1'"):
        one_step_error_norm({"rssm_error_k2": 1.0}, 6)
    with pytest.raises(ValueError, match="rssm_error_k1 is nan"):
        one_step_error_norm({"rssm_error_k1": float("nan")}, 6)
    with pytest.raises(ValueError, match="embedding_dim: expected a positive int, got 0"):
        one_step_error_norm(dyn, 0)
    with pytest.raises(ValueError, match="true_costs"):
        reward_diagnostics(wm, torch.randn(3, 4, 6), torch.rand(3, 3, 2), torch.randn(2, 6), np.zeros((3, 3, 3)))


class _KnownDynamics(LatentDynamicsEnsemble):
    """A latent model whose dynamics is ``e' = e + sign * a`` (exact for sign 1) and whose reward is ``-|e - e_g|``."""

    def __init__(self, sign: float):
        super().__init__(3, 3, members=1, hidden_dim=4, depth=1, reward_hidden_dim=4)
        self.sign = sign

    def forward(self, embedding, action):
        return embedding + self.sign * action

    def reward(self, embedding, goal_embedding):
        return -(embedding - goal_embedding).norm(dim=-1, keepdim=True)


def test_imagined_diagnostics_separate_a_wrong_dynamics_model_from_a_wrong_head():
    gen = torch.Generator().manual_seed(0)
    B, T = 6, 4
    actions = 0.3 * torch.randn(B, T, 3, generator=gen)
    states = torch.cat([torch.zeros(B, 1, 3), actions.cumsum(1)], 1) + 0.1 * torch.rand(B, 1, 3, generator=gen)
    goals = torch.rand(3, 3, generator=gen)
    cost = torch.cdist(states.reshape(-1, 3), goals).reshape(B, T + 1, 3).numpy()  # the true cost: the distance
    exact = imagined_diagnostics(_KnownDynamics(1.0), states, actions, goals, cost, horizon=2)
    for key in ("distance_gain_spearman", "reward_gain_spearman", "distance_gain_spearman_observed",
                "reward_gain_spearman_k2", "distance_gain_spearman_k1_observed"):
        assert exact[key] == pytest.approx(1.0), key
    assert exact["pairs"] == (B * T + B * (T - 1)) * 3
    # a model that moves the wrong way: the same heads on observed states still rank, the imagined gains invert
    wrong = imagined_diagnostics(_KnownDynamics(-1.0), states, actions, goals, cost, horizon=2)
    assert wrong["distance_gain_spearman_observed"] == pytest.approx(1.0)
    assert wrong["distance_gain_spearman"] < -0.3 and wrong["reward_gain_spearman"] < -0.3
    # bootstrap intervals over trajectories: exact heads stay exact; on noisy gains the interval holds the figure
    exact = imagined_diagnostics(_KnownDynamics(1.0), states, actions, goals, cost, horizon=2, samples=200)
    assert exact["distance_gain_spearman_low"] == pytest.approx(1.0) == exact["reward_gain_spearman_high"]
    assert exact["distance_minus_reward_gain_spearman_low"] == pytest.approx(0.0, abs=1e-9)
    noisy = cost + np.random.default_rng(0).normal(0, 0.1, cost.shape)
    mixed = imagined_diagnostics(_KnownDynamics(1.0), states, actions, goals, noisy, horizon=2, samples=500)
    assert mixed["distance_gain_spearman_low"] < mixed["distance_gain_spearman"] < mixed["distance_gain_spearman_high"]
    assert mixed["distance_gain_spearman"] < 0.95
    with pytest.raises(ValueError, match="at least 4"):
        imagined_diagnostics(_KnownDynamics(1.0), states[:3], actions[:3], goals, cost[:3], horizon=2, samples=200)
    with pytest.raises(ValueError, match="samples: expected 0"):
        imagined_diagnostics(_KnownDynamics(1.0), states, actions, goals, cost, horizon=2, samples=10)
    # the horizon stops at the trajectory's length; an RSSM gives the same keys
    assert "distance_gain_spearman_k4" in imagined_diagnostics(_KnownDynamics(1.0), states, actions, goals, cost, 9)
    rssm = imagined_diagnostics(_wm(), torch.randn(3, 4, 6), torch.rand(3, 3, 2), torch.randn(2, 6),
                                np.random.rand(3, 4, 2), horizon=2)
    assert set(rssm) | {k for k in exact if k.endswith(("_low", "_high"))} == set(exact)
    assert all(-1 <= v <= 1 for k, v in rssm.items() if k != "pairs")
    with pytest.raises(ValueError, match=r"true_costs: expected shape \(6, 5, 3\) \(the start state included\)"):
        imagined_diagnostics(_KnownDynamics(1.0), states, actions, goals, cost[:, 1:], horizon=2)
    with pytest.raises(ValueError, match="horizon: expected a positive int, got 0"):
        imagined_diagnostics(_KnownDynamics(1.0), states, actions, goals, cost, horizon=0)
    with pytest.raises(ValueError, match="expected embeddings"):
        imagined_diagnostics(_KnownDynamics(1.0), states, actions[:, :2], goals, cost, horizon=2)


def test_sim_oracle_on_synthetic_poke_finds_the_one_poke_goal():
    import deformnet_envs  # noqa: F401
    from deformnet_envs.synthetic_poke import SyntheticPokeEnv
    from deformnet_rl.planners.oracle import SimOraclePolicy

    env = SyntheticPokeEnv(num_views=1, resolution=8)
    env.reset(seed=0, options={"goal": "front"})
    policy = SimOraclePolicy(env.oracle_dynamics(), Bounded(-1.0, 1.0, shape=(2,)), planning_horizon=1,
                             optim_steps=8, num_candidates=128, top_k=12, seed=0)
    td = TensorDict(particles=torch.from_numpy(env._particles), goal_particles=torch.from_numpy(env._goal["particles"]))
    action = policy(td)["action"]
    _, reward, *_ = env.step(action.numpy())
    assert -reward < 0.3 * env.goal_cost(env._initial, "front")


def test_sim_oracle_checks_a_one_step_models_horizon():
    from deformnet_rl.planners.oracle import SimOraclePolicy

    class OneStep(torch.nn.Module):  # like DeformableEnv.one_step_model(): it can only look one step ahead
        max_horizon = 1

        def forward(self, obs, action):
            return obs, -(action - 0.5).abs().sum(-1, keepdim=True)

    spec = Bounded(-1.0, 1.0, shape=(2,))
    with pytest.raises(ValueError, match="OneStep plans at most 1 step"):
        SimOraclePolicy(OneStep(), spec, planning_horizon=3, optim_steps=2, num_candidates=8, top_k=2)
    policy = SimOraclePolicy(OneStep(), spec, planning_horizon=1, optim_steps=4, num_candidates=64, top_k=8, seed=0)
    action = policy(TensorDict(particles=torch.zeros(1, 3), goal_particles=torch.zeros(1, 3)))["action"]
    assert torch.allclose(action, torch.full((2,), 0.5), atol=0.15)


def test_diagnostics_reject_an_empty_heldout_set_and_an_unknown_goal_split():
    from deformnet_envs.synthetic_poke import SyntheticPokeEnv
    from deformnet_recipes.deformnet.rungs import measure_rungs

    with pytest.raises(ValueError, match="held-out set is empty"):
        measure_rungs(None, None, None, None, TensorDict({}, [0, 3]), {}, {})
    env = SyntheticPokeEnv(num_views=1, resolution=8)
    with pytest.raises(ValueError, match="split"):
        env.split_goal_names("validation")
    with pytest.raises(ValueError, match="goal"):
        env.goal_cost(env._initial, "nowhere")
    with pytest.raises(ValueError, match="empty"):
        GoalRelabeler().set_pool(torch.zeros(0, 3), torch.zeros(4, 0))


def test_refresh_embeddings_writes_the_encoders_embeddings_and_keeps_everything_else(tmp_path):
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

    from deformnet_recipes.deformnet.deformnet_utils import refresh_embeddings

    torch.manual_seed(0)
    enc = PointNetEncoder(point_dims=(16, 32), head_dims=(16,), embedding_latents="deformation")
    n, e = 10, enc.embedding_dim
    data = TensorDict({"point_cloud": torch.rand(n, 50, 6), "goal_point_cloud": torch.rand(n, 50, 6),
                       "embedding": torch.zeros(n, e), "goal_embedding": torch.zeros(n, e),
                       "action": torch.rand(n, 2),
                       "next": TensorDict({"point_cloud": torch.rand(n, 50, 6), "embedding": torch.zeros(n, e)}, [n])},
                      [n])
    buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(20, scratch_dir=tmp_path), batch_size=4)
    buffer.extend(data.clone())
    refresh_embeddings(buffer, enc)
    stored = buffer.storage[torch.arange(n)]
    with torch.no_grad():
        assert torch.allclose(stored["embedding"], enc(data["point_cloud"])[0], atol=1e-6)
        assert torch.allclose(stored["goal_embedding"], enc(data["goal_point_cloud"])[0], atol=1e-6)
        assert torch.allclose(stored["next", "embedding"], enc(data["next", "point_cloud"])[0], atol=1e-6)
    # fitted standardisation: the stored embeddings have zero mean and unit RMS
    assert abs(float(stored["embedding"].mean())) < 1e-5
    assert abs(float(stored["embedding"].pow(2).mean().sqrt()) - 1.0) < 1e-4
    for key in ("point_cloud", "goal_point_cloud", "action", ("next", "point_cloud")):
        assert torch.equal(stored[key], data[key])
    assert len(buffer) == n


def test_pairwise_chamfer_equals_chamfer_distance_for_every_pair_and_rejects_bad_shapes():
    gen = torch.Generator().manual_seed(0)
    a, b = torch.rand(5, 40, 3, generator=gen), torch.rand(3, 25, 3, generator=gen)
    matrix = pairwise_chamfer(a, b)
    assert matrix.shape == (5, 3)
    for i in range(5):
        for j in range(3):
            assert matrix[i, j] == pytest.approx(float(chamfer_distance(a[i].double(), b[j].double())), abs=1e-12)
    assert pairwise_chamfer(a, a).diagonal() == pytest.approx(0.0, abs=1e-15)
    with pytest.raises(ValueError, match="pairwise_chamfer: expected two"):
        pairwise_chamfer(a[0], b)

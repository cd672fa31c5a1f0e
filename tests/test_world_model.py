"""DeformNetWorldModel, DeformNetDynamicsLoss (eq. (4)) and DeformNetLatentEnv under TorchRL's planners."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.modules import CEMPlanner, MPPIPlanner
from torchrl.modules.planners.cem import _PrecomputedActionsSequentialSetter

from deformnet_rl.objectives import DeformNetDynamicsLoss
from deformnet_rl.planners.advantage import RewardToGo
from deformnet_rl.world_model import DeformNetLatentEnv, DeformNetWorldModel

E, A = 6, 2


def _model(**kw):
    cfg = dict(belief_dim=8, hidden_dim=16, num_categoricals=4, num_classes=4)
    cfg.update(kw)
    return DeformNetWorldModel(E, A, **cfg)


def _sequence(batch, time, emb=E, act=A):
    return TensorDict({
        "embedding": torch.randn(*batch, time, emb), "action": torch.rand(*batch, time, act) * 2 - 1,
        "goal_embedding": torch.randn(*batch, time, emb),
        "next": {"embedding": torch.randn(*batch, time, emb), "reward": -torch.rand(*batch, time, 1)},
    }, [*batch, time])


def _latent(model, *batch):
    return TensorDict({"state": torch.zeros(*batch, model.state_dim), "belief": torch.zeros(*batch, model.belief_dim),
                       "goal_embedding": torch.randn(*batch, model.goal_embedding_dim)}, list(batch))


@pytest.fixture(autouse=True)
def _one_thread():
    # These models are tiny: on a shared 2-core machine a second thread only adds synchronisation.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


ASYM = Bounded(torch.tensor([-0.2, 1.0]), torch.tensor([0.3, 4.0]), shape=(A,))


# --------------------------------------------------------------------------- world model
def test_observe_handles_two_leading_batch_dims_and_leaves_its_input_alone():
    data = _sequence((2, 3), 5)
    keys = set(data.keys(True, True))
    out = _model().observe(data)
    assert set(data.keys(True, True)) == keys
    assert out["next", "prior_logits"].shape == (2, 3, 5, 4, 4)
    assert out["next", "posterior_logits"].shape == (2, 3, 5, 4, 4)
    assert out["state"].shape == (2, 3, 5, 16) and out["next", "belief"].shape == (2, 3, 5, 8)
    # the latent of row t+1 is the next-latent of row t
    torch.testing.assert_close(out["state"][..., 1:, :], out["next", "state"][..., :-1, :])


def test_observe_restarts_the_belief_at_is_init():
    model = _model()
    data = _sequence((4,), 6)
    is_init = torch.zeros(4, 6, 1, dtype=torch.bool)
    is_init[1, 3] = True
    data["is_init"] = is_init
    out = model.observe(data)
    zeros = torch.zeros
    _, _, init_belief = model.prior(zeros(1, 16), zeros(1, 8), zeros(1, A))
    torch.testing.assert_close(out["belief"][1, 3], init_belief[0])
    torch.testing.assert_close(out["belief"][:, 0], init_belief.expand(4, 8))
    assert not torch.allclose(out["belief"][0, 3], init_belief[0])


@pytest.mark.parametrize("key", ["embedding", ("next", "embedding")])
def test_observe_rejects_nan_embeddings_naming_the_key(key):
    data = _sequence((2,), 3)
    data[key][0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        _model().observe(data)


def test_observe_rejects_wrong_action_size():
    data = _sequence((2,), 3, act=3)
    with pytest.raises(ValueError, match=r"action: expected shape \(2, 3, 2\)"):
        _model().observe(data)


def test_imagine_rejects_actions_without_a_horizon_dim():
    model = _model()
    with pytest.raises(ValueError, match="actions: expected shape"):
        model.imagine(_latent(model, 3), torch.zeros(3, A))


# --------------------------------------------------------------------------- loss
def test_dynamics_loss_reports_terms_and_diagnostics_and_backpropagates():
    model = _model()
    losses = DeformNetDynamicsLoss(model)(_sequence((3,), 5))
    for key in ("loss_embedding", "loss_reward", "loss_kl", "kl", "reward_mae", "embedding_mse"):
        assert losses[key].shape == () and torch.isfinite(losses[key])
    assert not losses["kl"].requires_grad and not losses["reward_mae"].requires_grad
    (losses["loss_embedding"] + losses["loss_reward"] + losses["loss_kl"]).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


def test_free_nats_floor_makes_kl_loss_exactly_time_times_free_nats():
    losses = DeformNetDynamicsLoss(_model(), free_nats=50.0)(_sequence((3,), 7))
    # each step's KL (at most ln(4) per categorical x 4) is below 50 nats: the floor binds at every step.
    assert losses["loss_kl"].item() == pytest.approx(7 * 50.0)
    assert not losses["loss_kl"].requires_grad or losses["loss_kl"].grad_fn is not None


def test_kl_alpha_one_trains_only_the_prior():
    model = _model()
    with torch.no_grad():
        # cut z_{t-1} -> h_t, the one path by which the posterior reaches the prior's inputs
        model.prior.action_state_projector[0].weight[:, : model.state_dim] = 0.0
    losses = DeformNetDynamicsLoss(model, kl_alpha=1.0, free_nats=0.0)(_sequence((3,), 4))
    losses["loss_kl"].backward()
    post_grad = sum(p.grad.abs().sum() for p in model.posterior.parameters() if p.grad is not None)
    prior_head_grad = sum(p.grad.abs().sum() for p in model.prior.rnn_to_prior_projector.parameters())
    assert float(post_grad) == 0.0
    assert float(prior_head_grad) > 0.0


def test_reward_loss_is_half_squared_error_of_the_reward_head():
    model = _model()
    data = _sequence((2,), 3)
    with torch.no_grad():
        model.reward_predictor.net[-1].weight.zero_()
        model.reward_predictor.net[-1].bias.fill_(0.25)
    data["next", "reward"] = torch.full((2, 3, 1), -0.75)
    losses = DeformNetDynamicsLoss(model)(data)
    # (0.25 - (-0.75))^2 / 2 = 0.5 per step, summed over 3 steps
    assert losses["loss_reward"].item() == pytest.approx(1.5)
    assert losses["reward_mae"].item() == pytest.approx(1.0)


def test_dynamics_loss_names_missing_goal_embedding():
    data = _sequence((2,), 3).exclude("goal_embedding")
    with pytest.raises(ValueError, match="goal_embedding"):
        DeformNetDynamicsLoss(_model())(data)


def test_dynamics_loss_set_keys_reads_renamed_entries():
    data = _sequence((2,), 3)
    data.rename_key_("embedding", "pc_embedding")
    data.rename_key_(("next", "embedding"), ("next", "pc_embedding"))
    loss_fn = DeformNetDynamicsLoss(_model())
    with pytest.raises(ValueError, match="embedding"):
        loss_fn(data)
    loss_fn.set_keys(embedding="pc_embedding")
    assert torch.isfinite(loss_fn(data)["loss_embedding"])


def test_dynamics_loss_trains_on_slice_sampler_batches():
    time, num_slices = 4, 3
    everything = _nonlinear_system(torch.Generator().manual_seed(5))(5, 10)  # 5 episodes of 10 transitions
    everything["episode"] = torch.arange(5).unsqueeze(-1).expand(5, 10)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100), sampler=SliceSampler(slice_len=time, traj_key="episode"),
        batch_size=time * num_slices,
    )
    buffer.extend(everything.reshape(-1))
    sample = buffer.sample()
    assert sample.shape == (time * num_slices,)
    slices = sample.reshape(num_slices, time)
    # consecutive rows of a slice are consecutive transitions of one episode
    torch.testing.assert_close(slices["next", "embedding"][:, :-1], slices["embedding"][:, 1:])
    assert (slices["episode"] == slices["episode"][:, :1]).all()
    with pytest.raises(ValueError, match="slice_len"):
        DeformNetDynamicsLoss(_model())(sample)
    model = _model()
    loss_fn = DeformNetDynamicsLoss(model, slice_len=time)
    torch.manual_seed(3)
    flat = loss_fn(sample)
    torch.manual_seed(3)
    torch.testing.assert_close(flat["loss_embedding"], DeformNetDynamicsLoss(model)(slices)["loss_embedding"])

    def total(losses):
        return losses["loss_embedding"] + losses["loss_reward"] + losses["loss_kl"]

    with torch.no_grad():
        before = total(DeformNetDynamicsLoss(model)(everything)).item()
    optim = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(30):
        optim.zero_grad()
        total(loss_fn(buffer.sample())).backward()
        optim.step()
    with torch.no_grad():
        after = total(DeformNetDynamicsLoss(model)(everything)).item()
    assert after < 0.75 * before, (before, after)  # measured 0.64


# --------------------------------------------------------------------------- learning a known system
def _nonlinear_system(generator):
    """x in [-1, 1]^2, x' = tanh(1.3 (x + 0.35 a)); e = tanh(W x + b) in R^6; r = -||x' - x_goal||."""
    weight = torch.randn(E, 2, generator=generator) * 1.5
    bias = torch.randn(E, generator=generator) * 0.3

    def embed(x):
        return torch.tanh(x @ weight.T + bias)

    def rollout(n, t):
        x = torch.rand(n, 2, generator=generator) * 2 - 1
        goal = torch.rand(n, 2, generator=generator) * 2 - 1
        actions = torch.rand(n, t, A, generator=generator) * 2 - 1
        xs = [x]
        for step in range(t):
            xs.append(torch.tanh(1.3 * (xs[-1] + 0.35 * actions[:, step])))
        xs = torch.stack(xs, 1)
        e = embed(xs)
        return TensorDict({
            "embedding": e[:, :-1], "action": actions, "goal_embedding": embed(goal)[:, None].expand(n, t, E),
            "next": {"embedding": e[:, 1:], "reward": -(xs[:, 1:] - goal[:, None]).norm(dim=-1, keepdim=True)},
        }, [n, t])

    return rollout


def _open_loop_errors(model, test, context, horizon):
    with torch.no_grad():
        last = model.observe(test[:, :context])[:, -1]
        start = TensorDict({"state": last["next", "state"], "belief": last["next", "belief"],
                            "goal_embedding": test[:, 0]["goal_embedding"]}, test.shape[:1])
        imagined = model.imagine(start, test["action"][:, context:context + horizon])
        target = test["next", "embedding"][:, context:context + horizon]
        model_error = (imagined["next", "embedding_prediction"] - target).pow(2).sum(-1).mean()
        copy_last = (test["next", "embedding"][:, context - 1:context] - target).pow(2).sum(-1).mean()
    return model_error.item(), copy_last.item()


def _train_on_known_system(steps, batch=16):
    """Train on 512 random-action sequences; open-loop error over 10 steps after 4 observed ones."""
    system = _nonlinear_system(torch.Generator().manual_seed(123))
    train, test = system(512, 12), system(128, 16)
    model = DeformNetWorldModel(E, A, belief_dim=32, hidden_dim=64, num_categoricals=4, num_classes=8)
    loss_fn = DeformNetDynamicsLoss(model)
    optim = torch.optim.Adam(model.parameters(), lr=1e-2)
    before = _open_loop_errors(model, test, context=4, horizon=10)
    for _ in range(steps):
        losses = loss_fn(train[torch.randint(0, 512, (batch,))])
        optim.zero_grad()
        (losses["loss_embedding"] + losses["loss_reward"] + losses["loss_kl"]).backward()
        optim.step()
    return before, _open_loop_errors(model, test, context=4, horizon=10)


def test_training_beats_copy_last_embedding_on_a_known_nonlinear_system_short():
    # measured here: 250 steps -> 2.3x below copy-last (14 s); asserted with margin
    (untrained, _), (trained, copy_last) = _train_on_known_system(steps=250)
    assert trained < untrained / 3
    assert trained < copy_last / 1.5, (trained, copy_last)


@pytest.mark.slow
def test_training_beats_copy_last_embedding_on_a_known_nonlinear_system():
    # measured here: 600 steps -> 3.6x below copy-last (22 s)
    _, (trained, copy_last) = _train_on_known_system(steps=600)
    assert trained < copy_last / 2.5, (trained, copy_last)


# --------------------------------------------------------------------------- latent env
def test_latent_env_specs_follow_the_model_and_the_real_action_spec():
    model = _model()
    env = DeformNetLatentEnv(model, ASYM)
    assert env.batch_size == () and not env.batch_locked
    assert env.observation_spec["state"].shape == (16,) and env.observation_spec["belief"].shape == (8,)
    assert set(env.state_spec.keys()) == {"state", "belief", "goal_embedding"}
    torch.testing.assert_close(env.action_spec.space.low, ASYM.space.low)
    with pytest.raises(ValueError, match=r"action_spec: expected shape \(2,\)"):
        DeformNetLatentEnv(model, Bounded(-1.0, 1.0, shape=(3,)))


def test_latent_env_reset_needs_a_latent():
    env = DeformNetLatentEnv(_model(), ASYM)
    with pytest.raises(ValueError, match="latent to plan from"):
        env.reset()
    td = env.reset(_latent(_model(), 5))
    assert td["state"].shape == (5, 16) and not td["done"].any()


@pytest.mark.parametrize("fast", [True, False])
def test_latent_env_names_missing_goal_embedding(fast):
    model = _model()
    env = DeformNetLatentEnv(model, ASYM, fast_rollout=fast)
    latent = _latent(model, 3).exclude("goal_embedding")
    with pytest.raises(ValueError, match="goal_embedding"):
        env.rollout(2, lambda td: td.set("action", torch.zeros(3, A)), tensordict=latent, auto_reset=False)


@pytest.mark.parametrize("fast", [True, False])
def test_latent_env_rejects_wrong_action_shape(fast):
    model = _model()
    env = DeformNetLatentEnv(model, ASYM, fast_rollout=fast)
    with pytest.raises(ValueError, match=r"action: expected shape \(3, 2\)"):
        env.rollout(2, lambda td: td.set("action", torch.zeros(3, 5)), tensordict=_latent(model, 3),
                    auto_reset=True)


def test_latent_env_rejects_nan_latent():
    model = _model()
    latent = _latent(model, 3)
    latent["belief"][1, 0] = float("nan")
    with pytest.raises(ValueError, match="belief.*non-finite"):
        DeformNetLatentEnv(model, ASYM).rollout(2, lambda td: td.set("action", torch.zeros(3, A)),
                                               tensordict=latent, auto_reset=False)


def test_fast_rollout_matches_torchrl_generic_rollout():
    model = _model()
    latent = _latent(model, 4, 3)
    actions = torch.rand(4, 3, 5, A)
    results = []
    for fast in (True, False):
        torch.manual_seed(7)
        env = DeformNetLatentEnv(model, ASYM, fast_rollout=fast)
        results.append(env.rollout(5, _PrecomputedActionsSequentialSetter(actions), tensordict=latent.clone(),
                                   auto_reset=False, break_when_any_done=False))
    fast, generic = results
    assert fast.shape == generic.shape == (4, 3, 5) and fast.names[-1] == generic.names[-1] == "time"
    assert set(generic.keys(True, True)) <= set(fast.keys(True, True))
    for key in generic.keys(True, True):
        if key not in ("done", "terminated"):  # generic rollout leaves them out of the first row
            torch.testing.assert_close(fast[key], generic[key], msg=str(key))


def test_latent_env_rollout_is_differentiable_with_respect_to_actions():
    model = _model()
    env = DeformNetLatentEnv(model, ASYM)
    actions = torch.rand(6, 4, A, requires_grad=True)
    traj = env.rollout(4, _PrecomputedActionsSequentialSetter(actions), tensordict=_latent(model, 6),
                       auto_reset=False)
    traj["next", "reward"].sum().backward()
    assert torch.isfinite(actions.grad).all()
    assert actions.grad[:, 0].abs().sum() > 0  # the first action moves every later reward


def test_latent_env_reward_depends_on_goal_embedding():
    model = _model()
    env = DeformNetLatentEnv(model, ASYM)
    latent = _latent(model, 2)
    actions = torch.zeros(2, 3, A)
    torch.manual_seed(0)
    a = env.rollout(3, _PrecomputedActionsSequentialSetter(actions), tensordict=latent, auto_reset=False)
    latent["goal_embedding"] = latent["goal_embedding"] + 3.0
    torch.manual_seed(0)
    b = env.rollout(3, _PrecomputedActionsSequentialSetter(actions), tensordict=latent, auto_reset=False)
    torch.testing.assert_close(a["next", "state"], b["next", "state"])
    assert not torch.allclose(a["next", "reward"], b["next", "reward"])


def _in_bounds(action, spec=ASYM):
    return bool(((action >= spec.space.low) & (action <= spec.space.high)).all())


@pytest.mark.parametrize("batch", [(), (3,)])
def test_cem_planner_plans_in_bounds_on_latent_env(batch):
    model = _model()
    planner = CEMPlanner(DeformNetLatentEnv(model, ASYM), planning_horizon=4, optim_steps=3, num_candidates=16,
                         top_k=4)
    action = planner(_latent(model, *batch))["action"]
    assert action.shape == (*batch, A) and torch.isfinite(action).all() and _in_bounds(action)


@pytest.mark.parametrize("batch", [(), (3,)])
def test_mppi_planner_plans_in_bounds_on_latent_env(batch):
    model = _model()
    planner = MPPIPlanner(DeformNetLatentEnv(model, ASYM), RewardToGo(), temperature=1.0, planning_horizon=4,
                          optim_steps=3, num_candidates=16, top_k=4)
    action = planner(_latent(model, *batch))["action"]
    assert action.shape == (*batch, A) and torch.isfinite(action).all() and _in_bounds(action)


def test_mppi_with_reward_to_go_stays_finite_at_high_temperature():
    model = _model()
    with torch.no_grad():
        model.reward_predictor.net[-1].bias.fill_(-50.0)
    planner = MPPIPlanner(DeformNetLatentEnv(model, ASYM), RewardToGo(), temperature=1e3, planning_horizon=4,
                          optim_steps=2, num_candidates=16, top_k=4)
    action = planner(_latent(model, 2))["action"]
    assert torch.isfinite(action).all() and _in_bounds(action)


def test_icem_planner_plans_in_bounds_on_latent_env():
    icem = pytest.importorskip("deformnet_rl.planners.icem", reason="ICEMPlanner not available")
    if not hasattr(icem, "ICEMPlanner"):
        pytest.skip("deformnet_rl.planners.icem has no ICEMPlanner")
    model = _model()
    planner = icem.ICEMPlanner(DeformNetLatentEnv(model, ASYM), planning_horizon=4, optim_steps=3,
                               num_candidates=16, top_k=4)
    action = planner(_latent(model, 3))["action"]
    assert action.shape == (3, A) and torch.isfinite(action).all() and _in_bounds(action)


def test_reward_to_go_discounts_from_each_step_and_centres_on_the_best_candidate():
    reward = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 1.0]]).unsqueeze(-1)  # (candidates=2, time=3, 1)
    td = TensorDict({"next": {"reward": reward}}, [2, 3])
    plain = RewardToGo(gamma=0.5, subtract_max=False)(td.clone())["advantage"].squeeze(-1)
    torch.testing.assert_close(plain, torch.tensor([[2.75, 3.5, 3.0], [0.25, 0.5, 1.0]]))
    centred = RewardToGo(gamma=0.5)(td.clone())["advantage"].squeeze(-1)
    torch.testing.assert_close(centred, plain - plain.amax(0, keepdim=True))


def test_latent_env_step_rejects_nan_action_naming_the_count():
    model = _model()
    env = DeformNetLatentEnv(model, ASYM)
    td = _latent(model, 3)
    action = torch.zeros(3, A)
    action[0, 1] = action[2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"action: 2 non-finite value"):
        env.step(td.set("action", action))


@pytest.mark.parametrize("fast", [True, False])
def test_latent_env_rollout_rejects_nan_action(fast):
    model = _model()
    env = DeformNetLatentEnv(model, ASYM, fast_rollout=fast)
    action = torch.zeros(3, A)
    action[1, 0] = float("inf")
    with pytest.raises(ValueError, match=r"action: 1 non-finite value"):
        env.rollout(2, lambda td: td.set("action", action.clone()), tensordict=_latent(model, 3),
                    auto_reset=False)

"""DeformNetEnsembleLatentEnv and DeformNetEnsembleMPCPolicy: planning on several world models at once."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from test_mpc_policy import PointCloudPushEnv, _one_thread  # noqa: F401  (_one_thread: autouse, one torch thread)
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.modules import CEMPlanner, MPPIPlanner

from deformnet_rl.ensemble import DeformNetEnsembleLatentEnv, DeformNetEnsembleMPCPolicy
from deformnet_rl.planners import DeformNetMPCPolicy, ICEMPlanner, RewardToGo
from deformnet_rl.world_model import DeformNetLatentEnv, DeformNetWorldModel

E, A = 6, 2
SPEC = Bounded(-1.0, 1.0, shape=(A,))


def _models(k, **kw):
    torch.manual_seed(0)
    return [DeformNetWorldModel(E, A, belief_dim=8, hidden_dim=16, num_categoricals=4, num_classes=4, **kw)
            for _ in range(k)]


def _latent(models, *batch):
    torch.manual_seed(1)
    m = models[0]
    k = len(models)
    return TensorDict({"state": torch.rand(*batch, k * m.state_dim), "belief": torch.randn(*batch, k * m.belief_dim),
                       "goal_embedding": torch.randn(*batch, E)}, list(batch))


class _Actions:
    def __init__(self, actions):
        self.actions, self.t = actions, 0

    def __call__(self, td):
        td.set("action", self.actions[..., self.t, :])
        self.t += 1
        return td


@pytest.mark.parametrize("objective", ["embedding_distance", "sum", "terminal"])
def test_one_model_ensemble_rewards_equal_the_models_own_latent_env(objective):
    models = _models(1)
    latent = _latent(models, 5)
    actions = torch.rand(5, 3, A) * 2 - 1
    torch.manual_seed(2)
    own = DeformNetLatentEnv(models[0], SPEC, objective=objective).rollout(
        3, _Actions(actions), tensordict=latent.clone(), auto_reset=False)
    torch.manual_seed(2)
    ens = DeformNetEnsembleLatentEnv(models, SPEC, objective=objective).rollout(
        3, _Actions(actions), tensordict=latent.clone(), auto_reset=False)
    torch.testing.assert_close(ens["next", "reward"], own["next", "reward"])
    torch.testing.assert_close(ens["next", "state"], own["next", "state"])


@pytest.mark.parametrize("reduce", ["min", "mean"])
def test_summed_rewards_are_the_reduced_return_of_the_models_and_the_generic_step_agrees(reduce):
    """Deterministic models (imagine_mode="mode"): the ensemble's summed rewards equal the min (mean) over
    models of each model's own summed rewards, not the sum of each step's min; TorchRL's generic rollout
    (through _step, member_return carried in the state) gives the same rewards as the tensor loop."""
    models = _models(3, imagine_mode="mode")
    latent = _latent(models, 4)
    actions = torch.rand(4, 3, A) * 2 - 1
    env = DeformNetEnsembleLatentEnv(models, SPEC, reduce=reduce)
    fast = env.rollout(3, _Actions(actions), tensordict=latent.clone(), auto_reset=False)
    generic = env.rollout(3, _Actions(actions), tensordict=env.reset(latent.clone()), auto_reset=False,
                          callback=lambda *args: None)
    torch.testing.assert_close(generic["next", "reward"], fast["next", "reward"])
    own = []
    for k, model in enumerate(models):
        part = latent.clone()
        part["state"] = latent["state"][..., k * model.state_dim:(k + 1) * model.state_dim]
        part["belief"] = latent["belief"][..., k * model.belief_dim:(k + 1) * model.belief_dim]
        rollout = DeformNetLatentEnv(model, SPEC, objective="embedding_distance").rollout(
            3, _Actions(actions), tensordict=part, auto_reset=False)
        own.append(rollout["next", "reward"].sum(-2))
    own = torch.stack(own)
    expected = own.min(0).values if reduce == "min" else own.mean(0)
    torch.testing.assert_close(fast["next", "reward"].sum(-2), expected)
    torch.testing.assert_close(fast["next", "member_return"][:, -1], own.squeeze(-1).T)
    if reduce == "min":
        # a plan starting with one model far behind (member_return) is scored by that model's own rewards, even
        # where it is not the worst at any step: the return is telescoped, not each step's worst summed
        behind = int(own.squeeze(-1).mean(-1).argmax())
        assert not torch.allclose(own[behind], expected)
        start = latent.clone().set("member_return", torch.zeros(4, 3).index_fill_(1, torch.tensor([behind]), -100.0))
        offset = env.rollout(3, _Actions(actions), tensordict=start, auto_reset=False)
        torch.testing.assert_close(offset["next", "reward"].sum(-2), own[behind], atol=1e-4, rtol=0)


def test_the_rollout_is_differentiable_in_the_actions():
    models = _models(2)
    actions = (torch.rand(4, 2, A) * 2 - 1).requires_grad_()
    rollout = DeformNetEnsembleLatentEnv(models, SPEC).rollout(2, _Actions(actions), tensordict=_latent(models, 4),
                                                               auto_reset=False)
    rollout["next", "reward"].sum().backward()
    assert actions.grad is not None and actions.grad.abs().sum() > 0


@pytest.mark.parametrize("name", ["cem", "mppi", "icem"])
def test_torchrl_planners_and_icem_plan_on_it_within_the_action_bounds(name):
    env = DeformNetEnsembleLatentEnv(_models(2), SPEC)
    if name == "cem":
        planner = CEMPlanner(env, planning_horizon=2, optim_steps=2, num_candidates=8, top_k=3)
    elif name == "mppi":
        planner = MPPIPlanner(env, RewardToGo(), temperature=1.0, planning_horizon=2, optim_steps=2,
                              num_candidates=8, top_k=3)
    else:
        planner = ICEMPlanner(env, planning_horizon=2, optim_steps=2, num_candidates=8, top_k=3, seed=0)
    start = _latent(env.models)
    start["member_return"] = torch.zeros(2)
    action = planner(start)["action"]
    assert action.shape == (A,) and bool(((action >= -1) & (action <= 1)).all())


def test_the_env_names_bad_models_reductions_latents_and_actions():
    models = _models(2)
    with pytest.raises(ValueError, match="non-empty sequence"):
        DeformNetEnsembleLatentEnv([], SPEC)
    with pytest.raises(TypeError, match=r"world_models\[1\]"):
        DeformNetEnsembleLatentEnv([models[0], torch.nn.Linear(2, 2)], SPEC)
    other = DeformNetWorldModel(E, A, belief_dim=4, hidden_dim=16, num_categoricals=4, num_classes=4)
    with pytest.raises(ValueError, match="same sizes"):
        DeformNetEnsembleLatentEnv([models[0], other], SPEC)
    with pytest.raises(ValueError, match="reduce"):
        DeformNetEnsembleLatentEnv(models, SPEC, reduce="max")
    env = DeformNetEnsembleLatentEnv(models, SPEC)
    one = _latent(models[:1])
    with pytest.raises(ValueError, match=r"state: expected shape \(32,\) \(2 models\)"):
        env.reset(one)
    with pytest.raises(ValueError, match="no 'goal_embedding'"):
        env.reset(_latent(models).exclude("goal_embedding"))
    td = env.reset(_latent(models))
    with pytest.raises(ValueError, match="action"):
        env.step(td.set("action", torch.tensor([float("nan"), 0.0])))


def _encoder():
    torch.manual_seed(3)
    return TensorDictModule(torch.nn.Sequential(torch.nn.Linear(6, E), torch.nn.Flatten(-2, -1),
                                                torch.nn.LazyLinear(E)), in_keys=["point_cloud"],
                            out_keys=["embedding"])


def _observation(seed, batch=()):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"point_cloud": torch.rand(*batch, 10, 6, generator=g),
                       "goal_point_cloud": torch.rand(*batch, 10, 6, generator=g)}, list(batch))


def test_one_model_ensemble_policy_acts_and_gates_as_the_one_model_policy():
    models = _models(1)
    encoder = _encoder()
    encoder(_observation(0))  # materialise the lazy layer
    kwargs = dict(stop_margin=0.0, stop_check=True)
    own = DeformNetMPCPolicy(encoder, models[0], ICEMPlanner(DeformNetLatentEnv(models[0], SPEC,
                                                                                 objective="embedding_distance"),
                                                             2, 2, 8, 3, seed=5), **kwargs)
    ens = DeformNetEnsembleMPCPolicy(encoder, ICEMPlanner(DeformNetEnsembleLatentEnv(models, SPEC), 2, 2, 8, 3,
                                                          seed=5), **kwargs)
    outs = []
    for policy in (own, ens):
        torch.manual_seed(4)
        first = policy(_observation(1))
        second = policy(_observation(2).update({k: first[k] for k in ("state", "belief")}).set(
            "previous_action", first["action"]).set("is_init", torch.tensor([False])))
        outs.append((first, second))
    for a, b in zip(*outs, strict=True):
        for key in ("action", "state", "belief", "predicted_gain", "predicted_gain_check", "stop"):
            torch.testing.assert_close(b[key], a[key])
        torch.testing.assert_close(b["member_gains"], torch.cat([a["predicted_gain"], a["predicted_gain_check"]],
                                                                -1).unsqueeze(-2))


def test_ensemble_policy_filters_each_model_and_gates_on_the_worst_gain_in_a_collector():
    models = _models(3)
    encoder = _encoder()
    encoder(_observation(0))
    env_ = DeformNetEnsembleLatentEnv(models, SPEC)
    policy = DeformNetEnsembleMPCPolicy(encoder, ICEMPlanner(env_, 2, 2, 8, 3, seed=5), stop_margin=0.0,
                                        stop_check=True)
    out = policy(_observation(1))
    s = models[0].state_dim
    assert out["state"].shape == (3 * s,) and out["member_gains"].shape == (3, 2)
    torch.testing.assert_close(out["predicted_gain"], out["member_gains"][:, :1].min(0).values)
    torch.testing.assert_close(out["predicted_gain_check"], out["member_gains"][:, 1:].min(0).values)
    assert bool(out["stop"]) == bool((out["member_gains"] <= 0).any())
    # each slice is its own model's posterior of the same observation (one-hot categoricals: 4 ones per model)
    for k in range(3):
        assert float(out["state"][k * s:(k + 1) * s].sum()) == pytest.approx(4.0)

    real = TransformedEnv(PointCloudPushEnv(), Compose(InitTracker(), policy.make_tensordict_primer()))
    real.set_seed(0)
    encoder = TensorDictModule(lambda pc: pc.mean(-2), in_keys=["point_cloud"], out_keys=["embedding"])
    policy = DeformNetEnsembleMPCPolicy(encoder, ICEMPlanner(env_, 2, 2, 8, 3, seed=5), stop_margin=0.0)
    collector = Collector(real, policy, frames_per_batch=6, total_frames=6)
    try:
        data = next(iter(collector))
    finally:
        collector.shutdown()
    assert data.shape == (6,) and torch.isfinite(data["action"]).all()
    assert data["member_gains"][..., 1].isnan().all()  # no check: the other head's gains are not computed


def test_ensemble_policy_names_a_latent_carried_for_another_number_of_models():
    models = _models(2)
    encoder = _encoder()
    encoder(_observation(0))
    policy = DeformNetEnsembleMPCPolicy(encoder, ICEMPlanner(DeformNetEnsembleLatentEnv(models, SPEC), 2, 1, 4, 2,
                                                             seed=0))
    one = models[0]
    carried = _observation(1).update({"state": torch.zeros(one.state_dim), "belief": torch.zeros(one.belief_dim),
                                      "previous_action": torch.zeros(A), "is_init": torch.tensor([False])})
    with pytest.raises(ValueError, match=r"the carried 'state' has 16 entries, 2 models carry 32"):
        policy(carried)


def test_ensemble_policy_needs_a_planner_over_an_ensemble_env():
    models = _models(1)
    planner = CEMPlanner(DeformNetLatentEnv(models[0], SPEC), planning_horizon=2, optim_steps=1, num_candidates=4,
                         top_k=2)
    with pytest.raises(TypeError, match="DeformNetEnsembleLatentEnv"):
        DeformNetEnsembleMPCPolicy(_encoder(), planner)

"""The deterministic latent dynamics ensemble (NeRF-dy's model): training, its model env, planning, bad input."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.modules import CEMPlanner, MPPIPlanner

from deformnet_rl.latent_dynamics import (
    EnsembleLinear,
    LatentDynamicsEnsemble,
    LatentDynamicsEnv,
    LatentDynamicsLoss,
    LatentMPCPolicy,
)
from deformnet_rl.planners import ICEMPlanner, RewardToGo

E, A = 6, 2


def _system(n, t, generator):
    """e_{t+1} = tanh(1.2 e_t + M a_t): a known nonlinear latent system with random actions."""
    mix = torch.linspace(-1, 1, E * A).reshape(E, A)
    e = torch.rand(n, E, generator=generator) * 2 - 1
    actions = torch.rand(n, t, A, generator=generator) * 2 - 1
    es = [e]
    for step in range(t):
        es.append(torch.tanh(1.2 * es[-1] + actions[:, step] @ mix.T))
    es = torch.stack(es, 1)
    goal = torch.rand(n, E, generator=generator) * 2 - 1
    return TensorDict({
        "embedding": es[:, :-1], "action": actions, "goal_embedding": goal[:, None].expand(n, t, E),
        "next": {"embedding": es[:, 1:], "reward": -(es[:, 1:] - goal[:, None]).norm(dim=-1, keepdim=True)},
    }, [n, t])


def _model(**kw):
    torch.manual_seed(0)
    return LatentDynamicsEnsemble(E, A, members=kw.pop("members", 3), hidden_dim=kw.pop("hidden_dim", 64),
                                  depth=kw.pop("depth", 2), action_frequencies=kw.pop("action_frequencies", 1), **kw)


def test_ensemble_linear_members_are_independent_linear_maps():
    layer = EnsembleLinear(3, 4, 5)
    x = torch.randn(3, 7, 4)
    out = layer(x)
    for k in range(3):
        torch.testing.assert_close(out[k], x[k] @ layer.weight[k] + layer.bias[k])


def test_members_differ_and_forward_is_their_mean():
    model = _model()
    e, a = torch.randn(4, E), torch.rand(4, A)
    members = model.member_predictions(e, a)
    assert members.shape == (3, 4, E)
    assert not torch.allclose(members[0], members[1])  # different initialisations
    torch.testing.assert_close(model(e, a), members.mean(0))
    # leading batch dims are kept
    assert model(torch.randn(2, 3, E), torch.rand(2, 3, A)).shape == (2, 3, E)


def test_open_loop_feeds_the_mean_back():
    model = _model()
    e, actions = torch.randn(4, E), torch.rand(4, 3, A)
    out = model.open_loop(e, actions)
    step1 = model(e, actions[:, 0])
    torch.testing.assert_close(out[:, 0], step1)
    torch.testing.assert_close(out[:, 1], model(step1, actions[:, 1]))


def test_training_beats_copy_last_on_a_known_system_open_loop():
    generator = torch.Generator().manual_seed(3)
    train, test = _system(512, 4, generator), _system(128, 4, generator)
    model = _model()
    loss_fn = LatentDynamicsLoss(model)
    optim = torch.optim.Adam(model.parameters(), lr=3e-3)

    def errors():
        with torch.no_grad():
            predicted = model.open_loop(test["embedding"][:, 0], test["action"])
        target = test["next", "embedding"]
        copy = (test["embedding"][:, :1] - target).pow(2).sum(-1).mean()
        return float((predicted - target).pow(2).sum(-1).mean()), float(copy)

    untrained, copy = errors()
    for _ in range(400):
        losses = loss_fn(train[torch.randint(0, 512, (32,))])
        optim.zero_grad()
        (losses["loss_embedding"] + losses["loss_reward"]).backward()
        optim.step()
    trained, _ = errors()
    # measured here: 4-step open-loop error 0.127 against copy-last 1.324 and untrained 1.370 (10x); margin 2x
    assert trained < copy / 5 and trained < untrained / 5, (trained, copy, untrained)
    # the reward head learned -distance to the goal too
    assert float(losses["reward_mae"]) < 0.2


def test_loss_open_loop_restarts_at_is_init():
    model = _model()
    loss_fn = LatentDynamicsLoss(model)
    batch = _system(4, 3, torch.Generator().manual_seed(0))
    # a restart at every step makes the open loop equal to the one-step predictions
    batch.set("is_init", torch.ones(4, 3, 1, dtype=torch.bool))
    out = loss_fn(batch)
    one_step = (model.member_predictions(batch["embedding"], batch["action"]) - batch["next", "embedding"]).pow(2)
    torch.testing.assert_close(out["loss_embedding"], one_step.sum(-1).mean())


def test_loss_reshapes_flat_slice_batches_and_rejects_bad_input():
    model = _model()
    batch = _system(4, 2, torch.Generator().manual_seed(0))
    flat = batch.reshape(-1)
    torch.testing.assert_close(LatentDynamicsLoss(model, slice_len=2)(flat)["loss_embedding"],
                               LatentDynamicsLoss(model)(batch)["loss_embedding"])
    with pytest.raises(ValueError, match=r"\(batch, time\) tensordict.*slice_len"):
        LatentDynamicsLoss(model)(flat)
    with pytest.raises(ValueError, match="no 'goal_embedding' entry"):
        LatentDynamicsLoss(model)(batch.exclude("goal_embedding"))
    bad = batch.clone()
    bad["action"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="action"):
        LatentDynamicsLoss(model)(bad)
    with pytest.raises(TypeError, match="LatentDynamicsEnsemble"):
        LatentDynamicsLoss(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="lambda_reward"):
        LatentDynamicsLoss(model, lambda_reward=-1.0)


@pytest.mark.parametrize("kw, match", [({"members": 0}, "members"), ({"hidden_dim": 1.5}, "hidden_dim"),
                                       ({"goal_embedding_dim": 4}, "goal_embedding_dim")])
def test_model_rejects_bad_sizes(kw, match):
    with pytest.raises(ValueError, match=match):
        LatentDynamicsEnsemble(E, A, **kw)


def _latent(n=()):
    return TensorDict(embedding=torch.zeros(*n, E), goal_embedding=torch.full((*n, E), 0.5), batch_size=n)


@pytest.mark.parametrize("objective", ["embedding_distance", "sum", "terminal"])
def test_latent_env_rewards_follow_the_objective(objective):
    model = _model()
    env = LatentDynamicsEnv(model, Bounded(-1.0, 1.0, shape=(A,)), objective=objective)
    td = _latent((3,)).set("action", torch.rand(3, A))
    out = env.step(env.reset(td.clone()).set("action", td["action"]))["next"]
    nxt = model(td["embedding"], td["action"])
    torch.testing.assert_close(out["embedding"], nxt)
    expected = {"embedding_distance": -(nxt - td["goal_embedding"]).norm(dim=-1, keepdim=True),
                "sum": model.reward(nxt, td["goal_embedding"]),
                "terminal": model.reward(nxt, td["goal_embedding"]) - model.reward(td["embedding"], td["goal_embedding"])}
    torch.testing.assert_close(out["reward"], expected[objective])
    assert not out["done"].any()


def test_latent_env_rejects_bad_input():
    model = _model()
    env = LatentDynamicsEnv(model, Bounded(-1.0, 1.0, shape=(A,)))
    with pytest.raises(ValueError, match="no 'goal_embedding' entry"):
        env.reset(_latent().exclude("goal_embedding"))
    with pytest.raises(ValueError, match=r"embedding: expected shape \(6,\)"):
        env.reset(TensorDict(embedding=torch.zeros(4), goal_embedding=torch.zeros(E)))
    bad = _latent().set("action", torch.tensor([float("nan"), 0.0]))
    with pytest.raises(ValueError, match="action"):
        env.step(bad)
    with pytest.raises(ValueError, match="objective"):
        LatentDynamicsEnv(model, Bounded(-1.0, 1.0, shape=(A,)), objective="reward")
    with pytest.raises(ValueError, match="action_spec"):
        LatentDynamicsEnv(model, Bounded(-1.0, 1.0, shape=(3,)))


def _trained_on_linear_system(members=3, low=-1.0, high=1.0):
    """An ensemble fitted to e' = e + 0.5 [a, a, a] with a uniform in [low, high]^A: the goal e + 0.5 [a*, a*, a*]
    asks for a*."""
    torch.manual_seed(0)
    model = _model(members=members, action_frequencies=0)
    loss_fn = LatentDynamicsLoss(model)
    optim = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(300):
        e, a = torch.randn(64, 1, E), low + (high - low) * torch.rand(64, 1, A)
        nxt = e + 0.5 * a.repeat(1, 1, E // A)
        batch = TensorDict({"embedding": e, "action": a, "goal_embedding": nxt,
                            "next": {"embedding": nxt, "reward": torch.zeros(64, 1, 1)}}, [64, 1])
        losses = loss_fn(batch)
        optim.zero_grad()
        losses["loss_embedding"].backward()
        optim.step()
    return model


@pytest.mark.parametrize("planner_name", ["icem", "cem", "mppi"])
def test_every_torchrl_planner_finds_the_action_that_reaches_the_goal(planner_name):
    model = _trained_on_linear_system()
    spec = Bounded(-1.0, 1.0, shape=(A,))
    env = LatentDynamicsEnv(model, spec)
    target = torch.tensor([0.6, -0.4])
    latent = TensorDict(embedding=torch.zeros(E), goal_embedding=0.5 * target.repeat(E // A), batch_size=[])
    planner = {"icem": lambda: ICEMPlanner(env, 1, 8, 128, 12, seed=0),
               "cem": lambda: CEMPlanner(env, 1, 8, 128, 12),
               "mppi": lambda: MPPIPlanner(env, RewardToGo(), temperature=0.05, planning_horizon=1, optim_steps=8,
                                           num_candidates=128, top_k=12)}[planner_name]()
    torch.manual_seed(0)
    action = planner(latent)["action"]
    assert (action - target).abs().max() < 0.15, action


def test_mpc_policy_encodes_observation_and_goal_and_plans():
    from tensordict.nn import TensorDictModule

    model = _trained_on_linear_system()
    env = LatentDynamicsEnv(model, Bounded(-1.0, 1.0, shape=(A,)))
    encoder = TensorDictModule(lambda x: x, in_keys=["observation"], out_keys=["embedding"])
    policy = LatentMPCPolicy(encoder, ICEMPlanner(env, 1, 8, 128, 12, seed=0))
    target = torch.tensor([-0.5, 0.3])
    obs = TensorDict(observation=torch.zeros(E), goal_observation=0.5 * target.repeat(E // A),
                     is_init=torch.ones(1, dtype=torch.bool))
    out = policy(obs)
    assert (out["action"] - target).abs().max() < 0.15
    torch.testing.assert_close(out["goal_embedding"], obs["goal_observation"])
    # without a goal observation it reads goal_embedding; with neither it says what is missing
    out = policy(TensorDict(observation=torch.zeros(E), goal_embedding=0.5 * target.repeat(E // A)))
    assert (out["action"] - target).abs().max() < 0.15
    with pytest.raises(ValueError, match="no goal observation"):
        policy(TensorDict(observation=torch.zeros(E)))
    with pytest.raises(ValueError, match="missing"):
        policy(TensorDict(goal_observation=torch.zeros(E)))
    with pytest.raises(TypeError, match="LatentDynamicsEnv"):
        LatentMPCPolicy(encoder, object())


def test_mpc_policy_stop_gate_writes_the_models_gains_and_stops_when_either_head_expects_none():
    """The gate of DeformNetMPCPolicy on the deterministic model: the embedding distance's gain is the distance
    to the goal now minus after the ensemble's step, the check's the reward head's change; ``stop`` when either
    is <= its margin; ``-inf`` logs both and never stops."""
    from tensordict.nn import TensorDictModule

    model = _trained_on_linear_system()
    env = LatentDynamicsEnv(model, Bounded(-1.0, 1.0, shape=(A,)))
    encoder = TensorDictModule(lambda x: x, in_keys=["observation"], out_keys=["embedding"])
    target = torch.tensor([-0.5, 0.3])
    obs = lambda: TensorDict(observation=torch.zeros(E), goal_observation=0.5 * target.repeat(E // A))  # noqa: E731
    gated = LatentMPCPolicy(encoder, ICEMPlanner(env, 1, 8, 128, 12, seed=0), stop_margin=0.0, stop_check=True)
    out = gated(obs())
    after = model(out["embedding"], out["action"])
    goal = out["goal_embedding"]
    expected = (out["embedding"] - goal).norm(dim=-1, keepdim=True) - (after - goal).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(out["predicted_gain"], expected)
    torch.testing.assert_close(out["predicted_gain_check"], model.reward(after, goal) - model.reward(out["embedding"], goal))
    assert float(out["predicted_gain"]) > 0 and not bool(out["stop"])  # the planned step heads to the goal
    # a margin above the gain stops; the check alone stops when the reward head expects no gain
    high = LatentMPCPolicy(encoder, ICEMPlanner(env, 1, 8, 128, 12, seed=0), stop_margin=float(expected) + 1.0)
    assert bool(high(obs())["stop"]) and "predicted_gain_check" not in high(obs()).keys()
    opened = LatentMPCPolicy(encoder, ICEMPlanner(env, 1, 8, 128, 12, seed=0), stop_margin=float("-inf"),
                             stop_check=True)
    assert not bool(opened(obs())["stop"])
    torch.testing.assert_close(opened(obs())["predicted_gain"], out["predicted_gain"])
    assert bool((out["stop"]) == ((out["predicted_gain"] <= 0) | (out["predicted_gain_check"] <= 0)))
    assert "stop" not in LatentMPCPolicy(encoder, ICEMPlanner(env, 1, 8, 128, 12, seed=0))(obs()).keys()
    with pytest.raises(ValueError, match="stop_check=True: the check is part of the stop gate"):
        LatentMPCPolicy(encoder, ICEMPlanner(env, 1, 8, 128, 12, seed=0), stop_check=True)
    with pytest.raises(ValueError, match="stop_margin: expected a float"):
        LatentMPCPolicy(encoder, ICEMPlanner(env, 1, 8, 128, 12, seed=0), stop_margin=float("nan"))


def test_predict_gives_the_members_mean_and_their_spread():
    model = _model(members=3)
    e, a = torch.randn(4, E), torch.rand(4, A)
    members = model.member_predictions(e, a)
    mean, spread = model.predict(e, a)
    torch.testing.assert_close(mean, model(e, a))
    expected = ((members - members.mean(0)) ** 2).mean(0).sum(-1, keepdim=True).sqrt()
    torch.testing.assert_close(spread, expected)
    assert spread.shape == (4, 1) and (spread > 0).all()  # differently initialised members disagree
    single_mean, single_spread = _model(members=1).predict(e, a)
    assert single_mean.shape == (4, E) and (single_spread == 0).all()


@pytest.mark.parametrize("objective", ["embedding_distance", "sum", "terminal"])
def test_disagreement_penalty_lowers_each_reward_and_the_gates_gain_by_lambda_times_the_spread(objective):
    from tensordict.nn import TensorDictModule

    model = _model()
    spec = Bounded(-1.0, 1.0, shape=(A,))
    plain, penalised = LatentDynamicsEnv(model, spec, objective=objective), LatentDynamicsEnv(
        model, spec, objective=objective, disagreement_penalty=2.5)
    td = _latent((3,)).set("action", torch.rand(3, A))
    out = {name: env.step(env.reset(td.clone()).set("action", td["action"]))["next"]
           for name, env in (("plain", plain), ("penalised", penalised))}
    _, spread = model.predict(td["embedding"], td["action"])
    torch.testing.assert_close(out["penalised"]["embedding"], out["plain"]["embedding"])
    torch.testing.assert_close(out["penalised"]["reward"], out["plain"]["reward"] - 2.5 * spread)
    # the gate reads the gain the planner maximised; the check (the other head, another unit) is not penalised
    encoder = TensorDictModule(lambda x: x, in_keys=["observation"], out_keys=["embedding"])
    policies = {name: LatentMPCPolicy(encoder, ICEMPlanner(env, 1, 2, 16, 4, seed=0), stop_margin=float("-inf"),
                                      stop_check=True) for name, env in (("plain", plain), ("penalised", penalised))}
    e, g, a = td["embedding"][0], td["goal_embedding"][0], td["action"][0]
    gains = {name: (p.predicted_gain(e, g, a), p.predicted_gain(e, g, a, objective="sum" if objective ==
                                                               "embedding_distance" else "embedding_distance"))
             for name, p in policies.items()}
    torch.testing.assert_close(gains["penalised"][0], gains["plain"][0] - 2.5 * spread[0])
    torch.testing.assert_close(gains["penalised"][1], gains["plain"][1])


def test_disagreement_penalty_steers_the_planner_to_actions_the_members_agree_on():
    """Members fitted on a <= 0 only agree there and extrapolate apart beyond; a goal beyond the data draws the
    plain planner out of it, the penalised one less far: its action's disagreement is lower."""
    model = _trained_on_linear_system(members=4, low=-1.0, high=0.0)
    spec = Bounded(-1.0, 1.0, shape=(A,))
    latent = TensorDict(embedding=torch.zeros(E), goal_embedding=0.5 * torch.tensor([0.9, 0.9]).repeat(E // A),
                        batch_size=[])
    chosen = {}
    for penalty in (0.0, 50.0):
        planner = ICEMPlanner(LatentDynamicsEnv(model, spec, disagreement_penalty=penalty), 1, 8, 128, 12, seed=0)
        torch.manual_seed(0)
        chosen[penalty] = planner(latent.clone())["action"]
    spread = {penalty: float(model.predict(latent["embedding"], action)[1]) for penalty, action in chosen.items()}
    in_data = float(model.predict(latent["embedding"], torch.tensor([-0.2, -0.2]))[1])
    assert spread[0.0] > 2 * in_data, (spread, in_data)  # the plain planner leaves the data
    assert spread[50.0] < 0.5 * spread[0.0], (spread, chosen)


@pytest.mark.parametrize("penalty, match", [(-1.0, "finite number >= 0"), (float("nan"), "finite number >= 0"),
                                            (True, "finite number >= 0"), ("1", "finite number >= 0")])
def test_disagreement_penalty_rejects_bad_values(penalty, match):
    with pytest.raises(ValueError, match=match):
        LatentDynamicsEnv(_model(), Bounded(-1.0, 1.0, shape=(A,)), disagreement_penalty=penalty)


def test_disagreement_penalty_needs_two_members():
    with pytest.raises(ValueError, match="a 1-member model has none"):
        LatentDynamicsEnv(_model(members=1), Bounded(-1.0, 1.0, shape=(A,)), disagreement_penalty=1.0)
    LatentDynamicsEnv(_model(members=1), Bounded(-1.0, 1.0, shape=(A,)), disagreement_penalty=0.0)  # off: fine

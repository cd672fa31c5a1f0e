"""DeformNetMPCPolicy: encoder + RSSM posterior + any MPC planner, as the policy of a TorchRL Collector."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv
from torchrl.modules import CEMPlanner, MPPIPlanner

from deformnet_rl.planners import DeformNetMPCPolicy, RewardToGo
from deformnet_rl.world_model import DeformNetLatentEnv, DeformNetWorldModel

N, E, A, EPISODE = 32, 6, 2, 4
SPEC = Bounded(torch.tensor([-1.0, 0.0]), torch.tensor([0.5, 2.0]), shape=(A,))


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class PointCloudPushEnv(EnvBase):
    """A point cloud (N, 6) translated in x, y by the action; the goal cloud sits at (0.5, 0.5)."""

    def __init__(self):
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite(point_cloud=Unbounded((N, 6)), goal_point_cloud=Unbounded((N, 6)))
        self.action_spec = SPEC.clone()
        self.reward_spec = Unbounded((1,))

    def _cloud(self, offset):
        cloud = torch.rand(N, 6, generator=self.generator) * 0.1
        cloud[:, :2] += offset
        return cloud

    def _reset(self, tensordict):
        self.steps = 0
        self.position = torch.zeros(2)
        return TensorDict({"point_cloud": self._cloud(self.position),
                           "goal_point_cloud": self._cloud(torch.full((2,), 0.5))}, [])

    def _step(self, tensordict):
        self.steps += 1
        self.position = self.position + 0.1 * tensordict["action"]
        done = torch.tensor([self.steps >= EPISODE])
        return TensorDict({
            "point_cloud": self._cloud(self.position), "goal_point_cloud": self._cloud(torch.full((2,), 0.5)),
            "reward": -(self.position - 0.5).norm().reshape(1), "done": done, "terminated": done.clone(),
        }, [])

    def _set_seed(self, seed):
        self.generator = torch.Generator().manual_seed(int(seed or 0))


def _encoder():
    # a tiny stand-in for the PointNet encoder: per-point MLP, max-pool
    return TensorDictModule(_MaxPoolMLP(), in_keys=["point_cloud"], out_keys=["embedding"])


class _MaxPoolMLP(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.ReLU(), torch.nn.Linear(16, E))

    def forward(self, cloud):
        return self.net(cloud).amax(-2)


def _parts(planner_name="cem"):
    model = DeformNetWorldModel(E, A, belief_dim=8, hidden_dim=16, num_categoricals=4, num_classes=4)
    latent_env = DeformNetLatentEnv(model, SPEC)
    if planner_name == "cem":
        planner = CEMPlanner(latent_env, planning_horizon=3, optim_steps=2, num_candidates=12, top_k=3)
    elif planner_name == "mppi":
        planner = MPPIPlanner(latent_env, RewardToGo(), temperature=1.0, planning_horizon=3, optim_steps=2,
                              num_candidates=12, top_k=3)
    else:
        icem = pytest.importorskip("deformnet_rl.planners.icem", reason="ICEMPlanner not available")
        if not hasattr(icem, "ICEMPlanner"):
            pytest.skip("deformnet_rl.planners.icem has no ICEMPlanner")
        planner = icem.ICEMPlanner(latent_env, planning_horizon=3, optim_steps=2, num_candidates=12, top_k=3)
    encoder = _encoder()
    return model, encoder, DeformNetMPCPolicy(encoder, model, planner)


def _collect(policy, frames=10):
    env = TransformedEnv(PointCloudPushEnv(), Compose(InitTracker(), policy.make_tensordict_primer()))
    env.set_seed(0)
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames)
    try:
        return next(iter(collector))
    finally:
        collector.shutdown()


@pytest.mark.parametrize("planner_name", ["cem", "mppi", "icem"])
def test_policy_runs_in_a_collector_with_any_planner_and_acts_in_bounds(planner_name):
    _, _, policy = _parts(planner_name)
    data = _collect(policy)
    assert data.shape == (10,)
    action = data["action"]
    assert torch.isfinite(action).all()
    assert ((action >= SPEC.space.low) & (action <= SPEC.space.high)).all()


def test_policy_carries_the_latent_and_corrects_it_with_each_observation():
    model, encoder, policy = _parts()
    data = _collect(policy)
    is_init = data["is_init"].squeeze(-1)
    assert is_init.tolist() == [True, False, False, False] * 2 + [True, False]
    # the previous action is the last action within an episode, zero at its start
    torch.testing.assert_close(data["previous_action"][1:][~is_init[1:]], data["action"][:-1][~is_init[1:]])
    assert (data["previous_action"][is_init] == 0).all()
    with torch.no_grad():
        # h_t = f(h_{t-1}, z_{t-1}, a_{t-1}) from the previous step's corrected latent ...
        expected = model.prior._update_belief(data["state"][:-1], data["belief"][:-1], data["action"][:-1])
        torch.testing.assert_close(data["belief"][1:][~is_init[1:]], expected[~is_init[1:]])
        # ... and f(0, 0, 0) where an episode starts
        zeros = torch.zeros
        start = model.prior._update_belief(zeros(1, model.state_dim), zeros(1, model.belief_dim), zeros(1, A))
        torch.testing.assert_close(data["belief"][is_init], start.expand(int(is_init.sum()), -1))
        # z_t comes from the posterior: it changes with the embedding of the observation
        torch.testing.assert_close(data["embedding"], encoder(data.select("point_cloud").clone())["embedding"])
        goal = encoder(TensorDict({"point_cloud": data["goal_point_cloud"]}, [10]))["embedding"]
        torch.testing.assert_close(data["goal_embedding"], goal)


def test_policy_hands_the_planner_only_the_latent_keys_and_is_init():
    model, encoder, _ = _parts()
    seen = []

    class SpyCEM(CEMPlanner):
        def planning(self, tensordict):
            seen.append(set(tensordict.keys(True, True)))
            return super().planning(tensordict)

    planner = SpyCEM(DeformNetLatentEnv(model, SPEC), planning_horizon=2, optim_steps=1, num_candidates=6, top_k=2)
    policy = DeformNetMPCPolicy(encoder, model, planner)
    obs = TensorDict({"point_cloud": torch.rand(3, N, 6), "goal_point_cloud": torch.rand(3, N, 6)}, [3])
    out = policy(obs)
    assert seen == [{"state", "belief", "goal_embedding", "is_init"}]
    assert out["action"].shape == (3, A) and out["next", "state"].shape == (3, model.state_dim)


def test_policy_uses_a_given_goal_embedding_without_a_goal_observation():
    model, _, policy = _parts()
    goal = torch.randn(2, E)
    out = policy(TensorDict({"point_cloud": torch.rand(2, N, 6), "goal_embedding": goal}, [2]))
    torch.testing.assert_close(out["goal_embedding"], goal)


def test_policy_names_a_missing_goal():
    _, _, policy = _parts()
    with pytest.raises(ValueError, match="goal observation or goal embedding.*goal_point_cloud"):
        policy(TensorDict({"point_cloud": torch.rand(N, 6)}, []))


def test_policy_rejects_nan_embeddings():
    _, _, policy = _parts()
    cloud = torch.rand(N, 6)
    cloud[3, 0] = float("nan")
    with pytest.raises(ValueError, match="'embedding' of the observation.*non-finite"):
        policy(TensorDict({"point_cloud": cloud, "goal_point_cloud": torch.rand(N, 6)}, []))


def test_policy_rejects_a_carried_latent_without_is_init():
    model, _, policy = _parts()
    obs = TensorDict({"point_cloud": torch.rand(N, 6), "goal_point_cloud": torch.rand(N, 6),
                      "state": torch.zeros(model.state_dim), "belief": torch.zeros(model.belief_dim),
                      "previous_action": torch.zeros(A)}, [])
    with pytest.raises(ValueError, match="InitTracker"):
        policy(obs)


def test_policy_rejects_a_planner_for_another_action_size():
    model, encoder, _ = _parts()
    other = DeformNetWorldModel(E, 3, belief_dim=8, hidden_dim=16, num_categoricals=4, num_classes=4)
    planner = CEMPlanner(DeformNetLatentEnv(other, Bounded(-1.0, 1.0, shape=(3,))), 2, 1, 4, 2)
    with pytest.raises(ValueError, match=r"action spec has shape \(3,\)"):
        DeformNetMPCPolicy(encoder, model, planner)


def test_policy_runs_with_the_pointnet_encoder_in_a_collector():
    pointnet = pytest.importorskip("deformnet_rl.modules.pointnet", reason="PointNetEncoder not available")
    encoder = pointnet.PointNetEncoder(point_dims=(16, 32), head_dims=(16,), deformation_dim=8, appearance_dim=4)
    model = DeformNetWorldModel(12, A, belief_dim=8, hidden_dim=16, num_categoricals=4, num_classes=4)
    planner = CEMPlanner(DeformNetLatentEnv(model, SPEC), planning_horizon=2, optim_steps=1, num_candidates=8,
                         top_k=2)
    policy = DeformNetMPCPolicy(encoder.as_tensordict_module(), model, planner)
    data = _collect(policy, frames=5)
    assert data["embedding"].shape == (5, 12) and data["goal_embedding"].shape == (5, 12)
    assert ((data["action"] >= SPEC.space.low) & (data["action"] <= SPEC.space.high)).all()


def _gated(objective, stop_margin, **kwargs):
    model = DeformNetWorldModel(E, A, belief_dim=8, hidden_dim=16, num_categoricals=4, num_classes=4,
                                imagine_mode="mode")
    planner = CEMPlanner(DeformNetLatentEnv(model, SPEC, objective=objective), planning_horizon=2, optim_steps=2,
                         num_candidates=8, top_k=2)
    return model, DeformNetMPCPolicy(_encoder(), model, planner, stop_margin=stop_margin, **kwargs)


@pytest.mark.parametrize("objective", ["embedding_distance", "sum", "terminal"])
@pytest.mark.parametrize("episode_start", [True, False])
def test_stop_gate_writes_the_models_gain_of_the_chosen_action_and_stops_by_the_margin(objective, episode_start):
    torch.manual_seed(0)
    obs = TensorDict({"point_cloud": torch.rand(N, 6), "goal_point_cloud": torch.rand(N, 6)}, [])
    model, policy = _gated(objective, float("-inf"))
    if not episode_start:  # a step within an episode: a carried latent and is_init=False
        obs.update({"state": torch.randn(model.state_dim).softmax(-1), "belief": torch.randn(model.belief_dim),
                    "previous_action": torch.zeros(A), "is_init": torch.tensor([False])})
    torch.manual_seed(1)  # CEM samples from torch's global generator: the same seed, the same action
    out = policy(obs.clone())
    assert out["predicted_gain"].shape == (1,) and not bool(out["stop"])
    # the gain by hand: the most likely prior step (imagine_mode="mode") from the posterior after the action
    with torch.no_grad():
        state, belief, goal, action = out["state"], out["belief"], out["goal_embedding"], out["action"]
        logits, next_belief = model.prior._belief_and_logits(state, belief, action)
        next_state = model.prior_mode(logits)
        if objective == "embedding_distance":
            # the encoder's embedding at an episode start, the head's decoding of the posterior within one
            now = out["embedding"] if episode_start else model.embedding_predictor(belief, state)
            expected = ((now - goal).norm(dim=-1, keepdim=True)
                        - (model.embedding_predictor(next_belief, next_state) - goal).norm(dim=-1, keepdim=True))
        else:
            expected = (model.reward_predictor(next_belief, next_state, goal)
                        - model.reward_predictor(belief, state, goal))
    torch.testing.assert_close(out["predicted_gain"], expected)
    # the same gain against a margin above it stops, below it does not
    gain = float(expected)
    for margin, stops in ((gain + 1e-3, True), (gain - 1e-3, False)):
        policy.stop_margin = margin
        torch.manual_seed(1)
        again = policy(obs.clone())
        torch.testing.assert_close(again["action"], out["action"])
        assert bool(again["stop"]) is stops


def test_stop_gate_is_off_by_default_and_checks_its_arguments():
    _, _, policy = _parts()
    assert "stop" not in policy(TensorDict({"point_cloud": torch.rand(N, 6),
                                            "goal_point_cloud": torch.rand(N, 6)}, [])).keys()
    with pytest.raises(ValueError, match="stop_margin: expected a float or None, got nan"):
        _gated("sum", float("nan"))
    with pytest.raises(ValueError, match="gain_particles: expected an int >= 1, got 0"):
        _gated("sum", 0.0, gain_particles=0)
    with pytest.raises(ValueError, match="gain_start: expected 'encoder' or 'decoded', got 'head'"):
        _gated("sum", 0.0, gain_start="head")


def test_stop_gate_with_gain_start_decoded_reads_the_head_at_an_episode_start():
    torch.manual_seed(0)
    obs = TensorDict({"point_cloud": torch.rand(N, 6), "goal_point_cloud": torch.rand(N, 6)}, [])
    model, policy = _gated("embedding_distance", float("-inf"), gain_start="decoded")
    torch.manual_seed(1)
    out = policy(obs.clone())
    with torch.no_grad():
        state, belief, goal, action = out["state"], out["belief"], out["goal_embedding"], out["action"]
        logits, next_belief = model.prior._belief_and_logits(state, belief, action)
        after = model.embedding_predictor(next_belief, model.prior_mode(logits))
        now = model.embedding_predictor(belief, state)  # the initial posterior's decoding, not the encoder's e_t
        expected = (now - goal).norm(dim=-1, keepdim=True) - (after - goal).norm(dim=-1, keepdim=True)
        encoder_reference = (out["embedding"] - goal).norm(dim=-1, keepdim=True) - (after - goal).norm(dim=-1,
                                                                                                       keepdim=True)
    torch.testing.assert_close(out["predicted_gain"], expected)
    assert not torch.allclose(expected, encoder_reference)  # the test tells the two references apart


@pytest.mark.parametrize("objective", ["embedding_distance", "sum"])
def test_stop_check_asks_the_other_head_and_stops_when_either_expects_no_gain(objective):
    torch.manual_seed(0)
    obs = TensorDict({"point_cloud": torch.rand(N, 6), "goal_point_cloud": torch.rand(N, 6),
                      "state": torch.randn(16).softmax(-1), "belief": torch.randn(8),
                      "previous_action": torch.zeros(A), "is_init": torch.tensor([False])}, [])
    model, policy = _gated(objective, float("-inf"), stop_check=True)
    torch.manual_seed(1)
    out = policy(obs.clone())
    assert out["predicted_gain_check"].shape == (1,) and not bool(out["stop"])  # -inf: both logged, never stops
    with torch.no_grad():
        state, belief, goal, action = out["state"], out["belief"], out["goal_embedding"], out["action"]
        logits, next_belief = model.prior._belief_and_logits(state, belief, action)
        next_state = model.prior_mode(logits)
        by_reward = model.reward_predictor(next_belief, next_state, goal) - model.reward_predictor(belief, state, goal)
        by_distance = ((model.embedding_predictor(belief, state) - goal).norm(dim=-1, keepdim=True)
                       - (model.embedding_predictor(next_belief, next_state) - goal).norm(dim=-1, keepdim=True))
    gain, check = (by_distance, by_reward) if objective == "embedding_distance" else (by_reward, by_distance)
    torch.testing.assert_close(out["predicted_gain"], gain)
    torch.testing.assert_close(out["predicted_gain_check"], check)
    # a margin the objective's gain passes: the check alone decides, at 0
    policy.stop_margin = float(gain) - 1.0
    torch.manual_seed(1)
    assert bool(policy(obs.clone())["stop"]) is (float(check) <= 0)
    # a margin the objective's gain does not pass stops whatever the check says
    policy.stop_margin = float(gain) + 1e-3
    torch.manual_seed(1)
    assert bool(policy(obs.clone())["stop"])
    with pytest.raises(ValueError, match="stop_check=True: the check is part of the stop gate; set stop_margin"):
        _gated(objective, None, stop_check=True)
    with pytest.raises(ValueError, match="stop_check: expected a bool, got 1"):
        _gated(objective, 0.0, stop_check=1)

"""ScriptNoisePolicy: the train goals' scripts with noise, one per episode, then random actions."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Unbounded

from deformnet_rl.exploration import ScriptNoisePolicy

BOX = Bounded(-1.0, 1.0, shape=(2,))


def _step(policy, first: bool) -> torch.Tensor:
    return policy(TensorDict({"is_init": torch.tensor([first])}))["action"]


def _script_step(policy, first: bool) -> int:
    return int(policy(TensorDict({"is_init": torch.tensor([first])}))["script_step"])


def test_each_episode_replays_the_next_script_then_draws_uniform_actions_in_bounds():
    policy = ScriptNoisePolicy({"a": [[0.5, 0.0], [0.0, 0.5]], "b": [[-0.9, -0.9]]}, BOX, noise=0.0, seed=3)
    assert torch.equal(_step(policy, True), torch.tensor([0.5, 0.0])) and policy.current_goal == "a"
    assert torch.equal(_step(policy, False), torch.tensor([0.0, 0.5]))
    after = torch.stack([_step(policy, False) for _ in range(50)])  # the script ran out: uniform in the bounds
    assert (after.abs() <= 1).all() and after.std(0).min() > 0.4
    assert torch.equal(_step(policy, True), torch.tensor([-0.9, -0.9])) and policy.current_goal == "b"
    assert torch.equal(_step(policy, True), torch.tensor([0.5, 0.0])) and policy.episodes == 3  # in turn
    assert [_script_step(policy, False), _script_step(policy, False), _script_step(policy, True)] == [1, -1, 0]


def test_noise_has_the_asked_spread_and_actions_are_clipped_to_the_bounds():
    policy = ScriptNoisePolicy({"edge": [[0.95, 0.0]]}, BOX, noise=0.2, seed=0)
    first = torch.stack([_step(policy, True) for _ in range(2000)])
    assert first[:, 0].max() <= 1.0 and (first[:, 0] == 1.0).any()  # clipped at the bound, not beyond
    assert abs(first[:, 1].std().item() - 0.2) < 0.02 and abs(first[:, 1].mean().item()) < 0.02
    again = ScriptNoisePolicy({"edge": [[0.95, 0.0]]}, BOX, noise=0.2, seed=0)
    assert torch.equal(_step(again, True), first[0])  # its own generator: the same seed, the same draws


def test_bad_scripts_noise_and_tensordicts_are_named():
    with pytest.raises(ValueError, match="at least one goal script"):
        ScriptNoisePolicy({}, BOX)
    with pytest.raises(ValueError, match=r"scripts\['a'\]: expected a non-empty list of actions of size 2"):
        ScriptNoisePolicy({"a": [[0.1, 0.2, 0.3]]}, BOX)
    with pytest.raises(ValueError, match=r"scripts\['a'\]: actions must be finite and within the action bounds"):
        ScriptNoisePolicy({"a": [[2.0, 0.0]]}, BOX)
    with pytest.raises(ValueError, match=r"scripts\['a'\]: actions must be finite"):
        ScriptNoisePolicy({"a": [[float("nan"), 0.0]]}, BOX)
    with pytest.raises(ValueError, match="noise: expected a finite standard deviation >= 0"):
        ScriptNoisePolicy({"a": [[0.0, 0.0]]}, BOX, noise=-0.1)
    with pytest.raises(ValueError, match="noise: expected a finite standard deviation >= 0"):
        ScriptNoisePolicy({"a": [[0.0, 0.0]]}, BOX, noise=float("nan"))
    with pytest.raises(ValueError, match=r"action_spec: expected a bounded TorchRL spec \(Bounded\), got Unbounded"):
        ScriptNoisePolicy({"a": [[0.0, 0.0]]}, Unbounded(shape=(2,)))
    policy = ScriptNoisePolicy({"a": [[0.0, 0.0]]}, BOX)
    with pytest.raises(KeyError, match="no 'is_init' entry; append TorchRL's InitTracker"):
        policy(TensorDict({}))
    with pytest.raises(ValueError, match=r"one environment at a time, got batch size \(3,\)"):
        policy(TensorDict({"is_init": torch.ones(3, 1, dtype=torch.bool)}, batch_size=[3]))

"""The Dreamer-V2 baseline recipe on SyntheticPoke: every stage (random data, world model + actor-critic,
a round collected by the actor, evaluation), the goal carried through imagination, resume, bad input."""
import json

import pytest
import torch
from hydra import compose, initialize_config_module
from tensordict import TensorDict
from test_recipe import TINY

from deformnet_recipes.dreamer_v2 import dreamer_v2
from deformnet_rl.checkpoint import load_checkpoint

DREAMER_TINY = [*TINY, "dreamer.updates=3", "dreamer.batch_size=2", "dreamer.embedding_dim=8",
                "dreamer.cnn_channels=[4,8]", "dreamer.hidden_dim=16", "dreamer.belief_dim=16",
                "dreamer.num_categoricals=4", "dreamer.num_classes=4", "dreamer.image_size=16",
                "dreamer.decoder_depth=4", "dreamer.decoder_mults=[1,2]", "dreamer.slow_critic_every=2",
                "evaluation.video=false"]


def _cfg(tmp_path, extra=()):
    with initialize_config_module(config_module="deformnet_recipes.dreamer_v2", version_base="1.3"):
        return compose(config_name="dreamer_v2", overrides=[*DREAMER_TINY, f"output_dir={tmp_path}", *extra])


def test_dreamer_v2_trains_on_deformnets_budget_and_is_scored_beside_no_op_and_random(tmp_path):
    cfg = _cfg(tmp_path)
    results = dreamer_v2.main(cfg)
    assert list(results) == ["Dreamer-V2", "No-op", "Random"]
    payload = json.loads((tmp_path / "metrics.json").read_text())
    info = payload["stages"]["dreamer_v2"]
    steps = cfg.env.max_steps
    # DeformNet's budget: the random trajectories, then one round collected by the actor
    assert info["env_steps"] == (cfg.collect.random_trajectories + cfg.collect.trajectories_per_round) * steps
    assert info["env_steps"] == info["budget"]
    assert info["updates"] == (cfg.collect.rounds + 1) * cfg.dreamer.updates
    for name in ("Dreamer-V2", "No-op", "Random"):
        assert len(payload["methods"][name]["episodes"]) == cfg.evaluation.episodes
    assert "| Dreamer-V2 |" in (tmp_path / "metrics.md").read_text()
    # resume=true on a finished run: no update and no trajectory again
    before = load_checkpoint(tmp_path / "checkpoint.pt")
    dreamer_v2.main(_cfg(tmp_path, ["resume=true"]))
    after = load_checkpoint(tmp_path / "checkpoint.pt")
    assert after["progress"] == before["progress"] and after["updates"] == before["updates"]


def test_the_goal_rides_through_imagination_unchanged_and_conditions_the_actor(tmp_path):
    cfg = _cfg(tmp_path)
    from deformnet_recipes.deformnet.deformnet_utils import make_env

    env = make_env(cfg, goal_split="train", seed=0)
    agent = dreamer_v2.DreamerV2Agent(cfg, 2, env.action_spec)
    trainer = dreamer_v2.DreamerV2Trainer(cfg, agent, env.action_spec)
    n, g = 5, agent.goal_dim
    belief = torch.randn(n, agent.belief_dim)
    start = TensorDict({"state": torch.zeros(n, agent.state_dim), "belief": belief}, [n])
    losses, imagined = trainer.actor_loss(start)
    assert imagined.shape[-1] == cfg.env.max_steps
    # dynamics backpropagation: the gradient flows through the model into the actor, and updates the actor only
    losses["loss_actor"].backward()
    assert all(p.grad is not None for p in agent.actor_net.parameters())
    for part in (agent.prior, agent.reward_head, agent.continue_head, agent.slow_value):
        assert all(p.grad is None for p in part.parameters())
    carried = imagined.get(("next", "belief"))[..., -g:]
    assert torch.equal(carried, belief[:, None, -g:].expand_as(carried)), "the goal embedding changed in imagination"
    # two goals, same latent: different actions (the actor reads the goal)
    other = belief.clone()
    other[:, -g:] += 1.0
    a = agent.actor(TensorDict({"state": start["state"], "belief": belief}, [n]))["action"]
    b = agent.actor(TensorDict({"state": start["state"], "belief": other}, [n]))["action"]
    assert not torch.allclose(a, b)
    env.close()


@pytest.mark.parametrize("extra, message", [
    (["dreamer.updates=0"], "dreamer.updates: expected a positive integer"),
    (["dreamer.image_size=18"], "must divide by"),
    (["dreamer.imagination_horizon=0"], "dreamer.imagination_horizon"),
    (["collect.scripted.trajectories=2"], "collect.scripted.trajectories > 0 is the model-based recipes'"),
])
def test_bad_dreamer_settings_stop_before_any_work(tmp_path, extra, message):
    with pytest.raises(SystemExit, match=message):
        dreamer_v2.main(_cfg(tmp_path, extra))
    assert not (tmp_path / "checkpoint.pt").exists()

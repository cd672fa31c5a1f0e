"""The PPO and NeRF-RL baseline recipes on SyntheticPoke: every stage, DeformNet's budget, resume, one fixed goal,
bad input."""
import json

import pytest
import torch
from hydra import compose, initialize_config_module
from test_recipe import TINY

from deformnet_recipes.ppo import ppo
from deformnet_rl.checkpoint import load_checkpoint

PPO_TINY = [*TINY, "collect.rounds=0", "ppo.frames_per_batch=6", "ppo.minibatch_size=4", "ppo.epochs=2",
            "ppo.embedding_dim=16", "ppo.hidden_dim=32", "evaluation.video=false"]


def _cfg(tmp_path, extra=()):
    with initialize_config_module(config_module="deformnet_recipes.ppo", version_base="1.3"):
        return compose(config_name="ppo", overrides=[*PPO_TINY, f"output_dir={tmp_path}", *extra])


def test_ppo_trains_on_deformnets_budget_and_is_scored_beside_no_op_and_random(tmp_path):
    cfg = _cfg(tmp_path, ["collect.random_trajectories=4", "collect.rounds=1", "collect.trajectories_per_round=2"])
    assert ppo.ppo_budget(cfg) == (4 + 1 * 2) * cfg.env.max_steps  # DeformNet's random + MPC trajectories
    results = ppo.main(cfg)
    assert list(results) == ["PPO", "No-op", "Random"]
    payload = json.loads((tmp_path / "metrics.json").read_text())
    assert payload["stages"]["ppo"]["frames"] == 18 and payload["stages"]["ppo"]["budget"] == 18
    assert payload["stages"]["ppo"]["updates"] == 3 * 2 * 2  # 3 batches of 6 frames x 2 epochs x 2 minibatches
    for name in ("PPO", "No-op", "Random"):
        assert len(payload["methods"][name]["episodes"]) == cfg.evaluation.episodes
    assert "| PPO |" in (tmp_path / "metrics.md").read_text()
    # resume=true on a finished run trains no further frame
    before = load_checkpoint(tmp_path / "checkpoint.pt")["progress"]
    ppo.main(_cfg(tmp_path, ["collect.random_trajectories=4", "collect.rounds=1", "collect.trajectories_per_round=2",
                             "resume=true"]))
    assert load_checkpoint(tmp_path / "checkpoint.pt")["progress"] == before


def test_ppo_on_one_fixed_goal(tmp_path):
    cfg = _cfg(tmp_path, ["ppo.fixed_goal=left", "evaluation.episodes=1", "evaluation.compare_random=false"])
    results = ppo.main(cfg)
    assert list(results) == ["PPO", "No-op"]


@pytest.mark.parametrize("extra, message", [
    (["ppo.epochs=0"], "ppo.epochs: expected a positive integer"),
    (["ppo.total_frames=2"], "less than one episode"),
    (["ppo.fixed_goal=nowhere"], "goal_split: expected 'train', 'test', 'all' or one of the goals"),
    (["collect.scripted.trajectories=2"], "collect.scripted.trajectories > 0 is the model-based recipes'"),
])
def test_bad_ppo_settings_stop_before_training(tmp_path, extra, message):
    with pytest.raises(SystemExit, match=message):
        ppo.main(_cfg(tmp_path, extra))
    assert not (tmp_path / "checkpoint.pt").exists()


def _nerf_rl_cfg(tmp_path, extra=()):
    with initialize_config_module(config_module="deformnet_recipes.nerf_rl", version_base="1.3"):
        return compose(config_name="nerf_rl", overrides=[*PPO_TINY, f"output_dir={tmp_path}", "ppo.total_frames=12",
                                                         *extra])


def test_nerf_rl_trains_its_image_encoder_with_the_nerf_then_ppo_on_the_frozen_latent(tmp_path):
    from deformnet_recipes.nerf_rl import nerf_rl

    cfg = _nerf_rl_cfg(tmp_path)
    results = nerf_rl.main(cfg)
    assert list(results) == ["NeRF-RL", "No-op", "Random"]
    info = json.loads((tmp_path / "metrics.json").read_text())["stages"]["nerf_rl"]
    steps = cfg.env.max_steps
    assert info["random_frames"] == cfg.collect.random_trajectories * steps and info["frames"] == 12
    assert info["env_steps"] == info["random_frames"] + 12  # what it used in all, reported
    assert info["nerf_updates"] == (cfg.collect.rounds + 1) * cfg.representation.updates
    encoder = load_checkpoint(tmp_path / "encoder.pt")["encoder"]
    actor = load_checkpoint(tmp_path / "checkpoint.pt")["actor"]
    frozen = {k.split("encoder.", 1)[1]: v for k, v in actor.items() if ".encoder." in k}
    assert frozen.keys() == encoder.keys()
    assert all(torch.equal(frozen[k], encoder[k]) for k in encoder), "PPO changed the frozen encoder"
    # resume=true: the finished encoder is reused, no NeRF update or PPO frame is repeated
    again = nerf_rl.main(_nerf_rl_cfg(tmp_path, ["resume=true"]))
    assert list(again) == ["NeRF-RL", "No-op", "Random"]
    assert load_checkpoint(tmp_path / "checkpoint.pt")["progress"]["frames"] == 12


def test_nerf_rl_refuses_deformnets_cd_alignment_before_any_work(tmp_path):
    from deformnet_recipes.nerf_rl import nerf_rl

    cfg = _nerf_rl_cfg(tmp_path)
    cfg.representation.cd_alignment.weight = 0.001
    with pytest.raises(SystemExit, match=r"nerf_rl: representation.cd_alignment.weight > 0 is DeformNet's option"):
        nerf_rl.main(cfg)
    assert not any(tmp_path.iterdir())

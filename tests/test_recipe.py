"""The recipe end to end on the analytic SyntheticPoke task: all stages, kill and resume, bad checkpoints."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf
from script_runner import run_script
from torchrl.envs import Transform

from deformnet_recipes.deformnet import deformnet
from deformnet_recipes.deformnet.rungs import heldout_states
from deformnet_rl.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "task=synthetic_poke",
    "logger.backend=csv",
    "collect.random_trajectories=3",
    "collect.rounds=1",
    "collect.trajectories_per_round=1",
    "representation.updates=6",
    "representation.batch_size=2",
    "representation.num_rays=64",
    "representation.num_samples=8",
    "representation.nerf_hidden_dim=32",
    "representation.nerf_layers=2",
    "representation.deformation_dim=16",
    "representation.appearance_dim=8",
    "dynamics.updates=6",
    "train_block=3",
    "dynamics.batch_size=2",
    "dynamics.sequence_length=2",
    "dynamics.belief_dim=16",
    "dynamics.hidden_dim=16",
    "dynamics.num_categoricals=4",
    "dynamics.num_classes=4",
    "planning.num_candidates=8",
    "planning.top_k=2",
    "planning.optim_steps=2",
    "evaluation.episodes=2",
    "diagnostics.trajectories=2",
]


def _cfg(tmp_path, extra=()):
    with initialize_config_module(config_module="deformnet_recipes.deformnet", version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, f"output_dir={tmp_path}", *extra])


def test_short_random_trajectories_and_rotation_augmentation_errors(tmp_path):
    from deformnet_rl.checkpoint import load_checkpoint as load

    cfg = _cfg(tmp_path, ["collect.random_steps=2", "collect.rounds=0", "evaluation.episodes=1",
                          "evaluation.compare_random=false", "evaluation.compare_oracle=false",
                          "diagnostics.enabled=false"])
    deformnet.main(cfg)
    state = load(tmp_path / "checkpoint.pt")
    assert state["progress"]["collected"] == 3 and state["buffer_len"] == 3 * 2  # 3 trajectories of 2 steps
    # SyntheticPoke's scene has no quarter-turn symmetry: asking for the augmentation stops before any run
    with pytest.raises(SystemExit, match=r"collect.rotation_augmentation: task 'synthetic_poke' declares no "
                                         r"rotation symmetry; tasks that do: \['pinch', 'push', 'pile'\]"):
        deformnet.main(_cfg(tmp_path / "rot", ["collect.rotation_augmentation=true"]))
    assert not (tmp_path / "rot" / "checkpoint.pt").exists()


def test_scripted_trajectories_replay_the_train_goals_scripts_after_the_random_ones(tmp_path):
    """collect.scripted: after the random trajectories, one per train goal in turn (noise 0: exactly its script,
    then random actions); the test goals' scripts never; a bad noise stops before any work."""
    from tensordict import TensorDict

    from deformnet_envs.synthetic_poke import SyntheticPokeEnv

    cfg = _cfg(tmp_path, ["collect.random_trajectories=2", "collect.scripted.trajectories=5",
                          "collect.scripted.noise=0.0", "collect.rounds=0", "evaluation.episodes=1",
                          "evaluation.compare_random=false", "evaluation.compare_oracle=false",
                          "diagnostics.enabled=false"])
    deformnet.main(cfg)
    steps = cfg.env.max_steps
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["progress"]["collected"] == 7 and state["buffer_len"] == 7 * steps
    stored = TensorDict.load_memmap(tmp_path / "buffer" / "storage")[: 7 * steps]
    poke = SyntheticPokeEnv()
    scripts, train = poke.goal_scripts(), poke.split_goal_names("train")
    # every episode start of the scripted rows replays the next train goal's script, in turn (an episode that
    # succeeds early starts the next one inside its row)
    actions, starts = stored["action"][2 * steps:], stored["is_init"][2 * steps:].reshape(-1).nonzero().flatten()
    assert len(starts) >= 5 and starts[0] == 0
    for episode, start in enumerate(starts.tolist()):
        script = torch.tensor(scripts[train[episode % len(train)]], dtype=actions.dtype)
        n = min(len(script), len(actions) - start)
        assert torch.allclose(actions[start:start + n], script[:n]), episode
    test_firsts = torch.tensor([scripts[name][0] for name in scripts if name not in train])
    assert torch.cdist(stored["action"], test_firsts).min() > 1e-3
    with pytest.raises(SystemExit, match=r"collect.scripted.noise: expected a finite number >= 0, got -0.5"):
        deformnet.main(_cfg(tmp_path / "bad", ["collect.scripted.trajectories=1", "collect.scripted.noise=-0.5"]))
    assert not (tmp_path / "bad" / "checkpoint.pt").exists()


def _assert_one_trajectory_per_row(stored, n: int, steps: int) -> None:
    """``n`` collected trajectories of ``steps`` frames, one per row: ids count up from 0 and no id is in two
    rows (slices never join two trajectories). An episode that ends early (SyntheticPoke's success, which a
    lucky first poke can reach) starts a new id inside its row, and only right after a done frame."""
    ids = stored["collector", "traj_ids"].reshape(n, steps)
    done = stored["next", "done"].reshape(n, steps)
    assert ids[0, 0] == 0 and (ids.flatten().diff() >= 0).all() and (ids[1:, 0] > ids[:-1, -1]).all()
    assert ((ids[:, 1:] != ids[:, :-1]) <= done[:, :-1]).all()


def test_two_collector_workers_store_every_trajectory_once(tmp_path):
    """collect.workers=2: TorchRL's multi-process collector, random and MPC trajectories; an odd count
    leaves no extra trajectory in the buffer, ids never collide, workers draw different trajectories."""
    from tensordict import TensorDict

    cfg = _cfg(tmp_path, ["collect.workers=2", "collect.random_trajectories=3", "collect.trajectories_per_round=3",
                          "evaluation.episodes=1", "evaluation.compare_random=false",
                          "evaluation.compare_oracle=false", "diagnostics.enabled=false"])
    deformnet.main(cfg)
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    steps = cfg.env.max_steps
    assert state["progress"]["collected"] == 6 and state["buffer_len"] == 6 * steps
    stored = TensorDict.load_memmap(tmp_path / "buffer" / "storage")[: 6 * steps]
    _assert_one_trajectory_per_row(stored, 6, steps)
    first = stored["action"].reshape(6, steps, -1)[:, 0]
    assert torch.cdist(first, first).add(torch.eye(6)).min() > 1e-4  # no two trajectories alike


def test_nerf_dy_recipe_runs_every_stage(tmp_path):
    """The NeRF-dy recipe (dynamics.model=ensemble, here K=2 MLPs): training, the MPC round, diagnostics,
    evaluation and evaluate-from-checkpoint all go through DeformNet's pipeline."""
    from deformnet_recipes.deformnet.deformnet_utils import method_label
    from deformnet_recipes.nerf_dy import nerf_dy

    extra = ["dynamics.ensemble.members=2", "dynamics.ensemble.hidden_dim=16", "dynamics.ensemble.depth=1",
             "dynamics.action_frequencies=2"]
    with initialize_config_module(config_module="deformnet_recipes.nerf_dy", version_base="1.3"):
        default = compose(config_name="nerf_dy", overrides=["task=synthetic_poke"])
        cfg = compose(config_name="nerf_dy", overrides=[*TINY, f"output_dir={tmp_path}", *extra])
    # the recipe's own config: DeformNet's with NeRF-dy's single MLP
    assert default.dynamics.model == "ensemble" and method_label(default) == "NeRF-dy"
    assert default.collect.random_trajectories == 1500  # the task file applies as in DeformNet's recipe
    results = nerf_dy.main(cfg)
    label = "NeRF-dy (ensemble of 2)"
    assert list(results) == [label, "No-op", "Random", "Oracle (iCEM on the true simulator)"]
    assert results[label]["summary"]["chamfer_distance"]["n"] == 2
    payload = json.loads((tmp_path / "metrics.json").read_text())
    for r in payload["diagnostics"]:
        for key in ("rssm/rssm_error_k1", "rssm/copy_error_k1", "reward/spearman_train", "planner/cost_test"):
            assert key in r and r[key] == r[key], key
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["progress"]["collected"] == 4 and state["progress"]["dyn_updates"] == 12
    assert any(k.startswith("net.") for k in state["world_model"])  # the ensemble's weights, not an RSSM's
    from deformnet_recipes.deformnet.evaluation import evaluate_checkpoint

    again = evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), ["evaluation.episodes=1",
                                                                 "evaluation.compare_oracle=false"])
    assert list(again) == [label, "No-op", "Random"]


def test_recipe_runs_every_stage_and_writes_the_results_table(tmp_path):
    results = deformnet.main(_cfg(tmp_path))
    # the method, its baseline, the others (the oracle: synthetic_poke has a cheap true model)
    assert list(results) == ["DeformNet", "No-op", "Random", "Oracle (iCEM on the true simulator)"]
    payload = json.loads((tmp_path / "metrics.json").read_text())
    assert list(payload["methods"]) == ["DeformNet", "No-op", "Random", "Oracle (iCEM on the true simulator)"]
    for method in ("DeformNet", "No-op", "Random"):
        summary = payload["methods"][method]["summary"]
        assert summary["chamfer_distance"]["n"] == 2
        assert 0.0 < summary["chamfer_distance"]["mean"] < 10.0  # cm (x100), a 6 cm slab
        assert len(payload["methods"][method]["episodes"]) == 2
    noop = payload["methods"]["No-op"]["episodes"]
    for i, episode in enumerate(payload["methods"]["DeformNet"]["episodes"]):
        # the No-op row of an episode is its start state, the same for every method of that seed
        assert noop[i]["chamfer_distance"] == episode["start_chamfer_distance"]
        assert noop[i]["steps"] == 0 and noop[i]["actions"] == []
        # the trace starts at the start state and ends at the final state, one entry per step taken
        trace = episode["per_step"]["chamfer_distance"]
        assert len(trace) == episode["steps"] + 1
        assert trace[0] == episode["start_chamfer_distance"] and trace[-1] == episode["chamfer_distance"]
        assert noop[i]["per_step"]["chamfer_distance"] == [episode["start_chamfer_distance"]]
        # the stop gate is on by default: a gain per decision, the last one the stop if it stopped
        assert len(episode["predicted_gain"]) == episode["steps"] + episode["stopped"]
        assert episode["stopped"] == (episode["predicted_gain"][-1] <= 0.0)
        assert abs(payload["methods"]["Random"]["episodes"][i]["start_soft_iou"] - episode["start_soft_iou"]) < 1e-6
    for method in ("DeformNet", "Random", "Oracle (iCEM on the true simulator)"):
        reduction = payload["methods"][method]["reduction"]
        assert reduction["n"] == 2 and reduction["cost_metric"] == "chamfer_distance"
        assert reduction["low"] <= reduction["mean"] <= reduction["high"]
    assert payload["methods"]["No-op"]["reduction"]["mean"] == 0.0
    table = (tmp_path / "metrics.md").read_text()
    assert "| DeformNet |" in table and "| Random |" in table and "CD (x100)" in table
    assert "| No-op |" in table and "removed of No-op cost (CD)" in table
    assert "2 episodes, seed 1000" in table
    # and the cost after each of the 3 steps, as a ratio to the No-op cost, one row per acting method
    assert "| method | CD / No-op after step 1 | 2 | 3 |" in table
    assert "| DeformNet | " in table.split("after each step")[1] and "| No-op |" not in table.split("after each step")[1]
    assert (tmp_path / "cost_by_step.png").stat().st_size > 5_000
    stages = {"collect_random", "representation", "dynamics", "relabel_pool", "collect_mpc", "evaluate", "diagnostics"}
    assert set(payload["stages"]["seconds"]) == stages and set(payload["stages"]["peak_rss_mb"]) == stages
    # one entry of learning diagnostics per training round, each rung against its baseline
    rounds = payload["diagnostics"]
    assert len(rounds) == 2
    for key in ("nerf/object_psnr", "nerf/object_psnr_background", "nerf/mask_iou", "encoder/embedding_cd_spearman",
                "rssm/rssm_error_k1", "rssm/copy_error_k1", "reward/spearman_train", "reward/spearman_test",
                "encoder/goal_spearman_within_goal_train", "encoder/goal_spearman_test",
                "planner/cost_train", "planner/noop_cost_test", "imagined/distance_gain_spearman_train",
                "imagined/reward_gain_spearman_test", "imagined/distance_gain_spearman_k1_observed_train"):
        assert all(key in r and r[key] == r[key] for r in rounds), key
    assert (tmp_path / "diagnostics.png").stat().st_size > 10_000
    assert all(v > 0 for v in payload["stages"]["peak_rss_mb"].values())
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["progress"]["round"] == 2
    assert state["progress"]["collected"] == 4  # 3 random + 1 MPC trajectory
    assert state["buffer_len"] == 4 * 3  # every trajectory runs max_steps = 3 frames
    assert (tmp_path / "episode_deformnet.png").exists() and (tmp_path / "episode_deformnet.gif").exists()
    assert (tmp_path / "model_round0.png").exists() and (tmp_path / "model_round1.png").exists()
    # deformnet-rl evaluate checkpoint=... re-runs the evaluation from the checkpoint's config
    from deformnet_recipes.deformnet.evaluation import evaluate_checkpoint

    again = evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), ["evaluation.episodes=1"])
    assert again["DeformNet"]["summary"]["chamfer_distance"]["n"] == 1
    # each episode is reseeded whole (deformnet_rl.seeding.reseed_episode): the run's first episode again, to the
    # bit, from the checkpoint, though the run's fusion transform and planner drew from their generators before it
    for method in ("DeformNet", "Random"):
        ran, replayed = payload["methods"][method]["episodes"][0], again[method]["episodes"][0]
        assert replayed["actions"] == ran["actions"] and replayed["per_step"] == ran["per_step"], method
    assert (tmp_path / "evaluate" / "metrics.md").exists()
    # a second evaluation goes to its own folder: nothing already written is lost
    first = (tmp_path / "evaluate" / "metrics.json").read_text()
    evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), ["evaluation.episodes=1", "planning.seed=5",
                                                          "planning.stop_margin=-inf"])
    assert (tmp_path / "evaluate" / "metrics.json").read_text() == first
    assert "planning.seed=5" in (tmp_path / "evaluate_2" / "overrides.yaml").read_text()
    # the gate open (-inf): the model's gain logged at every step, none stopped
    opened = json.loads((tmp_path / "evaluate_2" / "metrics.json").read_text())["methods"]["DeformNet"]
    (logged,) = opened["episodes"]
    assert len(logged["predicted_gain"]) == logged["steps"] >= 1 and logged["stopped"] is False
    # the gate's entry: its margin, and the model's one-step error norm of the last diagnostics round
    # (what planning.stop_margin=auto resolves to): sqrt(E * rssm_error_k1), E = the 16-d deformation latent
    norm = (16 * rounds[-1]["rssm/rssm_error_k1"]) ** 0.5
    assert opened["gate"]["stop_margin"] == float("-inf") and opened["gate"]["stop_check"] is False
    assert opened["gate"]["one_step_error_norm"] == pytest.approx(norm)
    assert (f"DeformNet's stop gate: open (margin -inf): the predicted gain logged at every step, no episode "
            f"stopped; one-step error norm {norm:.3g}") in (tmp_path / "evaluate_2" / "metrics.md").read_text()
    assert payload["methods"]["DeformNet"]["gate"]["stop_margin"] == 0.0  # the run's own evaluation: the default
    evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), ["evaluation.episodes=2", "planning.stop_margin=auto",
                                                          "evaluation.compare_random=false"])
    auto = json.loads((tmp_path / "evaluate_3" / "metrics.json").read_text())["methods"]["DeformNet"]
    assert auto["gate"]["stop_margin"] == pytest.approx(norm)
    assert (f"DeformNet's stop gate: margin {norm:.3g} (auto: the model's one-step error norm)"
            in (tmp_path / "evaluate_3" / "metrics.md").read_text())
    for episode in auto["episodes"]:  # it stops exactly where the gain is within the model's error
        assert [g <= norm for g in episode["predicted_gain"]] == [False] * episode["steps"] + [True] * episode["stopped"]
    assert payload["methods"]["DeformNet"]["objective"] == "embedding_distance"  # the default, as named
    # planning.objective=auto: the head that ranked the held-out states against the train goals better, last round
    evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), ["evaluation.episodes=1", "planning.objective=auto",
                                                          "evaluation.compare_random=false"])
    chosen = json.loads((tmp_path / "evaluate_4" / "metrics.json").read_text())["methods"]["DeformNet"]["objective"]
    heads = (rounds[-1]["reward/spearman_within_goal_train"], rounds[-1]["encoder/goal_spearman_within_goal_train"])
    assert chosen == ("sum" if heads[0] > heads[1] else "embedding_distance")
    assert f"DeformNet's objective: {chosen} (planning.objective=auto" in (tmp_path / "evaluate_4" / "metrics.md").read_text()
    replay = run_script([sys.executable, "scripts/stop_gate.py", str(tmp_path / "evaluate_2" / "metrics.json"),
                         "--margin", "auto"])
    assert replay.returncode == 0, replay.stderr
    assert f"gate {norm:.3g}:" in replay.stdout
    assert (tmp_path / "evaluate_2" / "metrics.md").exists()
    # output_dir=DIR: the evaluation goes there; a folder that holds one already is refused, and left as it was
    evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), ["evaluation.episodes=1", "evaluation.compare_random=false",
                                                          f"output_dir={tmp_path / 'mine'}"])
    mine = (tmp_path / "mine" / "metrics.json").read_text()
    assert not (tmp_path / "evaluate_5").exists()
    with pytest.raises(ValueError, match=r"output_dir=.*mine: it already holds an evaluation \(metrics.json\)"):
        evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), ["evaluation.episodes=1", f"output_dir={tmp_path / 'mine'}"])
    assert (tmp_path / "mine" / "metrics.json").read_text() == mine
    with pytest.raises(ValueError, match="unknown config key 'evaluation.episods'"):
        evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), ["evaluation.episods=1"])
    with pytest.raises(ValueError, match=r"evaluation.goal_split: expected one of .*got 'tset'"):
        evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), ["evaluation.goal_split=tset"])
    with pytest.raises(ValueError, match="task='pinch'.*trained on task 'synthetic_poke'"):
        evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), ["task=pinch"])


def test_recipe_resumes_after_sigkill_without_losing_or_repeating_work(tmp_path):
    overrides = [*TINY, f"output_dir={tmp_path}", "representation.updates=40", "dynamics.updates=40",
                 "train_block=5", "evaluation.episodes=1", "collect.rounds=0", "checkpoint_every=0"]
    cmd = [sys.executable, "-m", "deformnet_recipes.cli", "train", *overrides]
    env = {**os.environ, "HYDRA_FULL_ERROR": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    ckpt = tmp_path / "checkpoint.pt"
    deadline = time.time() + 300
    killed_at = None
    while time.time() < deadline and proc.poll() is None:
        if ckpt.exists():
            try:
                progress = load_checkpoint(ckpt)["progress"]
            except Exception:  # noqa: BLE001 - being replaced right now; the next poll reads it
                progress = {}
            if progress.get("rep_updates", 0) >= 5:  # in the middle of training
                proc.send_signal(signal.SIGKILL)
                killed_at = progress
                break
        time.sleep(0.2)
    proc.wait(timeout=60)
    assert killed_at is not None, "the run finished or stalled before it could be killed mid-training"
    assert not (tmp_path / "metrics.json").exists()
    done = subprocess.run([*cmd, "resume=true"], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "resumed from" in done.stdout
    state = load_checkpoint(ckpt)
    assert state["progress"]["rep_updates"] == 40 and state["progress"]["dyn_updates"] == 40
    assert state["progress"]["collected"] == 3 and state["buffer_len"] == 9  # no trajectory collected twice
    assert (tmp_path / "metrics.json").exists()


def test_resume_restores_buffer_metadata_cut_short_by_a_kill(tmp_path, capsys):
    deformnet.main(_cfg(tmp_path, ["collect.rounds=0", "evaluation.episodes=1"]))
    meta = tmp_path / "buffer" / "storage" / "meta.json"
    meta.write_text("")  # what a SIGKILL during the buffer's dumps leaves
    deformnet.main(_cfg(tmp_path, ["collect.rounds=0", "evaluation.episodes=1", "resume=true"]))
    assert "restored it from the checkpoint" in capsys.readouterr().out
    assert meta.read_text() and load_checkpoint(tmp_path / "checkpoint.pt")["buffer_len"] == 9


def test_resume_from_a_corrupt_checkpoint_names_it_and_keeps_the_previous(tmp_path):
    cfg = _cfg(tmp_path, ["collect.rounds=0", "evaluation.episodes=1"])
    deformnet.main(cfg)
    ckpt = tmp_path / "checkpoint.pt"
    prev = tmp_path / "checkpoint.pt.prev"
    assert prev.exists()
    prev_bytes = prev.read_bytes()
    ckpt.write_bytes(ckpt.read_bytes()[:1000])
    with pytest.raises(SystemExit, match=r"corrupt.*checkpoint\.pt\.prev is intact"):
        deformnet.main(_cfg(tmp_path, ["collect.rounds=0", "evaluation.episodes=1", "resume=true"]))
    assert prev.read_bytes() == prev_bytes
    assert load_checkpoint(prev)["progress"]["round"] >= 0


def test_recipe_rejects_unknown_keys_before_doing_any_work(tmp_path):
    cfg = _cfg(tmp_path, ["+planning.horizn=3"])
    with pytest.raises(SystemExit, match="unknown config key"):
        deformnet.main(cfg)
    assert not (tmp_path / "checkpoint.pt").exists()


@pytest.mark.parametrize("argv, expected", [
    (["train", "+planning.horizn=3"], "unknown config key"),
    (["train", "planning.horizn=3"], "planning.horizn"),
    (["train", "task=pnich"], "no such task"),
    (["evaluate", "checkpoint=CORRUPT"], "corrupt or truncated"),
    (["evaluate", "checkpoint=MISSING"], "does not exist"),
])
def test_cli_errors_are_one_line_with_a_failing_status(tmp_path, argv, expected):
    corrupt = tmp_path / "checkpoint.pt"
    corrupt.write_bytes(b"not a checkpoint at all")
    argv = [a.replace("CORRUPT", str(corrupt)).replace("MISSING", str(tmp_path / "nope.pt")) for a in argv]
    env = {**os.environ, "WANDB_MODE": "disabled"}
    done = subprocess.run([sys.executable, "-m", "deformnet_recipes.cli", *argv, f"output_dir={tmp_path}/run"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode != 0
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    assert expected in lines[0] and "Traceback" not in done.stderr and "weights_only" not in done.stderr


def test_train_imports_genesis_first_only_for_a_genesis_task():
    """The CLI imports Genesis before the recipe (whose torchrl and hydra would slow its import) for a Genesis task
    only, and checks the overrides before either."""
    code = ("import sys; from deformnet_recipes.cli import _import_genesis_first as f, _override_problem as p; "
            "print(p(['task=poke', '+planning.horizn=3']) is not None, 'torchrl' in sys.modules, "
            "f(['task=synthetic_poke']), f(['task=pinch', 'env.backend=maniskill2']), 'genesis' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.stdout.split() == ["True", "False", "False", "False", "False"], done.stderr


def test_the_startup_benchmark_names_an_unknown_task_and_count_before_starting_a_process():
    for args, expected in ((["--task", "Nope"], "--task: expected one of the Genesis tasks"),
                           (["--repeats", "0"], "--repeats: expected a positive count, got 0")):
        done = run_script([sys.executable, "benchmarks/startup.py", *args])
        assert done.returncode == 2 and expected in done.stderr, done.stderr


@pytest.mark.genesis
def test_train_imports_genesis_before_torchrl_for_the_default_task():
    from deformnet_envs.backends.genesis import genesis_available

    ok, why = genesis_available()
    if not ok:
        pytest.skip(f"genesis unavailable: {why}")
    code = ("import sys; from deformnet_recipes.cli import _import_genesis_first as f; "
            "print(f(['preset=cpu']), 'genesis' in sys.modules, 'torchrl' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.stdout.split()[-3:] == ["True", "True", "False"], done.stderr


def test_compare_methods_refuses_methods_that_started_an_episode_from_different_states():
    from deformnet_recipes.deformnet.deformnet_utils import ENV_METRICS
    from deformnet_recipes.deformnet.evaluation import check_same_start_states, noop_episodes

    start = {f"start_{name}": 0.01 for name in ENV_METRICS} | {"start_success": False}
    episodes = [{**start, "chamfer_distance": 0.005}, {**start, "chamfer_distance": 0.002}]
    moved = [dict(episodes[0]), {**episodes[1], "start_soft_iou": 0.02}]
    check_same_start_states({"A": {"episodes": episodes}, "B": {"episodes": [dict(e) for e in episodes]}})
    with pytest.raises(RuntimeError, match="episode 1: start_soft_iou is 0.01 for A but 0.02 for B"):
        check_same_start_states({"A": {"episodes": episodes}, "B": {"episodes": moved}})
    assert noop_episodes(episodes)[0]["chamfer_distance"] == 0.01 and noop_episodes(episodes)[0]["steps"] == 0


@pytest.mark.slow  # 756 s in session 57's CI (beside other runs), a quarter of the suite: -m slow runs it
def test_ray_backend_collects_on_a_local_ray_instance(tmp_path):
    """collect.backend=ray: TorchRL's RayCollector with 2 workers on a local Ray instance, random and MPC
    trajectories, the same bookkeeping as the local backend (every trajectory once, ids 0..n-1)."""
    pytest.importorskip("ray", reason="pip install -e '.[ray]' (make setup installs it)")
    import ray
    from tensordict import TensorDict

    cfg = _cfg(tmp_path, ["collect.backend=ray", "collect.workers=2", "collect.random_trajectories=3",
                          "collect.trajectories_per_round=2", "collect.ray.memory_gb=0.5", "evaluation.episodes=1",
                          "evaluation.compare_random=false", "evaluation.compare_oracle=false",
                          "diagnostics.enabled=false"])
    try:
        deformnet.main(cfg)
    finally:
        ray.shutdown()
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    steps = cfg.env.max_steps
    assert state["progress"]["collected"] == 5 and state["buffer_len"] == 5 * steps
    stored = TensorDict.load_memmap(tmp_path / "buffer" / "storage")[: 5 * steps]
    _assert_one_trajectory_per_row(stored, 5, steps)
    first = stored["action"].reshape(5, steps, -1)[:, 0]
    assert torch.cdist(first, first).add(torch.eye(5)).min() > 1e-4  # the workers drew different trajectories


class _DieAtStep(Transform):
    """Kills the worker process at its ``n``-th step (a crashed simulator, an OOM kill)."""

    def __init__(self, n: int):
        super().__init__()
        self.n, self.steps = n, 0

    def _step(self, tensordict, next_tensordict):
        self.steps += 1
        if self.steps == self.n:
            os._exit(3)
        return next_tensordict


def _dying_worker_env(cfg, n):
    from deformnet_recipes.deformnet.deformnet_utils import make_worker_env

    env = make_worker_env(cfg)
    env.append_transform(_DieAtStep(n))
    return env


def test_a_worker_that_dies_mid_collection_is_an_error_and_what_was_stored_is_checkpointed(tmp_path):
    import functools

    from deformnet_recipes.deformnet.deformnet import CollectionError, Periodic, collect
    from deformnet_recipes.deformnet.deformnet_utils import make_replay_buffer

    cfg = _cfg(tmp_path, ["collect.workers=2"])
    sequences, _ = make_replay_buffer(cfg, tmp_path)
    progress = {"collected": 0, "next_traj_id": 0}
    saves = []
    steps = cfg.env.max_steps
    with pytest.raises(CollectionError, match=r"a collection worker failed \(.*exit code 3.*resume=true"):
        collect(None, None, 8, steps, sequences, 16, progress, "collect", Periodic(lambda: saves.append(1), 1e9),
                parallel=(2, functools.partial(_dying_worker_env, cfg, 2 * steps + 1), None, 0, cfg))
    assert saves, "nothing was checkpointed before the error"
    assert 0 < progress["collected"] < 8 and len(sequences) == progress["collected"] * steps  # whole trajectories


def test_evaluation_cycles_the_splits_goals_and_pairs_every_method_on_them(tmp_path):
    """evaluation.goal_order=cycle: episode i starts on goal i mod G of the split (drawn goals at the recipe's
    seeds put nearly every episode on one goal); every policy gets the same goal and start at each seed."""
    from deformnet_recipes.deformnet.deformnet_utils import episode_options, make_env, unwrapped_env
    from deformnet_recipes.deformnet.evaluation import evaluate_policy

    cfg = _cfg(tmp_path)
    env = make_env(cfg, goal_split="test")
    raw = unwrapped_env(env)
    names = raw.split_goal_names("test")
    options = episode_options(cfg, env, "test")
    assert options == [{"goal": name} for name in names] and len(names) == 2
    start = {name: raw.goal_cost(raw._initial, name) for name in names}
    assert abs(start[names[0]] - start[names[1]]) > 1e-6  # the two goals are told apart by their No-op cost
    for policy in (None, None):  # twice: the same goals again
        rows, _ = evaluate_policy(env, policy, 5, 1, seed=1002, options=options)
        assert [r["start_chamfer_distance"] for r in rows] == pytest.approx(
            [start[names[i % 2]] for i in range(5)], abs=1e-6)
    drawn, _ = evaluate_policy(env, None, 5, 1, seed=1002)  # the env's own draw at these seeds: one goal only
    assert len({round(r["start_chamfer_distance"], 9) for r in drawn}) == 1
    assert episode_options(OmegaConf.merge(cfg, {"evaluation": {"goal_order": "drawn"}}), env, "test") is None
    for bad in ([], [("goal", names[0])]):
        with pytest.raises(ValueError, match="options: expected a non-empty list of reset-option dicts"):
            evaluate_policy(env, None, 1, 1, seed=0, options=bad)


def test_evaluation_ends_an_episode_where_the_policy_stops_and_keeps_the_random_rollout(tmp_path):
    from tensordict.nn import TensorDictModuleBase

    from deformnet_recipes.deformnet.deformnet_utils import ENV_METRICS, make_env
    from deformnet_recipes.deformnet.evaluation import evaluate_policy

    cfg = _cfg(tmp_path)
    env = make_env(cfg, goal_split="test")

    class StopAtSecondStep(TensorDictModuleBase):
        in_keys, out_keys = ["point_cloud"], ["action", "predicted_gain", "stop"]

        def __init__(self):
            super().__init__()
            self.calls = 0

        def forward(self, td):
            self.calls += 1
            td.set("action", env.action_spec.zero())
            td.set("predicted_gain", torch.tensor([1.0 - self.calls]))
            return td.set("stop", torch.tensor([self.calls == 3]))

    (row,), _ = evaluate_policy(env, StopAtSecondStep(), 1, 5, seed=3)
    assert row["steps"] == 2 and row["stopped"] and row["predicted_gain"] == [0.0, -1.0, -2.0]
    assert "predicted_gain_check" not in row

    class WithCheck(StopAtSecondStep):  # planning.stop_check: the other head's gain is logged beside it
        def forward(self, td):
            return super().forward(td).set("predicted_gain_check", torch.tensor([10.0 * self.calls]))

    (checked,), _ = evaluate_policy(env, WithCheck(), 1, 5, seed=3)
    assert checked["predicted_gain_check"] == [10.0, 20.0, 30.0] and checked["steps"] == 2
    for name in ENV_METRICS:  # the episode ends at the state its second step reached
        assert len(row["per_step"][name]) == 3 and row["per_step"][name][-1] == row[name]

    # a stop at the first decision: nothing acted, the episode is its start state
    class StopAtOnce(StopAtSecondStep):
        def forward(self, td):
            return super().forward(td).set("stop", torch.tensor([True]))

    (still,), (trajectory,) = evaluate_policy(env, StopAtOnce(), 1, 5, seed=3)
    assert still["steps"] == 0 and still["actions"] == [] and still["stopped"] and not still["unstable"]
    assert all(still[name] == still[f"start_{name}"] == still["per_step"][name][0] for name in ENV_METRICS)
    assert trajectory["views"].shape[0] == 1

    # no policy: the same random actions and metrics as TorchRL's rollout
    (random_row,), _ = evaluate_policy(env, None, 1, 3, seed=3)
    env.set_seed(3)
    torch.manual_seed(3)
    td = env.rollout(3, None, break_when_any_done=True, auto_reset=True)
    assert random_row["actions"] == td["action"].tolist() and "stopped" not in random_row
    assert random_row["chamfer_distance"] == float(td[-1]["next", "chamfer_distance"])


def test_the_stop_gate_with_the_ensemble_model_gates_its_policy(tmp_path):
    from deformnet_recipes.deformnet.deformnet_utils import (
        make_env,
        make_policy,
        make_representation,
        make_world_model,
    )
    from deformnet_rl.latent_dynamics import LatentMPCPolicy

    for overrides, margin, check in ((["planning.stop_margin=0.0", "planning.stop_check=true"], 0.0, True),
                                     (["planning.stop_margin=null", "planning.stop_check=false"], None, False)):
        cfg = _cfg(tmp_path, ["dynamics.model=ensemble", *overrides])
        env = make_env(cfg)
        encoder, _ = make_representation(cfg, env)
        policy = make_policy(cfg, encoder, make_world_model(cfg, encoder, env), env)
        assert isinstance(policy, LatentMPCPolicy) and (policy.stop_margin, policy.stop_check) == (margin, check)
    cfg = _cfg(tmp_path, ["dynamics.model=ensemble", "planning.stop_margin=auto"])
    with pytest.raises(ValueError, match="planning.stop_margin=auto needs the held-out one-step error"):
        make_policy(cfg, encoder, make_world_model(cfg, encoder, env), env)


@pytest.mark.parametrize("best_by, figure", [("embedding_cd", "encoder/embedding_cd_spearman"),
                                          ("goal_train", "encoder/goal_spearman_within_goal_train")])
def test_representation_rounds_best_returns_to_the_best_round_and_refits_the_dynamics(tmp_path, monkeypatch,
                                                                                      best_by, figure):
    """representation.rounds=best: round 2's encoder ranks the held-out states worse than round 1's (by the
    figure ``representation.best_by`` names), so the encoder and NeRF go back to round 1's weights and stay frozen,
    the dynamics train the round's updates once more on them, and round 2 is measured again."""
    real = deformnet.measure_rungs
    rhos = iter([0.5, 0.7, 0.6, 0.1])  # rounds 0, 1, 2, then round 2 measured again (frozen: not compared)

    def measure(*args, **kwargs):
        rung = real(*args, **kwargs)
        rung[figure] = next(rhos)
        return rung

    monkeypatch.setattr(deformnet, "measure_rungs", measure)
    cfg = _cfg(tmp_path, ["representation.rounds=best", f"representation.best_by={best_by}", "collect.rounds=2",
                          "evaluation.episodes=1", "evaluation.compare_random=false",
                          "evaluation.compare_oracle=false", "diagnostics.planner_episodes=0"])
    deformnet.main(cfg)
    assert next(rhos, None) is None  # measured four times
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    progress = state["progress"]
    assert progress["round"] == 3 and progress["rep_frozen_at"] == 1
    assert progress["rep_best"] == {"round": 1, "rho": 0.7, "rep_updates": 12}
    discarded = dict(progress["rep_discarded"])
    vs_best = discarded.pop("vs_best")
    assert discarded == {"round": 2, "rho": 0.6, "rep_updates": 18}
    assert progress["rep_updates"] == 12 and progress["dyn_updates"] == 3 * 6 + 6 and progress["dyn_refit"] == 6
    for name in ("encoder", "renderer"):  # the final model is round 1's representation
        for key, value in state["rep_best_state"][name].items():
            if key in ("embedding_loc", "embedding_scale"):
                continue  # the embedding's standardisation is re-fitted to the grown buffer, frozen or not
            assert torch.equal(state[name][key], value), (name, key)
    rounds = [r.get("representation/round") for r in state["diagnostics"]]
    assert rounds == [0.0, 1.0, 1.0]
    assert state["diagnostics"][2][f"{figure}_discarded"] == 0.6  # the compared figure of the discarded round
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert [r["representation/round"] for r in metrics["diagnostics"]] == [0.0, 1.0, 1.0]
    assert (tmp_path / "diagnostics.png").stat().st_size > 10_000  # with the discarded rho and "2 (1)" on its axis
    # each round after the first is compared with the best round on the same held-out states, with the noise
    diag = state["diagnostics"]
    assert "encoder/rho_minus_best" not in diag[0]
    if best_by != "embedding_cd":  # the paired interval is of the encoder rho only
        assert not any("rho_minus_best" in k for r in diag for k in r) and vs_best == {}
        return
    for r in diag[1:]:  # round 1 against round 0; round 2's (discarded) encoder against round 1's
        assert r["encoder/rho_minus_best_low"] <= r["encoder/rho_minus_best"] <= r["encoder/rho_minus_best_high"]
    assert vs_best["encoder/rho_minus_best"] == diag[2]["encoder/rho_minus_best"]
    script = Path(__file__).parents[1] / "scripts" / "compare_encoders.py"
    done = run_script([sys.executable, str(script), f"{tmp_path / 'checkpoint.pt'}:best",
                       str(tmp_path / "checkpoint.pt")])
    assert done.returncode == 0, done.stderr[-2000:]
    assert "rho A" in done.stdout and "B - A +0.000 [+0.000, +0.000]" in done.stdout  # round 1's encoder, twice
    for args, message in (([f"{tmp_path / 'checkpoint.pt'}:latest", str(tmp_path / "checkpoint.pt")],
                           "expected PATH or PATH:best"),
                          ([str(tmp_path / "checkpoint.pt"), str(tmp_path / "checkpoint.pt"), "--heldout",
                            str(tmp_path / "none.pt")], "no held-out trajectories at")):
        bad = run_script([sys.executable, str(script), *args])
        assert bad.returncode != 0 and message in bad.stderr and "Traceback" not in bad.stderr, bad.stderr[-500:]
    # a fresh held-out set from seeds the recipe never uses, then the same comparison on it
    collector = Path(__file__).parents[1] / "scripts" / "collect_heldout.py"
    fresh = tmp_path / "heldout_9000.pt"
    made = run_script([sys.executable, str(collector), str(tmp_path / "checkpoint.pt"), "--trajectories", "2",
                       "--seed", "9000", "--out", str(fresh)])
    assert made.returncode == 0, made.stderr[-2000:]
    assert "2 trajectories" in made.stdout and "seeds 9000..9001" in made.stdout
    recipe_states = heldout_states(torch.load(tmp_path / "heldout.pt", weights_only=False))[1]
    fresh_states = heldout_states(torch.load(fresh, weights_only=False))[1]
    assert fresh_states.shape == recipe_states.shape  # the tiny config's 2 trajectories, from other seeds
    assert not torch.equal(fresh_states, recipe_states)
    done = run_script([sys.executable, str(script), f"{tmp_path / 'checkpoint.pt'}:best",
                       str(tmp_path / "checkpoint.pt"), "--heldout", str(fresh)])
    assert done.returncode == 0 and f"{fresh_states.shape[0]} held-out states" in done.stdout, done.stderr[-2000:]
    again = run_script([sys.executable, str(collector), str(tmp_path / "checkpoint.pt"), "--out", str(fresh)])
    assert again.returncode != 0 and "exists" in again.stderr and "Traceback" not in again.stderr
    for args, message in ((["--trajectories", "0", "--out", str(tmp_path / "h0.pt")], "--trajectories must be >= 1"),
                          (["--out", str(tmp_path / "h1.pt")], "no checkpoint at")):
        target = str(tmp_path / "checkpoint.pt") if "must be" in message else str(tmp_path / "none.pt")
        bad = run_script([sys.executable, str(collector), target, *args])
        assert bad.returncode != 0 and message in bad.stderr and "Traceback" not in bad.stderr, bad.stderr[-500:]
    # the imagined rung of the saved model on a larger fresh set, with intervals over its 4 trajectories
    ranker = Path(__file__).parents[1] / "scripts" / "imagined_ranking.py"
    four, out = tmp_path / "heldout_4.pt", tmp_path / "imagined.json"
    made = run_script([sys.executable, str(collector), str(tmp_path / "checkpoint.pt"), "--trajectories", "4",
                       "--seed", "9100", "--out", str(four)])
    assert made.returncode == 0, made.stderr[-2000:]
    done = run_script([sys.executable, str(ranker), str(tmp_path / "checkpoint.pt"), "--heldout", str(four),
                       "--samples", "200", "--json", str(out)])
    assert done.returncode == 0, done.stderr[-2000:]
    assert "4 held-out trajectories" in done.stdout and "95% bootstrap over trajectories" in done.stdout
    assert "| test (" in done.stdout and "distance − reward, imagined" in done.stdout
    payload = json.loads(out.read_text())
    assert payload["trajectories"] == 4 and payload["samples"] == 200
    for split in ("train", "test"):
        d = payload[split]
        assert -1 <= d["reward_gain_spearman_low"] <= d["reward_gain_spearman_high"] <= 1
        assert d["pairs"] > 0 and d["goals"]
    # --dynamics ensemble: NeRF-dy's MLP ensemble trained on the run's embeddings and measured beside the run's model,
    # whose figures do not change; the trained ensemble is saved and reused
    command = [sys.executable, str(ranker), str(tmp_path / "checkpoint.pt"), "--heldout", str(four), "--samples", "0",
               "--dynamics", "ensemble", "--json", str(tmp_path / "imagined_ensemble.json")]
    for attempt in range(2):
        done = run_script(command)
        assert done.returncode == 0, done.stderr[-2000:]
        assert ("model 1/1 (ensemble)" in done.stderr) == (attempt == 0)
        assert "NeRF-dy's MLP ensemble on the run's embeddings: open-loop error / copying" in done.stdout
        both = json.loads((tmp_path / "imagined_ensemble.json").read_text())
        for split in ("train", "test"):
            assert both[split]["distance_gain_spearman"] == payload[split]["distance_gain_spearman"]
            assert -1 <= both["ensemble"][split]["distance_gain_spearman"] <= 1
        assert both["ensemble"]["dynamics"]["rssm_over_copy"] > 0
        assert "rssm_error_k0" in both["dynamics"] and "rssm_error_k0" not in both["ensemble"]["dynamics"]
        if attempt == 0:
            trained = both["ensemble"]
        assert both["ensemble"] == trained
    assert (tmp_path / "imagined_ranking" / "ensemble.pt").is_file()
    # the recipe's own 2 held-out trajectories: the figures, and why there is no interval
    small = run_script([sys.executable, str(ranker), str(tmp_path / "checkpoint.pt")])
    assert small.returncode == 0 and "intervals need at least 4" in small.stdout, small.stderr[-2000:]
    bad = run_script([sys.executable, str(ranker), str(tmp_path / "none.pt")])
    assert bad.returncode != 0 and "no checkpoint at" in bad.stderr and "Traceback" not in bad.stderr


def test_freeze_on_fall_beyond_noise_trains_on_through_a_fall_inside_the_noise(tmp_path, monkeypatch, capsys):
    """representation.freeze_on=fall_beyond_noise: round 2's rho is below round 1's but its paired interval reaches
    zero, so training goes on (round 1 stays the best); round 3 falls beyond the noise, so round 1's encoder and
    NeRF come back, frozen, the dynamics re-fit and round 3 is measured again."""
    real = deformnet.measure_rungs
    rhos = iter([0.5, 0.7, 0.6, 0.4, 0.1])  # rounds 0-3, then round 3 measured again (frozen: not compared)
    # this round minus the best round's rho on the same states, with its interval: rounds 1, 2 and 3
    intervals = iter([(0.2, 0.1, 0.3), (-0.1, -0.3, 0.1), (-0.3, -0.5, -0.1)])

    def measure(*args, **kwargs):
        rung = real(*args, **kwargs)
        rung["encoder/embedding_cd_spearman"] = next(rhos)
        return rung

    def difference(*args, **kwargs):
        d, low, high = next(intervals)
        return {"difference": d, "low": low, "high": high}

    monkeypatch.setattr(deformnet, "measure_rungs", measure)
    monkeypatch.setattr(deformnet, "encoder_rank_difference", difference)
    cfg = _cfg(tmp_path, ["representation.rounds=best", "representation.freeze_on=fall_beyond_noise",
                          "collect.rounds=3", "evaluation.episodes=1", "evaluation.compare_random=false",
                          "evaluation.compare_oracle=false", "diagnostics.planner_episodes=0"])
    deformnet.main(cfg)
    assert next(rhos, None) is None and next(intervals, None) is None
    printed = capsys.readouterr().out
    assert "round 2's encoder/embedding_cd_spearman 0.600 < round 1's 0.700, within the held-out noise" in printed
    progress = load_checkpoint(tmp_path / "checkpoint.pt")["progress"]
    assert progress["rep_within_noise"] == [2] and progress["rep_frozen_at"] == 1
    assert progress["rep_best"] == {"round": 1, "rho": 0.7, "rep_updates": 12}
    assert progress["rep_discarded"]["round"] == 3 and progress["rep_discarded"]["rep_updates"] == 24
    assert progress["rep_updates"] == 12 and progress["dyn_refit"] == 6 and progress["dyn_updates"] == 4 * 6 + 6
    diag = load_checkpoint(tmp_path / "checkpoint.pt")["diagnostics"]
    assert [r["representation/round"] for r in diag] == [0.0, 1.0, 2.0, 1.0]
    assert diag[2]["encoder/rho_minus_best_high"] == 0.1 and diag[3]["encoder/rho_minus_best_high"] == -0.1


def test_representation_rounds_freezes_the_encoder_after_that_many_rounds(tmp_path):
    """representation.rounds=1: the NeRF and encoder train in the first round only; the dynamics keep training on
    the frozen encoder in the next round."""
    cfg = _cfg(tmp_path, ["representation.rounds=1", "evaluation.episodes=1", "evaluation.compare_random=false",
                          "evaluation.compare_oracle=false", "diagnostics.enabled=false"])
    deformnet.main(cfg)
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["progress"]["round"] == 2
    assert state["progress"]["rep_updates"] == 6 and state["progress"]["dyn_updates"] == 12



def test_cd_alignment_trains_the_encoder_toward_the_stored_states_cd_and_is_logged(tmp_path):
    """representation.cd_alignment.weight > 0: the alignment loss is added to the NeRF's on its own batch of stored
    states, its error is logged, and the trained encoder's distances follow the stored states' CD more closely than
    the same run's without it."""
    from tensordict import TensorDict

    from deformnet_recipes.deformnet.deformnet_utils import trained_models
    from deformnet_rl.objectives import ChamferAlignmentLoss

    extra = ["collect.rounds=0", "representation.updates=40", "representation.log_every=10", "dynamics.updates=3",
             "evaluation.episodes=1", "evaluation.compare_random=false", "evaluation.compare_oracle=false",
             "diagnostics.enabled=false"]
    errors = {}
    for weight in (0.0, 1.0):
        out = tmp_path / f"w{weight}"
        cfg = _cfg(out, [*extra, f"representation.cd_alignment.weight={weight}", "representation.cd_alignment.batch_size=6"])
        deformnet.main(cfg)
        state = load_checkpoint(out / "checkpoint.pt")
        env = deformnet.make_env(cfg, goal_split="train", seed=cfg.seed)
        encoder, renderer, _ = trained_models(cfg, state, env)
        env.close()
        # the checkpoint's trained NeRF comes back with its encoder
        assert all(torch.equal(v, state["renderer"][k]) for k, v in renderer.state_dict().items())
        stored = TensorDict.load_memmap(out / "buffer" / "storage")[: state["buffer_len"]]
        states = TensorDict({"point_cloud": stored["next", "point_cloud"], "particles": stored["next", "particles"]},
                            [state["buffer_len"]])
        with torch.no_grad():
            errors[weight] = float(ChamferAlignmentLoss(encoder.eval())(states)["cd_alignment_error"])
        logged = "".join(p.read_text() for p in (out / "logs").rglob("*.csv") if "cd_alignment_error" in p.name)
        assert bool(logged) == (weight > 0)
    assert errors[1.0] < 0.7 * errors[0.0]


def test_epochs_grow_each_rounds_updates_with_the_buffer(tmp_path, capsys):
    """representation.epochs / dynamics.epochs: each round takes that many passes over what the buffer holds then,
    so the MPC round, with one more trajectory stored, trains more than the first."""
    cfg = _cfg(tmp_path, ["representation.epochs=2", "dynamics.epochs=1", "evaluation.episodes=1",
                          "evaluation.compare_random=false", "evaluation.compare_oracle=false",
                          "diagnostics.enabled=false"])
    deformnet.main(cfg)
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    progress, stored = state["progress"], state["buffer_len"]  # 4 trajectories of 3 steps at the end
    rep, dyn = progress["schedule"]["representation"], progress["schedule"]["dynamics"]
    assert stored == 12 and rep == [9, 12]  # 2 passes over 9, then 12 transitions, 2 frames an update
    assert dyn == [3, 3]  # one pass over 9 and 12 transitions, 2 sequences of 2 an update, rounded up
    assert progress["rep_updates"] == sum(rep) and progress["dyn_updates"] == sum(dyn)
    assert "round 1: 12 stored transitions; 12 representation and 3 dynamics updates this round" in capsys.readouterr().out


def test_diagnostics_own_rng_leaves_the_trained_model_as_it_is_whatever_their_size(tmp_path):
    """diagnostics.own_rng=true: 2 or 3 held-out trajectories, or none, train the same first-round model (they
    draw from a fork of torch's generator); with the default (false) the extra trajectory's draws move the
    training's. (Later rounds still depend on them through the env's state and the rungs the policy reads.)"""
    def trained(name, extra):
        deformnet.main(_cfg(tmp_path / name, ["collect.rounds=0", "evaluation.episodes=1",
                                              "evaluation.compare_random=false", "evaluation.compare_oracle=false",
                                              "diagnostics.planner_episodes=0", *extra]))
        state = load_checkpoint(tmp_path / name / "checkpoint.pt")
        return {**state["encoder"], **{f"wm.{k}": v for k, v in state["world_model"].items()}}

    def same(a, b):
        return all(torch.equal(a[k], b[k]) for k in a)

    own = [trained(f"own{t}", ["diagnostics.own_rng=true", f"diagnostics.trajectories={t}"]) for t in (2, 3)]
    assert same(*own), "with diagnostics.own_rng the held-out set's size changed the trained model"
    shared = [trained(f"shared{t}", [f"diagnostics.trajectories={t}"]) for t in (2, 3)]
    assert not same(*shared), "the held-out set's size no longer changes the default's training: update the docs"
    off = trained("off", ["diagnostics.enabled=false"])
    assert same(own[0], off), "with diagnostics.own_rng a run trains as one without diagnostics"


def test_abstain_stops_every_episode_when_the_imagined_rankings_interval_reaches_zero(tmp_path):
    """planning.abstain: the policy's gate is infinite (every evaluation episode stops before acting) exactly when
    the lower end of the planning head's imagined train-goal interval, from the last measured round, is not above
    0; the recipe measures that interval and its table says what it decided."""
    from deformnet_recipes.deformnet.deformnet_utils import (
        make_env,
        make_policy,
        make_representation,
        make_world_model,
    )

    cfg = _cfg(tmp_path / "unit", ["planning.abstain=true", "diagnostics.trajectories=4"])
    env = make_env(cfg)
    encoder, _ = make_representation(cfg, env)
    model = make_world_model(cfg, encoder, env)
    dist, rew = "imagined/distance_gain_spearman_low_train", "imagined/reward_gain_spearman_low_train"
    rungs = [{dist: 0.3, rew: -0.2}, {"nerf/psnr": 10.0}]
    assert make_policy(cfg, encoder, model, env, rungs=rungs).stop_margin == 0.0  # 0.3 > 0: the gate as configured
    assert make_policy(cfg, encoder, model, env, rungs=[*rungs, {dist: 0.0}]).stop_margin == float("inf")
    assert make_policy(cfg, encoder, model, env, rungs=[{dist: float("nan")}]).stop_margin == float("inf")
    reward = _cfg(tmp_path / "unit", ["planning.abstain=true", "planning.objective=sum"])
    assert make_policy(reward, encoder, model, env, rungs=rungs).stop_margin == float("inf")  # the reward head's
    with pytest.raises(ValueError, match="planning.abstain=true needs imagined/distance_gain_spearman_low_train"):
        make_policy(cfg, encoder, model, env, rungs=[{"nerf/psnr": 10.0}])
    plain = _cfg(tmp_path / "unit")
    assert make_policy(plain, encoder, model, env, rungs=[{dist: -1.0}]).stop_margin == 0.0  # off by default

    deformnet.main(_cfg(tmp_path / "run", ["planning.abstain=true", "diagnostics.trajectories=4", "collect.rounds=0",
                                           "diagnostics.planner_episodes=0", "evaluation.compare_oracle=false"]))
    payload = json.loads((tmp_path / "run" / "metrics.json").read_text())
    low = payload["diagnostics"][-1][dist]
    assert payload["diagnostics"][-1]["imagined/distance_gain_spearman_high_train"] >= low
    decision = payload["methods"]["DeformNet"]["gate"]["abstain"]
    assert decision == {"low": low, "abstained": not low > 0}
    episodes = payload["methods"]["DeformNet"]["episodes"]
    if decision["abstained"]:
        assert all(e["steps"] == 0 and e["stopped"] for e in episodes)
    assert ("abstained (planning.abstain)" if decision["abstained"] else "acted (planning.abstain)") in \
        (tmp_path / "run" / "metrics.md").read_text()


def test_stop_check_auto_keeps_the_check_unless_the_train_goals_end_lower_without_it(tmp_path, monkeypatch):
    """planning.stop_check=auto: the run's own evaluation first runs the train goals with the check and without
    it, on the seeds ``deformnet-rl evaluate evaluation.goal_split=train planning.stop_check=true|false`` uses,
    and keeps the check unless the mean cost without it is strictly lower (ties keep it)."""
    from deformnet_recipes.deformnet import evaluation
    from deformnet_recipes.deformnet.evaluation import evaluate_checkpoint

    deformnet.main(_cfg(tmp_path, ["planning.stop_check=auto", "collect.rounds=0", "diagnostics.planner_episodes=0",
                                   "evaluation.compare_random=false", "evaluation.compare_oracle=false"]))
    gate = json.loads((tmp_path / "metrics.json").read_text())["methods"]["DeformNet"]["gate"]
    choice = gate["stop_check_auto"]
    assert choice["episodes"] == 2 and choice["seed"] == 1000 and choice["cost_metric"] == "chamfer_distance"
    assert gate["stop_check"] is (not choice["without_check"] < choice["with_check"])
    assert f"DeformNet's check {'kept' if gate['stop_check'] else 'dropped'} (planning.stop_check=auto)" in \
        (tmp_path / "metrics.md").read_text()
    # the two means are what evaluating the saved model on the train goals shows, with and without the check
    for check, key in ((True, "with_check"), (False, "without_check")):
        again = evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), [
            "evaluation.goal_split=train", "evaluation.compare_random=false", f"planning.stop_check={str(check).lower()}"])
        assert again["DeformNet"]["summary"]["chamfer_distance"]["mean"] == pytest.approx(100 * choice[key])

    # the rule itself, on made-up costs: the check goes only when the train goals end strictly lower without it
    def fake_costs(costs):
        def evaluate_policy(env, policy, episodes, max_steps, *, seed, desc="", options=None):
            return [{"chamfer_distance": c} for c in costs[policy.stop_check]], []
        return evaluate_policy

    cfg = _cfg(tmp_path / "unit", ["planning.stop_check=auto"])
    from deformnet_recipes.deformnet.deformnet_utils import make_env, make_representation, make_world_model

    env = make_env(cfg)
    encoder, _ = make_representation(cfg, env)
    model = make_world_model(cfg, encoder, env)
    for costs, kept in (({True: [0.2, 0.4], False: [0.1, 0.4]}, False), ({True: [0.2, 0.4], False: [0.4, 0.2]}, True),
                        ({True: [0.1, 0.1], False: [0.3, 0.1]}, True)):
        monkeypatch.setattr(evaluation, "evaluate_policy", fake_costs(costs))
        assert evaluation.choose_stop_check(cfg, encoder, model, env=env)["stop_check"] is kept
    # without an env given, each option runs on an env of its own: the point-cloud fusion's generator is not reset
    # by set_seed, so a second policy on the first one's env would see other subsets of the same frames
    built = []
    monkeypatch.setattr(evaluation, "make_env", lambda cfg, **kw: built.append(kw) or env)
    evaluation.choose_stop_check(cfg, encoder, model)
    assert built == [{"goal_split": "train", "seed": 1000}] * 2
    with pytest.raises(ValueError, match="planning.stop_check=auto chooses the check of the stop gate"):
        evaluation.choose_stop_check(_cfg(tmp_path / "unit", ["planning.stop_check=auto", "planning.stop_margin=null"]),
                                     encoder, model, env=env)


def _assert_script_refuses(command: list[str], cases) -> None:
    """Each ``(extra arguments, message)`` of ``cases`` appended to ``command`` fails with ``message`` on stderr and
    no traceback (the scripts' argument errors are named, not raised)."""
    for bad, message in cases:
        refused = run_script([*command, *bad])
        assert refused.returncode != 0 and message in refused.stderr and "Traceback" not in refused.stderr, refused.stderr


@pytest.mark.parametrize("dynamics", ["rssm", "ensemble"])
def test_chosen_action_script_scores_the_planners_action_and_random_ones_on_the_true_step(tmp_path, dynamics):
    """scripts/chosen_action.py: the run's own policy, gate open, on the run's own episodes; per decision the chosen
    action first, then the random ones, each with the model's predicted gain and the true gain of the step, the
    chosen one's being what the episode then did."""
    deformnet.main(_cfg(tmp_path, ["collect.rounds=0", "diagnostics.planner_episodes=0", "evaluation.compare_oracle=false",
                                   f"dynamics.model={dynamics}", "dynamics.ensemble.members=2"]))
    command = [sys.executable, "scripts/chosen_action.py", str(tmp_path / "checkpoint.pt"), "--episodes", "2",
               "--candidates", "3"]
    done = run_script(command)
    assert done.returncode == 0, done.stderr
    assert "| first | 2 |" in done.stdout and f"dynamics {dynamics}" in done.stdout
    out = json.loads((tmp_path / "chosen_action" / "test.json").read_text())
    methods = json.loads((tmp_path / "metrics.json").read_text())["methods"]
    run = methods["DeformNet" if dynamics == "rssm" else "NeRF-dy (ensemble of 2)"]["episodes"]
    assert out["noop"] == [ep["start_chamfer_distance"] for ep in run[:2]]  # the run's own episodes
    for ep, records in zip(out["episodes"], out["records"], strict=True):
        cost = np.asarray(ep["per_step"]["chamfer_distance"])
        assert len(records) == len(ep["predicted_gain"]) == ep["steps"]  # the gate is open: one record per step
        for k, r in enumerate(records):
            assert len(r["true"]) == len(r["predicted"]) == len(r["actions"]) == 4
            assert r["actions"][0] == pytest.approx(ep["actions"][k], abs=1e-6)  # the chosen action comes first
            # its true gain is what the step then did, over the episode's No-op cost
            assert r["true"][0] == pytest.approx((cost[k] - cost[k + 1]) / cost[0], abs=1e-4)
            assert r["cost"] == pytest.approx(cost[k], rel=1e-4)
            assert all(-1 <= a <= 1 for action in r["actions"][1:] for a in action)
    for s in out["summary"].values():  # a group with no decisions (the gate's, when it stops every first) has no rows
        assert s["decisions"] == 0 or (0 <= s["chosen_predicted_percentile"] <= 1 and 0 <= s["chosen_true_percentile"] <= 1)
    assert out["summary"]["all"]["decisions"] == sum(ep["steps"] for ep in out["episodes"])
    if dynamics == "ensemble":
        return
    # a run's own goal order by default (this one's: cycle); --goal-order draws them instead, into a file of its own
    drawn = run_script([*command, "--goal-order", "drawn"])
    assert drawn.returncode == 0, drawn.stderr
    assert (tmp_path / "chosen_action" / "test_drawn.json").is_file()
    _assert_script_refuses(command[:3], ((["--candidates", "1"], "--candidates: expected at least 2, got 1"),
                                          (["--episodes", "0"], "--episodes: expected a positive integer, got 0"),
                                          (["--override", "planning.stop_margin=1"], "expected planning.KEY=VALUE"),
                                          (["--override", "planning.nope=1"], "the run's config has no planning.nope")))
    missing = run_script([sys.executable, "scripts/chosen_action.py", str(tmp_path / "none.pt")])
    assert missing.returncode != 0 and "no checkpoint at" in missing.stderr


def test_dynamics_swap_script_closes_the_loop_with_the_mlp_ensemble_on_the_runs_encoder(tmp_path):
    """scripts/dynamics_swap.py: NeRF-dy's ensemble trained on the run's embeddings (saved for reuse), the run's
    planning settings over it with LatentMPCPolicy's gate open, the gates replayed; the episodes are the run's own
    (the same start states as its metrics.json on the test goals)."""
    from deformnet_rl.scoring import gate_replay

    deformnet.main(_cfg(tmp_path, ["collect.rounds=0", "diagnostics.planner_episodes=0",
                                   "evaluation.compare_oracle=false", "planning.stop_check=true"]))
    command = [sys.executable, "scripts/dynamics_swap.py", str(tmp_path / "checkpoint.pt"), "--episodes", "2"]
    first = run_script(command)
    assert first.returncode == 0, first.stderr
    assert "model 1/1 (ensemble)" in first.stderr and "| MLP ensemble | margin 0 + check |" in first.stdout
    assert "| the run's DeformNet (its metrics.json) | the run's |" in first.stdout
    assert (tmp_path / "imagined_ranking" / "ensemble.pt").is_file()
    out = json.loads((tmp_path / "dynamics_swap" / "test.json").read_text())
    run = json.loads((tmp_path / "metrics.json").read_text())["methods"]["DeformNet"]["episodes"]
    assert [ep["start_chamfer_distance"] for ep in out["episodes"]] == [ep["start_chamfer_distance"] for ep in run[:2]]
    for ep in out["episodes"]:
        assert ep["steps"] == 3 and len(ep["predicted_gain"]) == len(ep["predicted_gain_check"]) == 3
    gates = out["gates"]
    assert gates["margin 0 + check"]["costs"] == gate_replay(out["episodes"], ["chamfer_distance"], 0.0,
                                                             check=True)["costs"]
    assert all(a <= b for a, b in zip(gates["margin 0 + check"]["steps"], gates["margin 0"]["steps"], strict=True))
    again = run_script([*command, "--split", "train"])
    assert again.returncode == 0 and "model 1/1" not in again.stderr, again.stderr  # the saved ensemble is reused
    assert "train goals" in again.stdout and "the run's DeformNet" not in again.stdout
    lighter = run_script([*command, "--override", "planning.optim_steps=1", "--override", "planning.top_k=2"])
    assert lighter.returncode == 0 and "planning.optim_steps=1, planning.top_k=2" in lighter.stdout, lighter.stderr
    assert (tmp_path / "dynamics_swap" / "test_optim_steps1_top_k2.json").is_file()
    _assert_script_refuses(command[:3], ((["--episodes", "0"], "--episodes: expected a positive integer, got 0"),
                                          (["--split", "tset"], "invalid choice: 'tset'"),
                                          (["--override", "planning.stop_margin=1"], "expected planning.KEY=VALUE"),
                                          (["--override", "planning.nope=1"], "the run's config has no planning.nope")))
    missing = run_script([sys.executable, "scripts/dynamics_swap.py", str(tmp_path / "none.pt")])
    assert missing.returncode != 0 and "no checkpoint at" in missing.stderr
    # scripts/cd_alignment_probe.py on the same run: its encoder before and after the alignment, the buffer only read
    storage = tmp_path / "buffer" / "storage"
    before = {p: p.stat().st_mtime_ns for p in storage.rglob("*") if p.is_file()}
    probe = [sys.executable, "scripts/cd_alignment_probe.py", str(tmp_path / "checkpoint.pt"), "--heldout",
             str(tmp_path / "heldout.pt"), "--updates", "3", "--batch", "4", "--samples", "0", "--json",
             str(tmp_path / "probe.json")]
    done = run_script(probe)
    assert done.returncode == 0, done.stderr
    assert "| the run's |" in done.stdout and "| aligned |" in done.stdout and "3 updates of 4" in done.stdout
    assert {p: p.stat().st_mtime_ns for p in storage.rglob("*") if p.is_file()} == before
    figures = json.loads((tmp_path / "probe.json").read_text())
    assert len(figures["losses"]) == 3 and all(loss == loss and abs(loss) < float("inf") for loss in figures["losses"])
    for r in (figures["before"], figures["after"]):
        assert -1 <= r["embedding_cd_spearman"] <= 1 and -1 <= r["test"]["distance_gain_spearman_observed"] <= 1
    # --close-loop: a fresh RSSM on the aligned embeddings closes the loop on the run's own test episodes
    closed = run_script([*probe, "--close-loop", "--episodes", "2"])
    assert closed.returncode == 0, closed.stderr
    assert "| aligned encoder + fresh RSSM |" in closed.stdout and "| the run's (its metrics.json) |" in closed.stdout
    assert "| aligned, standardisation refit |" in closed.stdout and "model 1/1 (rssm)" in closed.stderr
    loop = json.loads((tmp_path / "probe.json").read_text())["closed_loop"]
    run = json.loads((tmp_path / "metrics.json").read_text())["methods"]["DeformNet"]["episodes"][:2]
    assert loop["noop"] == [ep["start_chamfer_distance"] for ep in run] and len(loop["costs"]) == 2
    assert {p: p.stat().st_mtime_ns for p in storage.rglob("*") if p.is_file()} == before
    _assert_script_refuses(probe[:5], ((["--batch", "2"], "--batch: expected at least 3, got 2"),
                                        (["--episodes", "0"], "--episodes: expected a positive integer, got 0"),
                                        (["--heldout", str(tmp_path / "none.pt")], "no file at")))


def test_ensemble_gate_script_trains_members_and_replays_their_gate_on_the_open_episodes(tmp_path):
    """scripts/ensemble_gate.py: members trained on a copy of the run's buffer (the run's files only read), the
    run's policy evaluated with the gate open exactly as ``deformnet-rl evaluate planning.stop_margin=-inf
    planning.stop_check=true`` does (the members draw from a fork of the generator), and gates that ask the
    members too stop no later than the run's own."""
    from deformnet_recipes.deformnet.evaluation import evaluate_checkpoint
    from deformnet_rl.scoring import gate_replay

    deformnet.main(_cfg(tmp_path, ["collect.rounds=0", "diagnostics.planner_episodes=0",
                                   "evaluation.compare_random=false", "evaluation.compare_oracle=false"]))
    storage = tmp_path / "buffer" / "storage"
    before = {p: p.stat().st_mtime_ns for p in storage.rglob("*") if p.is_file()}
    command = [sys.executable, "scripts/ensemble_gate.py", str(tmp_path / "checkpoint.pt"), "--members", "1",
               "--split", "train"]
    first = run_script(command)
    assert first.returncode == 0, first.stderr
    assert "model 1/1 (rssm)" in first.stderr and "| + members, both heads |" in first.stdout
    assert {p: p.stat().st_mtime_ns for p in storage.rglob("*") if p.is_file()} == before
    out = json.loads((tmp_path / "ensemble_gate" / "train.json").read_text())
    episodes, gates = out["episodes"], out["gates"]
    opened = evaluate_checkpoint(str(tmp_path / "checkpoint.pt"), [
        "evaluation.goal_split=train", "evaluation.compare_random=false", "planning.stop_margin=-inf",
        "planning.stop_check=true"])["DeformNet"]["episodes"]
    for mine, theirs in zip(episodes, opened, strict=True):
        assert mine["actions"] == theirs["actions"] and mine["predicted_gain"] == theirs["predicted_gain"]
        assert len(mine["member_gains"]) == len(mine["predicted_gain"]) and len(mine["member_gains"][0]) == 1
    assert gates["gate + check (the run's)"]["costs"] == gate_replay(episodes, ["chamfer_distance"], 0.0,
                                                                     check=True)["costs"]
    for name in ("+ members, both heads", "+ members, embedding distance"):
        assert all(a <= b for a, b in zip(gates[name]["steps"], gates["gate + check (the run's)"]["steps"],
                                          strict=True))
    assert all(s == 3 for s in gates["no gate"]["steps"])
    again = run_script(command)  # the saved members are reused
    assert again.returncode == 0, again.stderr
    assert "model 1/1" not in again.stderr
    assert json.loads((tmp_path / "ensemble_gate" / "train.json").read_text())["gates"] == gates
    # --plan min: the run's model and the member plan together; each decision logs both models' two gains, the
    # policy's gate gains are their minimum, and asking every model stops no later than the run's model alone
    planned = run_script([*command, "--plan", "min"])
    assert planned.returncode == 0, planned.stderr
    assert "model 1/1" not in planned.stderr and "planned on the run's model and the members (min)" in planned.stdout
    out = json.loads((tmp_path / "ensemble_gate" / "train_plan_min.json").read_text())
    assert out["plan"] == "min" and out["noop"] == json.loads((tmp_path / "ensemble_gate" / "train.json")
                                                              .read_text())["noop"]
    for ep in out["episodes"]:
        for gain, check, models in zip(ep["predicted_gain"], ep["predicted_gain_check"], ep["member_gains"],
                                       strict=True):
            assert len(models) == 2
            assert gain == pytest.approx(min(m[0] for m in models)) and check == pytest.approx(min(m[1] for m in models))
    g = out["gates"]
    assert g["every model's gate"]["costs"] == gate_replay(out["episodes"], ["chamfer_distance"], 0.0,
                                                           check=True)["costs"]
    assert all(a <= b for a, b in zip(g["every model's gate"]["steps"], g["the run's model's gate"]["steps"],
                                      strict=True))
    assert all(s == 3 for s in g["no gate"]["steps"])
    for bad, message in ((["--members", "0"], "--members: expected a positive integer, got 0"),
                         (["--split", "tset"], "invalid choice: 'tset'"), (["--plan", "max"], "invalid choice: 'max'")):
        refused = run_script([*command[:3], *bad])
        assert refused.returncode != 0 and message in refused.stderr

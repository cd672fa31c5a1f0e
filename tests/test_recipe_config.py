"""The recipe's config: presets compose for every task, unknown keys and bad choices are errors."""
import pytest
from hydra import compose, initialize_config_module
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError

from deformnet_recipes.deformnet.deformnet_utils import checkpoint_config, validate_config

TASKS = ["pinch", "poke", "write", "push", "pile", "transport"]


def _compose(overrides):
    with initialize_config_module(config_module="deformnet_recipes.deformnet", version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_every_task_and_preset_composes_and_validates(task, preset):
    cfg = _compose([f"task={task}", f"preset={preset}"])
    validate_config(cfg)
    assert cfg.task.name == task
    assert cfg.run_name == f"{task}-{preset}-seed0"


def test_paper_preset_has_the_papers_sizes():
    cfg = _compose(["preset=paper"])
    assert cfg.collect.random_trajectories == 100
    assert cfg.planning.optim_steps == 50
    assert cfg.env.preset == "paper"
    assert cfg.planning.objective == "terminal"  # eq. (1) on the reward head


def test_unknown_override_key_is_an_error():
    with pytest.raises((ConfigCompositionException, ConfigAttributeError, ConfigKeyError)):
        _compose(["planing.horizon=3"])


def test_added_key_is_rejected_by_validation():
    cfg = _compose(["+dynamics.lerning_rate=0.1"])
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['dynamics.lerning_rate'\]"):
        validate_config(cfg)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("planner=sgd", "planner: expected one of"),
        ("logger.backend=tensorboard", "logger.backend: expected one of"),
        ("planning.top_k=0", "planning.top_k: expected a positive integer"),
        ("dynamics.sequence_length=9", "must not exceed env.max_steps"),
        ("checkpoint_every=-1", "checkpoint_every: expected a number >= 0"),
        ("dynamics.future_relabel_fraction=0.6", "expected at most 1"),
        ("planning.objective=distance", "planning.objective: expected one of"),
        ("planning.bound_handling=wrap", "planning.bound_handling: expected one of"),
        ("planning.init_std=0", "planning.init_std: expected a positive fraction"),
        ("planning.noise_edge_power=double", "planning.noise_edge_power: expected one of"),
        ("planning.noise_beta=-1", "planning.noise_beta: expected a finite coloured-noise exponent"),
        ("train_block=0", "train_block: expected a positive integer"),
        ("dynamics.lambda_kl=-0.5", "dynamics.lambda_kl: expected a number >= 0"),
        ("dynamics.lambda_embedding=-1", "dynamics.lambda_embedding: expected a number >= 0"),
        ("collect.random_steps=9", r"collect.random_steps: expected null or an integer in \[1, env.max_steps=5\]"),
        ("collect.random_steps=0", "collect.random_steps: expected null or an integer"),
        ("collect.workers=0", "collect.workers: expected a positive integer"),
        ("collect.backend=slurm", "collect.backend: expected one of"),
        ("collect.ray.num_cpus=0", "collect.ray.num_cpus: expected a positive number"),
        ("collect.ray.address=nowhere", "collect.ray.address: expected null, 'auto' or 'host:port'"),
        ("distributed.timeout_s=0", "distributed.timeout_s: expected a positive number of seconds"),
        ("collect.random_steps=3", r"dynamics.sequence_length \(4\) must not exceed collect.random_steps \(3\)"),
        # the default run (Pinch, cpu) stores 16 random + 2 MPC trajectories of 5 steps, 4 quarter-turns each
        ("collect.buffer_size=359", r"collect.buffer_size=359 holds fewer frames than this run stores \(up to 360"),
        ("collect.rounds=-1", r"collect.rounds: expected an integer >= 0"),
        ("collect.trajectories_per_round=1.5", r"collect.trajectories_per_round: expected an integer >= 0"),
        ("representation.epochs=0", r"representation.epochs: expected a positive number of passes .* got 0"),
        ("dynamics.epochs=many", r"dynamics.epochs: expected a positive number of passes .* got 'many'"),
        ("dynamics.epochs=nan", r"dynamics.epochs: expected a positive number of passes .* got nan"),
        ("dynamics.relabel_regions=yes", r"dynamics.relabel_regions: expected true or false, got 'yes'"),
        ("representation.cd_alignment.weight=-0.1", r"representation.cd_alignment.weight: expected a finite number "
                                                    r">= 0, got -0.1"),
        ("representation.cd_alignment.weight=nan", r"representation.cd_alignment.weight: expected a finite number"),
        ("representation.cd_alignment.batch_size=2", r"representation.cd_alignment.batch_size: expected an integer "
                                                     r">= 3 \(at least 3 pairs\), got 2"),
        ("planning.disagreement_penalty=-1", r"planning.disagreement_penalty: expected a finite number >= 0, got -1"),
        ("planning.disagreement_penalty=inf", r"planning.disagreement_penalty: expected a finite number >= 0, got inf"),
        ("planning.disagreement_penalty=1", r"planning.disagreement_penalty=1: the penalty is the disagreement of "
                                            r"NeRF-dy's ensemble members, so it needs dynamics.model=ensemble"),
    ],
)
def test_bad_values_are_named(override, message):
    cfg = _compose([override])
    with pytest.raises(ValueError, match=message):
        validate_config(cfg)


def test_a_checkpoint_written_before_a_key_rename_still_loads_and_validates():
    cfg = OmegaConf.to_container(_compose(["task=synthetic_poke"]), resolve=True)
    cfg.pop("train_block")
    cfg["dynamics"]["refresh_every"] = 7  # the key's old name
    loaded = checkpoint_config({"config": cfg})
    validate_config(loaded)
    assert loaded.train_block == 7 and "refresh_every" not in loaded.dynamics


def test_training_order_defaults_and_bad_value():
    assert _compose([]).train_order == "interleaved"
    assert _compose(["preset=paper"]).train_order == "interleaved"  # Sec. IV-D
    assert _compose(["task=synthetic_poke"]).train_order == "sequential"
    with pytest.raises(ValueError, match="train_order: expected one of"):
        validate_config(_compose(["train_order=random"]))


def test_a_ray_address_that_does_not_answer_stops_before_any_work(tmp_path):
    pytest.importorskip("ray", reason="pip install -e '.[ray]' (make setup installs it)")
    import socket

    from deformnet_recipes.deformnet.deformnet_utils import check_ray_backend

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = _compose(["collect.backend=ray", f"collect.ray.address=127.0.0.1:{port}", f"output_dir={tmp_path}"])
    with pytest.raises(ValueError, match=rf"collect.ray.address='127.0.0.1:{port}': nothing answers there.*ray start --head"):
        check_ray_backend(cfg)
    assert not list(tmp_path.iterdir())


def test_env_backend_defaults_to_genesis_and_maniskill2_validates_for_pinch_and_write():
    assert _compose([]).env.backend == "genesis"
    for task in ("pinch", "write"):
        validate_config(_compose([f"task={task}", "env.backend=maniskill2", "collect.rotation_augmentation=false"]))


def test_an_unknown_env_backend_is_named_with_the_choices():
    with pytest.raises(ValueError, match=r"^env.backend: expected one of \['genesis', 'maniskill2'\], got 'mujoco'$"):
        validate_config(_compose(["env.backend=mujoco"]))


@pytest.mark.parametrize("task", ["poke", "push", "pile", "transport", "synthetic_poke"])
def test_maniskill2_backend_refuses_a_task_it_does_not_wrap(task):
    cfg = _compose([f"task={task}", "env.backend=maniskill2", "collect.rotation_augmentation=false"])
    with pytest.raises(ValueError, match=rf"^env.backend=maniskill2: task '{task}' is not wrapped for ManiSkill2; "
                                         r"expected task= one of \['pinch', 'write'\]$"):
        validate_config(cfg)


def test_maniskill2_backend_refuses_rotation_augmentation():
    with pytest.raises(ValueError, match="ManiSkill2's scene has no quarter-turn symmetry"):
        validate_config(_compose(["task=pinch", "env.backend=maniskill2"]))


def test_make_env_stops_on_an_unknown_backend_before_building_anything():
    from deformnet_recipes.deformnet.deformnet_utils import make_env

    cfg = _compose(["env.backend=mujoco"])
    with pytest.raises(ValueError, match=r"env.backend: expected one of \['genesis', 'maniskill2'\]"):
        make_env(cfg)


def test_planning_seed_defaults_to_the_runs_seed_and_seeds_the_planner_alone():
    from deformnet_recipes.deformnet.deformnet_utils import planner_seed

    assert planner_seed(_compose(["seed=3"])) == 3
    assert planner_seed(_compose(["seed=3", "planning.seed=7"])) == 7
    with pytest.raises(ValueError, match="planning.seed: expected an integer or null"):
        planner_seed(_compose(["planning.seed=abc"]))
    with pytest.raises(ValueError, match="planning.seed: expected an integer or null"):
        validate_config(_compose(["planning.seed=abc"]))


def test_the_stop_gate_is_on_by_default_and_off_for_checkpoints_written_before_it_and_for_nerf_dy():
    assert _compose([]).planning.stop_margin == 0.0
    cfg = OmegaConf.to_container(_compose(["task=synthetic_poke"]), resolve=True)
    assert checkpoint_config({"config": cfg}).planning.stop_margin == 0.0  # saved with the gate: kept
    cfg["planning"].pop("stop_margin")  # a checkpoint from before the gate is evaluated as it was
    assert checkpoint_config({"config": cfg}).planning.stop_margin is None
    with initialize_config_module(config_module="deformnet_recipes.nerf_dy", version_base="1.3"):
        assert compose(config_name="nerf_dy").planning.stop_margin is None
        # with the long preset too (its gate and check are DeformNet's): the policy builds without the gate
        long = compose(config_name="nerf_dy", overrides=["preset=cpu_long", "task=pinch"])
    assert long.planning.stop_margin is None and long.planning.stop_check is False
    validate_config(long)


def test_planner_noise_keys_default_to_icems_and_old_checkpoints_get_them():
    cfg = _compose([])
    assert cfg.planning.noise_beta == 2.0 and cfg.planning.noise_edge_power == "half"  # ICEMPlanner's defaults
    saved = OmegaConf.to_container(_compose(["task=synthetic_poke"]), resolve=True)
    saved["planning"].pop("noise_beta")
    saved["planning"].pop("noise_edge_power")  # written before the keys existed
    old = checkpoint_config({"config": saved})
    assert old.planning.noise_beta == 2.0 and old.planning.noise_edge_power == "half"


def test_decode_initial_is_a_checked_bool_and_false_for_checkpoints_written_before_it():
    cfg = OmegaConf.to_container(_compose(["task=synthetic_poke", "dynamics.decode_initial=true"]), resolve=True)
    assert checkpoint_config({"config": cfg}).dynamics.decode_initial is True
    cfg["dynamics"].pop("decode_initial")  # trained before the option: eq. (4) as written, whatever the default
    assert checkpoint_config({"config": cfg}).dynamics.decode_initial is False
    with pytest.raises(ValueError, match="dynamics.decode_initial: expected true or false, got 'yes'"):
        validate_config(_compose(["dynamics.decode_initial=yes"]))


def test_stop_check_is_a_checked_bool_on_in_both_cpu_presets_and_needs_the_gate():
    from deformnet_recipes.deformnet.deformnet_utils import make_policy

    # the quickstart (preset=cpu) asks both heads since session 55 (docs/learning.md, "The quickstart's gate check");
    # SyntheticPoke's task file keeps the check off, as its figures were measured
    assert _compose([]).planning.stop_check is True
    assert _compose(["task=synthetic_poke"]).planning.stop_check is False
    long = _compose(["preset=cpu_long"])  # the long preset asks both heads (docs/learning.md, "Asking the other head too")
    assert long.planning.stop_check is True and long.planning.stop_margin == 0.0
    validate_config(long)
    with pytest.raises(ValueError, match="planning.stop_check: expected true, false or auto, got 'maybe'"):
        validate_config(_compose(["planning.stop_check=maybe"]))
    validate_config(_compose(["preset=cpu_long", "planning.stop_check=auto"]))  # chosen on the train goals
    cfg = _compose(["planning.stop_check=true", "planning.stop_margin=null"])
    # checked before anything is built (the encoder, model and env are never touched)
    with pytest.raises(ValueError, match="planning.stop_check=true: the check is part of the stop gate"):
        make_policy(cfg, None, None, None)
    with pytest.raises(ValueError, match="planning.stop_check=auto: the check is part of the stop gate"):
        make_policy(_compose(["planning.stop_check=auto", "planning.stop_margin=null"]), None, None, None)


def test_the_long_preset_runs_the_diagnostics_on_their_own_generator_and_the_others_share_it():
    # cpu_long: measured lower in six of six Genesis pairs (docs/learning.md, "The diagnostics on their own
    # generator"); the quickstart and SyntheticPoke keep the shared generator their figures were measured with
    assert _compose(["preset=cpu_long"]).diagnostics.own_rng is True
    assert _compose(["preset=cpu_long", "task=poke"]).diagnostics.own_rng is True
    assert _compose([]).diagnostics.own_rng is False
    assert _compose(["task=synthetic_poke"]).diagnostics.own_rng is False
    with pytest.raises(ValueError, match="diagnostics.own_rng: expected true or false, got 'yes'"):
        validate_config(_compose(["preset=cpu_long", "diagnostics.own_rng=yes"]))


def test_the_presets_name_the_objectives_they_were_measured_with():
    # objective=auto passed a rule on three models' train goals, then a whole run with it did worse (docs/learning.md,
    # "Choosing the head by the train goals"): an option, and cpu_long keeps the embedding distance
    assert _compose(["preset=cpu_long", "task=transport"]).planning.objective == "embedding_distance"
    assert _compose([]).planning.objective == "embedding_distance"  # the quickstart, as measured
    assert _compose(["task=synthetic_poke"]).planning.objective == "embedding_distance"
    assert _compose(["preset=paper"]).planning.objective == "terminal"


def test_stop_margin_auto_reads_the_last_rounds_one_step_error_and_is_checked():
    from types import SimpleNamespace

    from deformnet_recipes.deformnet.deformnet_utils import resolve_stop_margin

    cfg = _compose(["planning.stop_margin=auto"])
    validate_config(cfg)
    model = SimpleNamespace(embedding_dim=16)
    rungs = [{"rssm/rssm_error_k1": 0.25}, {"nerf/psnr": 10.0}, {"rssm/rssm_error_k1": 0.04}]
    # the last round that measured it: sqrt(16 * 0.04)
    assert resolve_stop_margin(cfg, model, rungs) == pytest.approx(0.8)
    with pytest.raises(ValueError, match="stop_margin=auto needs the held-out one-step error.*diagnostics"):
        resolve_stop_margin(cfg, model, [{"nerf/psnr": 10.0}])
    with pytest.raises(ValueError, match="stop_margin=auto is the one-step error.*objective=sum"):
        validate_config(_compose(["planning.stop_margin=auto", "planning.objective=sum"]))
    with pytest.raises(ValueError, match="stop_margin=auto .*needs diagnostics.enabled=true"):
        validate_config(_compose(["planning.stop_margin=auto", "diagnostics.enabled=false"]))
    with pytest.raises(ValueError, match="planning.stop_margin: expected a number, null or auto, got 'often'"):
        validate_config(_compose(["planning.stop_margin=often"]))
    assert resolve_stop_margin(_compose(["planning.stop_margin=0.5"]), model) == 0.5
    assert resolve_stop_margin(_compose(["planning.stop_margin=null"]), model) is None


def test_objective_auto_plans_with_the_head_that_ranks_the_train_goals_better_in_the_last_measured_round():
    from deformnet_recipes.deformnet.deformnet_utils import resolve_objective

    cfg = _compose(["planning.objective=auto"])
    validate_config(cfg)
    emb, rew = "encoder/goal_spearman_within_goal_train", "reward/spearman_within_goal_train"
    # the test goals' rankings never enter the choice
    rungs = [{emb: 0.1, rew: 0.9}, {"nerf/psnr": 10.0}, {emb: 0.9, rew: 0.6, "reward/spearman_within_goal_test": 1.0}]
    assert resolve_objective(cfg, rungs) == "embedding_distance"  # the last round that measured both
    assert resolve_objective(cfg, rungs[:2]) == "sum"
    assert resolve_objective(cfg, [{emb: 0.5, rew: 0.5}]) == "embedding_distance"  # a tie keeps the distance
    assert resolve_objective(cfg, [{emb: 0.5, rew: float("nan")}]) == "embedding_distance"
    with pytest.raises(ValueError, match="objective=auto needs the two heads' rankings.*no diagnostics round"):
        resolve_objective(cfg, [{"nerf/psnr": 10.0}])
    with pytest.raises(ValueError, match="objective=auto .*needs diagnostics.enabled=true"):
        validate_config(_compose(["planning.objective=auto", "diagnostics.enabled=false"]))
    with pytest.raises(ValueError, match="stop_margin=auto is the one-step error.*objective=auto"):
        validate_config(_compose(["planning.objective=auto", "planning.stop_margin=auto"]))
    named = _compose(["planning.objective=terminal"])
    assert resolve_objective(named, None) == "terminal"  # a named objective is used as it is


def test_last_error_norm_is_the_last_measured_rounds_and_none_without_one():
    from deformnet_recipes.deformnet.deformnet_utils import last_error_norm

    rungs = [{"rssm/rssm_error_k1": 0.25}, {"rssm/rssm_error_k1": 0.01}, {"nerf/psnr": 10.0}]
    assert last_error_norm(rungs, 4) == pytest.approx(0.2)  # sqrt(4 * 0.01), not the first round's 1.0
    assert last_error_norm([{"nerf/psnr": 10.0}], 4) is None
    assert last_error_norm(None, 4) is None


def test_representation_rounds_is_null_or_a_positive_integer():
    assert _compose([]).representation.rounds is None
    validate_config(_compose(["representation.rounds=1"]))
    with pytest.raises(ValueError, match="representation.rounds: expected null .* got 0"):
        validate_config(_compose(["representation.rounds=0"]))
    validate_config(_compose(["representation.rounds=best"]))
    # the long preset chooses the round by the encoder's held-out rho (docs/learning.md, "Choosing the round by the encoder's rho")
    assert _compose(["preset=cpu_long"]).representation.rounds == "best"
    with pytest.raises(ValueError, match="representation.rounds=best .* needs diagnostics.enabled=true"):
        validate_config(_compose(["representation.rounds=best", "diagnostics.enabled=false"]))
    with pytest.raises(ValueError, match="representation.rounds: expected .* got 'first'"):
        validate_config(_compose(["representation.rounds=first"]))
    assert _compose(["preset=cpu_long"]).representation.best_by == "embedding_cd"  # what was measured
    validate_config(_compose(["representation.rounds=best", "representation.best_by=goal_train"]))
    with pytest.raises(ValueError, match=r"representation.best_by: expected one of \['embedding_cd', 'goal_train'\], "
                                         "got 'psnr'"):
        validate_config(_compose(["representation.best_by=psnr"]))
    assert _compose(["preset=cpu_long"]).representation.freeze_on == "any_fall"  # what was measured
    validate_config(_compose(["representation.rounds=best", "representation.freeze_on=fall_beyond_noise"]))
    with pytest.raises(ValueError, match=r"representation.freeze_on: expected one of \['any_fall', "
                                         r"'fall_beyond_noise'\], got 'never'"):
        validate_config(_compose(["representation.freeze_on=never"]))
    with pytest.raises(ValueError, match="freeze_on=fall_beyond_noise reads the paired interval .* "
                                         "got best_by='goal_train'"):
        validate_config(_compose(["representation.freeze_on=fall_beyond_noise", "representation.best_by=goal_train"]))


def test_each_collector_worker_plans_with_its_own_seed(monkeypatch):
    """collect.workers > 1: worker k's planner is seeded planner_seed + 7919 k, so two workers that start from the
    same state with the same goal still draw different candidates; worker 0 plans as one process would."""
    import deformnet_recipes.deformnet.deformnet_utils as utils

    cfg = _compose(["task=synthetic_poke", "seed=3"])
    env = utils.make_env(cfg)
    encoder, _ = utils.make_representation(cfg, env)
    world_model = utils.make_world_model(cfg, encoder, env)
    seeds = []
    monkeypatch.setattr(utils, "make_policy", lambda cfg, *args, **kwargs: seeds.append(utils.planner_seed(cfg)))
    for worker in (0, 1, 2):
        utils.make_worker_policy(cfg, env.action_spec, encoder.state_dict(), world_model.state_dict(), worker=worker)
    assert seeds == [3, 3 + 7919, 3 + 2 * 7919]


def test_a_collector_worker_plans_with_the_objective_the_main_process_resolved():
    """planning.objective=auto reads the diagnostics, which a worker does not have: it gets the resolved one."""
    import deformnet_recipes.deformnet.deformnet_utils as utils

    cfg = _compose(["task=synthetic_poke", "planning.objective=auto"])
    env = utils.make_env(cfg)
    encoder, _ = utils.make_representation(cfg, env)
    world_model = utils.make_world_model(cfg, encoder, env)
    for objective in ("sum", "embedding_distance"):
        policy = utils.make_worker_policy(cfg, env.action_spec, encoder.state_dict(), world_model.state_dict(),
                                          objective=objective)
        assert utils.planned_objective(policy) == objective
    with pytest.raises(ValueError, match="objective=auto needs the two heads' rankings"):
        utils.make_worker_policy(cfg, env.action_spec, encoder.state_dict(), world_model.state_dict())
    assert utils.planned_objective(None) is None  # random actions: no planner


def test_abstain_needs_the_gate_and_intervals_over_enough_held_out_trajectories():
    ok = ["planning.abstain=true", "diagnostics.trajectories=4"]
    validate_config(_compose(ok))
    assert _compose([]).planning.abstain is False  # an option: no preset sets it
    assert _compose(["preset=cpu_long"]).planning.abstain is False
    for bad in (["diagnostics.trajectories=3"], ["diagnostics.samples=0"], ["diagnostics.enabled=false"]):
        with pytest.raises(ValueError, match="planning.abstain=true reads the 95% interval.*trajectories >= 4"):
            validate_config(_compose([*ok, *bad]))
    with pytest.raises(ValueError, match="planning.abstain=true abstains through the stop gate"):
        validate_config(_compose([*ok, "planning.stop_margin=null"]))
    with pytest.raises(ValueError, match="planning.abstain: expected true or false"):
        validate_config(_compose(["planning.abstain=maybe"]))
    with pytest.raises(ValueError, match="diagnostics.samples: expected 0 .* or >= 100"):
        validate_config(_compose(["diagnostics.samples=10"]))


def test_epochs_make_each_rounds_updates_follow_the_buffer_and_null_keeps_updates():
    from deformnet_recipes.deformnet.deformnet_utils import extend_schedule, round_updates

    cfg = _compose(["representation.batch_size=2", "dynamics.batch_size=16", "dynamics.sequence_length=4"])
    assert cfg.representation.epochs is None and cfg.dynamics.epochs is None  # the default: `updates` per round
    assert round_updates(cfg, "representation", 150) == cfg.representation.updates
    cfg.representation.epochs, cfg.dynamics.epochs = 2.5, 1
    assert round_updates(cfg, "representation", 150) == 188  # ceil(2.5 x 150 / 2)
    assert round_updates(cfg, "dynamics", 150) == 3  # ceil(150 / (16 x 4))
    assert round_updates(cfg, "representation", 450) == 563  # three times the data, three times the updates
    with pytest.raises(ValueError, match="representation.epochs=2.5: the replay buffer is empty"):
        round_updates(cfg, "representation", 0)
    # the schedule is recorded once per round; a checkpoint from before it trained its rounds with `updates`
    progress = {}
    assert extend_schedule(cfg, progress, 1, 200) == {"representation": 250, "dynamics": 4}
    assert progress["schedule"] == {"representation": [cfg.representation.updates, 250],
                                    "dynamics": [cfg.dynamics.updates, 4]}
    assert extend_schedule(cfg, progress, 1, 999) == {"representation": 250, "dynamics": 4}  # kept, not recomputed


def test_pile_plans_on_nerf_dys_ensemble_with_the_disagreement_penalty_and_no_other_task_does():
    # rule Z2 (session 57): on Pile the MLP ensemble with the penalty beat No-op at seeds 1 and 2, the RSSM did not
    for preset in ("cpu", "cpu_long", "paper"):
        pile = _compose(["task=pile", f"preset={preset}"])
        assert (pile.dynamics.model, pile.planning.disagreement_penalty, pile.dynamics.ensemble.members) == \
            ("ensemble", 2.0, 5)
        for task in ("pinch", "poke", "write", "push", "transport", "synthetic_poke"):
            other = _compose([f"task={task}", f"preset={preset}"])
            assert (other.dynamics.model, other.planning.disagreement_penalty) == ("rssm", 0.0)
    validate_config(_compose(["task=pile", "preset=cpu_long"]))
    assert _compose(["task=pile", "dynamics.model=rssm"]).dynamics.model == "rssm"  # the paper's model, one key away


def test_the_cd_alignment_is_off_by_default_and_refused_on_a_task_not_scored_by_cd():
    assert _compose([]).representation.cd_alignment.weight == 0
    # Pile sets it (rules R and S, session 52), at every preset; Push, where it made the plans worse, does not
    for preset in ("cpu", "cpu_long", "paper"):
        assert _compose(["task=pile", f"preset={preset}"]).representation.cd_alignment.weight == 0.001
        assert _compose(["task=push", f"preset={preset}"]).representation.cd_alignment.weight == 0
    validate_config(_compose(["task=push", "representation.cd_alignment.weight=0.001"]))
    with pytest.raises(ValueError, match=r"representation.cd_alignment.weight=0.001: the alignment follows the "
                                         r"particles' Chamfer distance, but task write is scored by soft_iou"):
        validate_config(_compose(["task=write", "representation.cd_alignment.weight=0.001"]))
    # a checkpoint written before the option was trained without it
    cfg = OmegaConf.to_container(_compose(["task=synthetic_poke"]), resolve=True)
    cfg["representation"].pop("cd_alignment")
    assert checkpoint_config({"config": cfg}).representation.cd_alignment.weight == 0


def test_the_disagreement_penalty_is_off_by_default_and_needs_an_ensemble_of_two():
    assert _compose([]).planning.disagreement_penalty == 0
    cfg = _compose(["dynamics.model=ensemble", "planning.disagreement_penalty=1.5"])
    validate_config(cfg)
    # the recipe's planner plans with it
    from torchrl.data import Bounded

    from deformnet_recipes.deformnet.deformnet_utils import make_planner
    from deformnet_rl.latent_dynamics import LatentDynamicsEnsemble

    model = LatentDynamicsEnsemble(6, 3, members=2, hidden_dim=8, depth=1)
    assert make_planner(cfg, model, Bounded(-1.0, 1.0, shape=(3,))).env.disagreement_penalty == 1.5
    with pytest.raises(ValueError, match=r"needs dynamics.model=ensemble with dynamics.ensemble.members >= 2 \(got "
                                         r"dynamics.model=ensemble, members=1\)"):
        validate_config(_compose(["dynamics.model=ensemble", "dynamics.ensemble.members=1",
                                  "planning.disagreement_penalty=1.5"]))
    # a checkpoint written before the option plans without it
    cfg = OmegaConf.to_container(_compose(["task=synthetic_poke"]), resolve=True)
    cfg["planning"].pop("disagreement_penalty")
    assert checkpoint_config({"config": cfg}).planning.disagreement_penalty == 0


def test_goal_order_cycles_by_default_is_checked_and_drawn_for_checkpoints_written_before_it():
    assert _compose([]).evaluation.goal_order == "cycle"
    with pytest.raises(ValueError, match=r"evaluation.goal_order: expected one of \['cycle', 'drawn'\], got 'random'"):
        validate_config(_compose(["evaluation.goal_order=random"]))
    cfg = OmegaConf.to_container(_compose(["task=synthetic_poke", "evaluation.goal_order=drawn"]), resolve=True)
    assert checkpoint_config({"config": cfg}).evaluation.goal_order == "drawn"
    cfg["evaluation"]["goal_order"] = "cycle"
    assert checkpoint_config({"config": cfg}).evaluation.goal_order == "cycle"
    cfg["evaluation"].pop("goal_order")  # evaluated before the key: its episodes drew their goals, and replay so
    assert checkpoint_config({"config": cfg}).evaluation.goal_order == "drawn"

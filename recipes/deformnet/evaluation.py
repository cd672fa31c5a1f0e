"""Closed-loop evaluation of a policy on a task env, and a picture of one episode."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from torchrl.envs import TransformedEnv
from tqdm.auto import tqdm

from deformnet_recipes.deformnet.deformnet_utils import (
    ENV_METRICS,
    episode_options,
    last_error_norm,
    make_env,
    make_oracle_policy,
    make_policy,
    method_label,
    planned_objective,
)
from deformnet_rl.scoring import cost_of, cost_reduction, results_table, step_ratios, step_table, summarise
from deformnet_rl.seeding import reseed_episode

__all__ = ["check_same_start_states", "choose_stop_check", "compare_methods", "compare_policies", "evaluate_checkpoint", "evaluate_policy", "noop_episodes",
           "save_episode_strip", "save_step_figure", "save_model_figures"]


@torch.no_grad()
def evaluate_policy(env, policy, episodes: int, max_steps: int, *, seed: int, desc: str = "evaluate",
                    options: list[dict] | None = None):
    """Run ``episodes`` closed-loop episodes; episode ``i`` is seeded ``seed + i`` for every policy.

    ``options``: reset options cycled over the episodes (episode ``i`` resets with ``options[i % len(options)]``),
    e.g. :func:`~deformnet_recipes.deformnet.deformnet_utils.episode_options`'s one goal each, so that every goal
    of the split is run as often; ``None``: the env draws each episode's goal from its seeded generator.

    The same seeds give the same goals (and lighting) to every policy compared, so rows of the results
    table are paired: each episode starts from the same state for every policy (checked,
    :func:`check_same_start_states`). Each episode is reseeded whole (:func:`deformnet_rl.seeding.reseed_episode`):
    the env, torch's generator, and the generators of their own that the fusion transform
    (:class:`~deformnet_rl.transforms.RGBDToPointCloud`) and the planner draw from, so episode ``i`` of a run and
    the same episode re-evaluated from the checkpoint in a fresh process see the same clouds and candidates, and
    every policy compared sees the same cloud of each start frame. ``policy=None`` acts uniformly at random in the
    action space.

    Returns:
        ``(episodes, trajectories)``: per episode the env's metrics after its last step (plus ``steps``,
        ``success``, ``unstable``, ``actions``), at its start state (``start_<metric>``,
        ``start_success``) and after every step (``per_step``: metric -> its start value, then one value
        per step), and per episode the ``(T+1, V, H, W, 3)`` views and the goal's views. A policy with the
        stop gate (``planning.stop_margin``) ends an episode before a step it writes ``stop=True`` for; its
        rows also hold ``predicted_gain`` (one per decision, the stopping one included) and ``stopped``, and
        with ``planning.stop_check`` ``predicted_gain_check`` (the other head's gain, one per decision).
    """
    stateful = policy is not None and hasattr(policy, "make_tensordict_primer")
    run_env = TransformedEnv(env, policy.make_tensordict_primer(), auto_unwrap=False) if stateful else env
    if options is not None and (not options or not all(isinstance(o, dict) for o in options)):
        raise ValueError(f"options: expected a non-empty list of reset-option dicts, got {options!r}")
    results, trajectories = [], []
    for i in tqdm(range(episodes), desc=desc, unit="episode"):
        # the env's draws, torch's generator (the RSSM's samples, the random policy) and the fusion transform's and
        # the planner's own generators: an episode depends on its seed alone, not on the episodes run before it
        reseed_episode(run_env, policy, seed + i)
        reset = {} if options is None else {"options": dict(options[i % len(options)])}
        td, first, logged, stopped = _run_episode(run_env, policy, max_steps, reset)
        last = td[-1]["next"] if td is not None else first
        row = {name: float(last[name]) for name in ENV_METRICS}
        row.update(steps=0 if td is None else int(td.shape[0]), success=bool(last["success"]),
                   unstable=False if td is None else bool(last["unstable"]),  # nothing ran: nothing blew up
                   actions=[] if td is None else td["action"].tolist())
        # the env's metrics at reset (the info-dict reader writes them into the root of the first step):
        # the No-op baseline of this seed
        row.update({f"start_{name}": float(first[name]) for name in ENV_METRICS},
                   start_success=bool(first["success"]))
        # the metrics at the start and after every step: which step helps and which undoes it
        row["per_step"] = {name: [float(first[name]), *([] if td is None else td["next", name].reshape(-1).tolist())]
                           for name in ENV_METRICS}
        if logged:  # a gated MPC policy (planning.stop_margin): its predicted gain(s) at every decision
            row.update(logged, stopped=stopped)
        results.append(row)
        views = first["rgb"][None] if td is None else torch.cat([td["rgb"][:1], td["next", "rgb"]], dim=0)
        trajectories.append({"views": views.numpy(), "goal": first["goal_rgb"].numpy(), "metrics": row})
    return results, trajectories


# what the stop gate of DeformNetMPCPolicy writes per decision: its gain, and with stop_check the other head's
GATE_KEYS = ("predicted_gain", "predicted_gain_check")


def _run_episode(env, policy, max_steps: int, reset: dict | None = None):
    """One episode from a reset, as ``EnvBase.rollout(max_steps, policy, break_when_any_done=True)`` runs it,
    except that it also ends, before acting, when the policy writes ``stop=True`` (the gate of
    :class:`~deformnet_rl.planners.DeformNetMPCPolicy`; ``rollout`` cannot skip a step).

    ``reset``: keyword arguments of the env's reset (``options``).

    Returns ``(steps, first, logged, stopped)``: the ``(T,)`` stacked steps (``None`` when it stopped
    before the first), the first step's root (the reset observation), each of :data:`GATE_KEYS` the policy
    wrote -> its value at every decision (empty without a gate) and whether the policy stopped it.
    """
    td = env.reset(**(reset or {}))
    first, steps, logged, stopped = None, [], {}, False
    for _ in range(max_steps):
        if policy is None:
            env.rand_action(td)
        else:
            td.update(policy(td))
        if first is None:
            first = td
        for key in GATE_KEYS:
            if key in td.keys():
                logged.setdefault(key, []).append(float(td[key].reshape(-1)[0]))
        if "stop" in td.keys() and bool(td["stop"].all()):
            stopped = True
            break
        td = env.step(td)
        steps.append(td.copy())
        if bool(td["next", "done"].any()):
            break
        td = env.step_mdp(td)
    if first is None:  # max_steps == 0
        first = td
    return (torch.stack(steps) if steps else None), first, logged, stopped


def noop_episodes(episodes: list[dict]) -> list[dict]:
    """The No-op baseline of evaluated episodes: each episode's start state, as an episode row."""
    return [{**{name: ep[f"start_{name}"] for name in ENV_METRICS}, "steps": 0, "success": ep["start_success"],
             "unstable": False, "actions": [], "per_step": {name: [ep[f"start_{name}"]] for name in ENV_METRICS}}
            for ep in episodes]


def check_same_start_states(results: dict, *, atol: float = 1e-6) -> None:
    """Raise ``RuntimeError`` unless every method started episode ``i`` from the same state.

    The No-op row and the paired intervals assume the start state depends on the seed only; a difference
    means the env's reset is not deterministic under ``set_seed`` and the comparison is not paired.
    """
    (ref_name, ref), *others = [(name, r["episodes"]) for name, r in results.items()]
    for name, episodes in others:
        if len(episodes) != len(ref):
            raise RuntimeError(f"{name} ran {len(episodes)} episodes, {ref_name} {len(ref)}: not paired")
        for i, (a, b) in enumerate(zip(ref, episodes, strict=True)):
            for metric in ENV_METRICS:
                key = f"start_{metric}"
                if abs(a[key] - b[key]) > atol:
                    raise RuntimeError(
                        f"episode {i}: {key} is {a[key]!r} for {ref_name} but {b[key]!r} for {name} (tolerance "
                        f"{atol:g}); the same seed must give the same start state for the No-op row to hold"
                    )


def compare_methods(cfg, env, encoder, world_model, label: str, *, strips_dir: Path | None = None, logger=None,
                    rungs: list[dict] | None = None):
    """Evaluate the configured planner over ``encoder`` and ``world_model`` (as ``label``) with
    :func:`compare_policies`. ``rungs``: the run's diagnostics rounds (``planning.stop_margin=auto``).

    The method's entry holds ``"objective"``, what the planner planned with (``planning.objective=auto`` resolved).
    A gated policy's entry also holds ``"gate"``: the margin it stopped at (``stop_margin``), ``stop_check``,
    and the model's ``one_step_error_norm`` when the rungs measured it (what ``auto`` resolves to, so
    ``scripts/stop_gate.py --margin auto`` can replay it on an evaluation run with ``stop_margin=-inf``)."""
    choice = None
    if cfg.planning.stop_check == "auto" and cfg.planner not in ("random", "sim_oracle"):
        choice = choose_stop_check(cfg, encoder, world_model, rungs=rungs)
        cfg = OmegaConf.merge(cfg, {"planning": {"stop_check": choice["stop_check"]}})
    policy = make_policy(cfg, encoder, world_model, env, rungs=rungs)
    results, table = compare_policies(cfg, env, {label: policy}, strips_dir=strips_dir, logger=logger)
    planned = planned_objective(policy)
    if planned is not None:
        results[label]["objective"] = planned  # what planning.objective=auto resolved to, or the one named
        if cfg.planning.objective == "auto":
            table += (f"\n\n{label}'s objective: {planned} (planning.objective=auto: the head that ranks the held-out "
                      "states against the train goals better)")
    if getattr(policy, "stop_margin", None) is not None:
        gate = results[label]["gate"] = {
            "stop_margin": policy.stop_margin, "stop_check": policy.stop_check,
            "one_step_error_norm": last_error_norm(rungs, world_model.embedding_dim),
        }
        if choice is not None:
            gate["stop_check_auto"] = choice
        source = " (auto: the model's one-step error norm)" if cfg.planning.stop_margin == "auto" else ""
        abstain = getattr(policy, "abstain", None)
        if abstain is not None:  # planning.abstain: what it read, and whether it stopped every episode
            gate["abstain"] = abstain
            table += (f"\n\n{label} {'abstained' if abstain['abstained'] else 'acted'} (planning.abstain): the lower end "
                      f"of the planning head's imagined train-goal rank correlation is {abstain['low']:+.2f}"
                      + (", not above 0, so every episode stopped before acting" if abstain["abstained"] else " > 0"))
        if gate["stop_margin"] == float("inf"):
            line = "infinite (planning.abstain): every episode stops before its first action"
        elif gate["stop_margin"] == float("-inf"):
            line = ("open (margin -inf): the predicted gain" + (" of both heads" if gate["stop_check"] else "")
                    + " logged at every step, no episode stopped")
        else:
            line = (f"margin {gate['stop_margin']:.3g}{source}"
                    + (", and the other head must expect a gain too (stop_check)" if gate["stop_check"] else ""))
        norm = gate["one_step_error_norm"]
        table += (f"\n\n{label}'s stop gate: {line}"
                  + (f"; one-step error norm {norm:.3g}" if norm is not None and not source else ""))
        if choice is not None:
            table += (f"\n\n{label}'s check {'kept' if choice['stop_check'] else 'dropped'} (planning.stop_check=auto): "
                      f"mean {choice['cost_metric']} on the train goals {choice['with_check']:.4g} with the check, "
                      f"{choice['without_check']:.4g} without ({choice['episodes']} episodes each, seed "
                      f"{choice['seed']})")
    return results, table


def choose_stop_check(cfg, encoder, world_model, *, rungs: list[dict] | None = None, env=None) -> dict:
    """``planning.stop_check=auto``: keep the gate's check unless the closed loop on the **train goals** ends
    lower without it.

    Both policies run ``evaluation.episodes`` episodes on the train goals, episode ``i`` seeded ``seed + 1000 +
    i`` for both (the seeds the test evaluation uses, on the other split), each on a new env, ``make_env(cfg,
    goal_split="train", seed=cfg.seed + 1000)``, so the choice is what ``deformnet-rl evaluate
    evaluation.goal_split=train planning.stop_check=true|false`` on the saved model shows. A new env each was
    needed before the evaluation reseeded every episode whole (:func:`deformnet_rl.seeding.reseed_episode`): the
    fusion's generator ran on across episodes, so a second policy on the same env saw other subsets of the same
    frames (measured on Poke s0: 0.154 ×100 CD without the check on a new env, 0.170 after the run with it); it is
    kept, so each option is also its own process's first. Ties keep the check. ``env``: one env for both (tests).

    Returns ``{"stop_check", "with_check", "without_check", "cost_metric", "episodes", "seed"}``: the choice and
    the two mean costs it compared.

    Raises:
        ValueError: the gate is off (``planning.stop_margin=null``), so there is no check to choose.
    """
    if cfg.planning.stop_margin is None:
        raise ValueError("planning.stop_check=auto chooses the check of the stop gate, which planning.stop_margin=null "
                         "turns off; set planning.stop_margin (e.g. 0) or planning.stop_check=false")
    seed, metrics = cfg.seed + 1000, list(cfg.task.metrics)
    means, cost_name = {}, None
    for check in (True, False):
        run_env = make_env(cfg, goal_split="train", seed=seed) if env is None else env
        run_cfg = OmegaConf.merge(cfg, {"planning": {"stop_check": check}})
        policy = make_policy(run_cfg, encoder, world_model, run_env, rungs=rungs)
        rows, _ = evaluate_policy(run_env, policy, cfg.evaluation.episodes, cfg.env.max_steps, seed=seed,
                                  desc=f"stop_check=auto (train goals, check {'on' if check else 'off'})",
                                  options=episode_options(cfg, run_env, "train"))
        costs = [cost_of(r, metrics) for r in rows]
        cost_name = costs[0][0]
        means[check] = float(np.mean([c for _, c in costs]))
    return {"stop_check": not means[False] < means[True], "with_check": means[True], "without_check": means[False],
            "cost_metric": cost_name, "episodes": int(cfg.evaluation.episodes), "seed": seed}


def compare_policies(cfg, env, policies: dict, *, strips_dir: Path | None = None, logger=None):
    """Evaluate ``policies`` (name -> TorchRL policy; the first is the method the table is about) and, if
    ``evaluation.compare_random``, a random policy (and the simulator oracle where the task has one and
    ``evaluation.compare_oracle``) on the same goals and seeds, against the No-op baseline (each episode's
    start state). Every recipe scores through this function, so every table has the same rows and units.

    Every method's ``"reduction"`` is the fraction of the No-op cost it removes
    (:func:`deformnet_rl.scoring.cost_reduction`, cost chosen by :func:`deformnet_rl.scoring.cost_of`).

    Returns:
        ``(results, table)``: per method (the first policy, ``"No-op"``, the other policies, ``"Random"``, in
        this order) its summary, episodes and reduction, and one Markdown table of all rows
        (:func:`deformnet_rl.scoring.results_table`). With ``strips_dir`` and ``evaluation.video``, each
        evaluated method's first episode is saved as PNG + GIF.

    Raises:
        RuntimeError: two methods started an episode of the same seed from different states.
    """
    methods = dict(policies)
    label = next(iter(methods))
    if cfg.evaluation.compare_random and "Random" not in methods and cfg.planner != "random":
        methods["Random"] = None
    if cfg.evaluation.compare_oracle and cfg.planner != "sim_oracle":
        oracle = make_oracle_policy(cfg, env, required=False)
        if oracle is not None:
            methods["Oracle (iCEM on the true simulator)"] = oracle
    seed, metrics = cfg.seed + 1000, list(cfg.task.metrics)
    evaluated = {}
    for name, policy in methods.items():
        episodes, trajectories = evaluate_policy(env, policy, cfg.evaluation.episodes, cfg.env.max_steps,
                                                 seed=seed, desc=f"evaluate ({name})",
                                                 options=episode_options(cfg, env, cfg.evaluation.goal_split))
        evaluated[name] = {"episodes": episodes}
        if strips_dir is not None and cfg.evaluation.video and trajectories:
            save_episode_strip(trajectories[0], strips_dir / f"episode_{name.split()[0].lower()}.png",
                               logger=logger, tag=f"evaluation/{name}")
    check_same_start_states(evaluated)
    # rows: the method, then its baseline (start states of the same seeds), then the other policies
    episodes_of = {label: evaluated[label]["episodes"], "No-op": noop_episodes(evaluated[label]["episodes"]),
                   **{name: r["episodes"] for name, r in evaluated.items() if name != label}}
    noop_costs = [cost_of(ep, metrics)[1] for ep in episodes_of["No-op"]]
    cost_name = cost_of(episodes_of["No-op"][0], metrics)[0]
    results = {}
    for name, episodes in episodes_of.items():
        reduction = cost_reduction([cost_of(ep, metrics)[1] for ep in episodes], noop_costs, seed=cfg.seed)
        results[name] = {"summary": summarise(episodes, metrics, cfg.task.table_scale), "episodes": episodes,
                         "reduction": {**reduction, "cost_metric": cost_name}}
    table = results_table(results, metrics, cost_name, num_episodes=cfg.evaluation.episodes, seed=seed)
    # per-step ratios need a positive No-op cost (start states that already meet the goal have none)
    if cfg.env.max_steps > 1 and float(np.mean(noop_costs)) > 0:
        table += ("\n\nMean cost after each step, divided by the No-op cost (the same episodes):\n\n"
                  + step_table(results, metrics, cfg.env.max_steps))
        if strips_dir is not None:
            save_step_figure(step_ratios(results, metrics, cfg.env.max_steps), cost_name, cfg.evaluation.episodes,
                             Path(strips_dir) / "cost_by_step.png", logger=logger)
    return results, table


def save_step_figure(ratios: dict, cost_name: str, episodes: int, path: Path, *, logger=None) -> Path:
    """``cost_by_step.png``: each method's mean cost at the start and after every step, divided by the
    No-op cost (``ratios``: :func:`deformnet_rl.scoring.step_ratios`); the No-op line is 1."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.axhline(1.0, color="0.5", linestyle="--", label="No-op")
    for name, r in ratios.items():
        ax.plot(range(len(r)), r, marker="o", label=name)
    ax.set_xlabel("step")
    ax.set_ylabel(f"mean {cost_name} / No-op")
    ax.set_title(f"cost after each step ({episodes} episodes)", fontsize=9)
    ax.legend(fontsize=7)
    return save_figure(fig, path, "evaluation/cost_by_step", logger=logger)


def save_episode_strip(trajectory: dict, path: Path, *, logger=None, tag: str = "episode") -> Path:
    """A PNG grid (rows: views, columns: steps, last column: the goal) and a GIF of one episode; logged as a
    video to wandb when the logger is a ``WandbLogger``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views, goal = trajectory["views"], trajectory["goal"]
    steps, num_views = views.shape[:2]
    fig, axes = plt.subplots(num_views, steps + 1, figsize=(1.6 * (steps + 1), 1.6 * num_views), squeeze=False)
    for v in range(num_views):
        for t in range(steps):
            axes[v, t].imshow(views[t, v])
            if v == 0:
                axes[v, t].set_title("start" if t == 0 else f"step {t}", fontsize=8)
        axes[v, steps].imshow(goal[v])
        if v == 0:
            axes[v, steps].set_title("goal", fontsize=8)
    for ax in axes.flat:
        ax.set_axis_off()
    m = trajectory["metrics"]
    fig.suptitle(f"CD {m['chamfer_distance'] * 100:.2f} cm, SIoU {m['soft_iou']:.2f}", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    # the episode as an animated GIF (views side by side, then the goal), viewable anywhere
    from PIL import Image

    frames = [np.concatenate([*views[t], np.full_like(goal[0][:, :4], 255), *goal], axis=1) for t in range(steps)]
    gif = path.with_suffix(".gif")
    Image.fromarray(frames[0]).save(gif, save_all=True, append_images=[Image.fromarray(f) for f in frames[1:]],
                                    duration=700, loop=0)
    if logger is not None and type(logger).__name__ == "WandbLogger":
        video = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)[None]  # (1, T, C, H, W)
        try:
            logger.log_video(tag, video, fps=2)
        except Exception as err:  # noqa: BLE001 - a missing video codec must not lose the results
            print(f"video logging skipped ({type(err).__name__}: {err}); the episode is in {gif}")
    return path


def evaluate_checkpoint(checkpoint: str, overrides: list[str]) -> dict:
    """Rebuild the models of a recipe checkpoint and run its closed-loop evaluation again.

    ``overrides`` are ``key=value`` strings applied to the checkpoint's config; unknown keys are errors.
    ``task=<name>`` only checks that the checkpoint was trained on that task (its models fit no other).
    Results go to ``<checkpoint folder>/evaluate/`` (``evaluate_2/``, ``evaluate_3/``, ... when taken, so one
    evaluation never overwrites another), or to ``output_dir=DIR`` when given (a folder that already holds an
    evaluation's ``metrics.json`` is refused), with ``overrides.yaml`` naming the checkpoint and the overrides,
    and the first episode of each method as PNG + GIF when ``evaluation.video``.

    Raises:
        ValueError: a malformed or unknown override, ``task=`` naming another task than the checkpoint's,
            or a value ``validate_config`` rejects (e.g. an ``evaluation.goal_split`` that does not exist), or an
            ``output_dir`` that already holds an evaluation.
    """
    import yaml
    from omegaconf import OmegaConf

    from deformnet_recipes.deformnet.deformnet_utils import (
        checkpoint_config,
        make_env,
        trained_models,
        validate_config,
        write_results,
    )
    from deformnet_rl.checkpoint import load_checkpoint

    state = load_checkpoint(checkpoint)
    cfg = checkpoint_config(state)
    OmegaConf.set_struct(cfg, True)
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected key=value")
        key, value = item.split("=", 1)
        if key == "task":
            if value != cfg.task.name:
                raise ValueError(f"task={value!r}: the checkpoint {checkpoint} was trained on task "
                                 f"{cfg.task.name!r}; evaluate it on {cfg.task.name!r} or pass a checkpoint of "
                                 f"{value!r}")
            continue
        if OmegaConf.select(cfg, key, default="__missing__") == "__missing__":
            raise ValueError(f"unknown config key {key!r} in override {item!r}")
        OmegaConf.update(cfg, key, yaml.safe_load(value), merge=False)  # "3" -> 3, "null" -> None, as hydra
    validate_config(cfg)
    if any(item.split("=", 1)[0] == "output_dir" for item in overrides):
        out = Path(cfg.output_dir)
        if (out / "metrics.json").exists():
            raise ValueError(f"output_dir={out}: it already holds an evaluation (metrics.json); pass another folder, "
                             "or none for <checkpoint folder>/evaluate*/ (nothing was overwritten)")
    else:
        out = _free_evaluation_dir(Path(checkpoint).parent)
    env = make_env(cfg, goal_split=cfg.evaluation.goal_split, seed=cfg.seed + 1000)
    encoder, _, world_model = trained_models(cfg, state, env)
    out.mkdir(parents=True, exist_ok=True)
    (out / "overrides.yaml").write_text(yaml.safe_dump({"checkpoint": str(checkpoint), "overrides": list(overrides)}))
    results, table = compare_methods(cfg, env, encoder, world_model, method_label(cfg), strips_dir=out,
                                     rungs=state.get("diagnostics"))
    write_results(out, results, table, {})
    print(table)
    print(f"results: {out}")
    return results


def _free_evaluation_dir(run_dir: Path) -> Path:
    """``evaluate/``, or ``evaluate_2/``, ``evaluate_3/``, ... if taken: an evaluation never overwrites another."""
    out, n = run_dir / "evaluate", 1
    while out.exists():
        n += 1
        out = run_dir / f"evaluate_{n}"
    return out


@torch.no_grad()
def save_model_figures(path: Path, encoder, renderer, world_model, storage, max_steps: int, *, logger=None,
                       step: int = 0) -> Path:
    """NeRF renders against the ground truth, and imagined future frames decoded by the NeRF (one PNG).

    Takes the first stored trajectory: row 1 is the camera image (view 0) at every step; row 2 the NeRF
    render of the cloud observed at that step; row 3 the RSSM's open-loop imagination from the first
    observation under the recorded actions, its predicted embeddings ``[e_d | e_a]`` decoded by the NeRF.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from deformnet_rl.representation import render_latents, render_views

    n = min(max_steps, len(storage))
    traj = storage[torch.arange(n)]
    ids = traj["collector", "traj_ids"]
    n = int((ids == ids[0]).sum())
    traj = traj[:n]
    K, T = traj["intrinsics"][0], traj["extrinsics"][0]
    H, W = traj["rgb"].shape[-3:-1]
    truth = [traj["rgb"][0, 0]] + [traj["next", "rgb"][t, 0] for t in range(n)]
    clouds = [traj["point_cloud"][0]] + [traj["next", "point_cloud"][t] for t in range(n)]
    recon = [render_views(encoder, renderer, c, K[:1], T[:1], H, W)["rgb"][0] for c in clouds]
    was = world_model.training
    world_model.eval()
    e0 = encoder.eval()(clouds[0][None])[0]
    imagined = world_model.open_loop(e0, traj["action"][None].float())[0]
    world_model.train(was)
    observed_e_a = encoder(clouds[0][None])[2][0]  # lighting is fixed within an episode

    def decode(e):
        e_d, e_a = encoder.latents_from_embedding(e)
        return render_latents(renderer, e_d, observed_e_a if e_a is None else e_a, K[:1], T[:1], H, W)["rgb"][0]

    dreams = [recon[0]] + [decode(e) for e in imagined]
    fig, axes = plt.subplots(3, n + 1, figsize=(1.7 * (n + 1), 5.3), squeeze=False)
    for t in range(n + 1):
        for row, image in enumerate((truth[t], recon[t], dreams[t])):
            axes[row, t].imshow(torch.as_tensor(image).float().div(255 if image.dtype == torch.uint8 else 1).clamp(0, 1).numpy())
            axes[row, t].set_axis_off()
        axes[0, t].set_title("start" if t == 0 else f"step {t}", fontsize=8)
    for row, label in enumerate(("camera", "NeRF of the observed cloud", "imagined (RSSM -> NeRF)")):
        axes[row, 0].text(-0.1, 0.5, label, transform=axes[row, 0].transAxes, rotation=90, ha="right",
                          va="center", fontsize=7)
    return save_figure(fig, path, "figures/nerf_and_imagination", logger=logger, step=step)


def save_figure(fig, path: Path, tag: str, *, logger=None, step: int = 0) -> Path:
    """Write a matplotlib figure as PNG, close it, and log it under ``tag`` when the logger is wandb's."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    if logger is not None and type(logger).__name__ == "WandbLogger":
        import wandb

        logger.experiment.log({tag: wandb.Image(str(path))}, step=step)
    return path

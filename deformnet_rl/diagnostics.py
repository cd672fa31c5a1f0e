"""Is each rung of DeformNet learning? One measurement per rung, each against its trivial baseline.

Every function takes held-out data (frames the models were not trained on) and returns plain floats, so a
training loop can log them, store them in a results file and plot them:

* :func:`nerf_diagnostics`: PSNR over the object pixels and IoU of the rendered opacity mask against the
  object mask, against rendering the background only (what a NeRF that learned nothing but the table gives);
* :func:`encoder_diagnostics`: Spearman rank correlation between embedding distances and true Chamfer
  distances over pairs of states (0 for an encoder blind to shape);
* :func:`dynamics_diagnostics`: k-step open-loop embedding error of the RSSM, against copying the last
  embedding (a model that predicts no change);
* :func:`reward_diagnostics`: Spearman rank correlation between the predicted reward and the true negative
  cost over (state, goal) pairs (0 for a reward head that ignores the state or the goal);
* :func:`imagined_diagnostics`: the planner's question, on imagined states: does each head (the distance to the
  goal's embedding, the reward head), read on the model's k-step open-loop prediction under the recorded
  actions, rank the true change of cost those actions made (0 for a model that cannot tell a helpful action from a
  harmful one)?

The object mask of a pixel is "its depth return lies inside the workspace box"
(:func:`deformnet_rl.objectives.nerf_loss.object_mask`).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy import sparse
from scipy.spatial import cKDTree
from scipy.stats import rankdata, spearmanr
from tensordict import TensorDict

from deformnet_rl import cameras
from deformnet_rl.latent_dynamics import LatentDynamicsEnsemble
from deformnet_rl.modules.rendering import NeRFRenderer, rays_through_pixels, render_rays
from deformnet_rl.objectives.nerf_loss import object_mask, validate_views

__all__ = [
    "nerf_diagnostics",
    "encoder_diagnostics",
    "encoder_rank_difference",
    "goal_distance_diagnostics",
    "dynamics_diagnostics",
    "one_step_error_norm",
    "reward_diagnostics",
    "imagined_diagnostics",
    "pairwise_chamfer",
    "pairwise_d2cd",
    "pairwise_soft_iou",
]


def _need(n: int, what: str, minimum: int) -> None:
    if n < minimum:
        raise ValueError(f"{what}: needs at least {minimum} held-out samples, got {n}")


def _spearman(x, y) -> float:
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return 0.0  # a constant prediction carries no ranking
    return float(spearmanr(x, y).statistic)


def _psnr(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-10))


@torch.no_grad()
def nerf_diagnostics(encoder, renderer: NeRFRenderer, point_cloud, rgb, depth, intrinsics, extrinsics, bounds,
                     *, opacity_threshold: float = 0.5, chunk_size: int = 8192) -> dict[str, float]:
    """Object PSNR and mask IoU of the NeRF renders of held-out frames, and the background-only baseline.

    Args:
        encoder: ``cloud (B, N, 6) -> (embedding, e_d, e_a)``.
        renderer: the conditional NeRF renderer trained with it.
        point_cloud: ``(B, N, 6)``; rgb: ``(B, V, H, W, 3)`` uint8 or float; depth: ``(B, V, H, W, 1)``;
            intrinsics ``(B, V, 3, 3)``, extrinsics ``(B, V, 4, 4)`` camera-to-world.
        bounds: ``(lo, hi)`` workspace box that defines the object pixels.
        opacity_threshold: a pixel is rendered as object when its opacity exceeds this.

    Returns:
        ``object_psnr`` / ``object_psnr_background`` (dB over the object pixels, the model's and the
        background-only render's), ``mask_iou`` / ``mask_iou_background`` (the latter 0 by construction),
        ``psnr`` (all pixels) and ``object_fraction`` (share of object pixels).

    Raises:
        ValueError: no frames, or no object pixel in any of them.
    """
    rgb, K, T = validate_views(rgb, intrinsics, extrinsics)
    B, V, H, W = rgb.shape[:4]
    _need(B, "nerf_diagnostics", 1)
    was = (encoder.training, renderer.training)
    encoder.eval(), renderer.eval()
    try:
        _, e_d, e_a = encoder(point_cloud)
        uv = cameras.pixel_coordinates(H, W, dtype=rgb.dtype).reshape(H * W, 2)
        o, d, s = rays_through_pixels(K, T, uv)  # (B, V, HW, *)
        o, d, s = o.reshape(B, V * H * W, 3), d.reshape(B, V * H * W, 3), s.reshape(B, V * H * W)
        out = render_rays(renderer, o, d, e_d[:, None, :].expand(B, V * H * W, -1),
                          e_a[:, None, :].expand(B, V * H * W, -1), s, chunk_size=chunk_size)
    finally:
        encoder.train(was[0]), renderer.train(was[1])
    mask = object_mask(torch.as_tensor(depth, dtype=rgb.dtype).reshape(B, V * H * W), o, d, s, bounds)
    if not bool(mask.any()):
        raise ValueError("nerf_diagnostics: no pixel of these frames sees the workspace box; check bounds and depth")
    target = rgb.reshape(B, V * H * W, 3)
    background = renderer.background_color.to(rgb.dtype)
    err = (out["rgb"] - target).pow(2).mean(-1)
    err_bg = (background - target).pow(2).mean(-1)
    rendered = out["opacity"] > opacity_threshold
    iou = float((rendered & mask).sum()) / max(float((rendered | mask).sum()), 1.0)
    return {
        "object_psnr": _psnr(float(err[mask].mean())),
        "object_psnr_background": _psnr(float(err_bg[mask].mean())),
        "mask_iou": iou,
        "mask_iou_background": 0.0,
        "psnr": _psnr(float(torch.where(mask, err, (out["rgb"] - background).pow(2).mean(-1)).mean())),
        "object_fraction": float(mask.float().mean()),
    }


def pairwise_chamfer(particles_a, particles_b) -> np.ndarray:
    """``(A, B)`` Chamfer distances (metres) between every pair of two stacks of particle sets.

    The same value as :func:`deformnet_rl.metrics.chamfer_distance` for each pair (exact nearest
    neighbours from k-d trees), computed with one tree per set instead of two per pair: each set of ``b`` is
    queried with every point of ``a`` at once and each set of ``a`` with every point of ``b``, so the
    ``A * B`` pairs cost ``A + B`` tree builds and as many batched queries (for the relabeling pool,
    thousands of stored states against 64 goals, that was the slow part); the queries use every core.
    """
    a, b = _particle_stacks(particles_a, particles_b, "pairwise_chamfer")
    return _directed(a, b) + _directed(b, a).T


def pairwise_d2cd(particles_a, particles_b) -> np.ndarray:
    """``(A, B)`` D2CD (metres) from every set of ``a`` to every set of ``b`` taken as the target point set: the
    mean distance of a point of ``a[i]`` to its nearest point of ``b[j]``, :func:`deformnet_rl.metrics.d2cd` with a
    point target, one half of :func:`pairwise_chamfer`. Not symmetric."""
    return _directed(*_particle_stacks(particles_a, particles_b, "pairwise_d2cd"))


def _particle_stacks(particles_a, particles_b, name: str) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(torch.as_tensor(particles_a, dtype=torch.float64))
    b = np.asarray(torch.as_tensor(particles_b, dtype=torch.float64))
    if a.ndim != 3 or b.ndim != 3 or a.shape[-1] != 3 or b.shape[-1] != 3:
        raise ValueError(f"{name}: expected two (n, P, 3) stacks, got {a.shape} and {b.shape}")
    return a, b


def _directed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(A, B)``: the mean nearest-neighbour distance from the points of ``a[i]`` to those of ``b[j]``; one k-d
    tree per set of ``b``, queried with every point of ``a`` at once."""
    (A, P, _), B = a.shape, b.shape[0]
    flat_a = a.reshape(-1, 3)
    out = np.empty((A, B))
    for j in range(B):
        out[:, j] = cKDTree(b[j]).query(flat_a, k=1, workers=-1)[0].reshape(A, P).mean(1)
    return out


@torch.no_grad()
def encoder_diagnostics(encoder, point_cloud, particles, *, latent: str = "deformation") -> dict[str, float]:
    """Rank correlation between embedding distance and true Chamfer distance over all pairs of states.

    Args:
        encoder: ``cloud (B, N, 6) -> (embedding, e_d, e_a)``.
        point_cloud: ``(B, N, 6)`` held-out clouds; particles: ``(B, P, 3)`` their true particles.
        latent: ``"deformation"`` (e_d, the shape latent) or ``"embedding"`` (all of it).

    Returns:
        ``embedding_cd_spearman`` (baseline 0) and ``pairs``.
    """
    B = point_cloud.shape[0]
    _need(B, "encoder_diagnostics", 3)
    dist = _embedding_distances(encoder, point_cloud, latent)
    cd = pairwise_chamfer(particles, particles)
    iu = np.triu_indices(B, k=1)
    return {"embedding_cd_spearman": _spearman(dist[iu], cd[iu]), "pairs": int(iu[0].size)}


def _embedding_distances(encoder, point_cloud, latent: str) -> np.ndarray:
    was = encoder.training
    encoder.eval()
    with torch.no_grad():
        embedding, e_d, _ = encoder(point_cloud)
    encoder.train(was)
    z = (e_d if latent == "deformation" else embedding).double()
    return torch.cdist(z, z).numpy()


def encoder_rank_difference(encoder_a, encoder_b, point_cloud, particles, *, latent: str = "deformation",
                            samples: int = 2000, seed: int = 0) -> dict[str, float]:
    """Is encoder B's ranking of states by true CD better than encoder A's, beyond the held-out set's noise?

    Both encoders embed the same held-out states; each one's :func:`encoder_diagnostics` correlation is computed
    on the same pairs, and the difference ``rho_b - rho_a`` gets a paired 95% bootstrap interval over states
    (states drawn with replacement, every pair of two different draws of different states counted). This is
    the comparison ``representation.rounds=best`` makes between two rounds, with its noise: the held-out set
    is small (2 trajectories of 6 states give 66 pairs), and pairs that share a state are not independent,
    so the states, not the pairs, are resampled.

    Args:
        encoder_a, encoder_b: ``cloud (B, N, 6) -> (embedding, e_d, e_a)``.
        point_cloud: ``(B, N, 6)`` held-out clouds; particles: ``(B, P, 3)`` their true particles.
        samples: bootstrap resamples; seed: their generator's seed.

    Returns:
        ``rho_a``, ``rho_b``, ``difference`` (``rho_b - rho_a``), its ``low`` and ``high`` 2.5/97.5
        percentiles, and ``states``.
    """
    B = point_cloud.shape[0]
    _need(B, "encoder_rank_difference", 4)
    if samples < 100:
        raise ValueError(f"encoder_rank_difference: samples={samples}: use at least 100 resamples")
    dist_a = _embedding_distances(encoder_a, point_cloud, latent)
    dist_b = _embedding_distances(encoder_b, point_cloud, latent)
    cd = pairwise_chamfer(particles, particles)
    iu = np.triu_indices(B, k=1)
    rho_a, rho_b = _spearman(dist_a[iu], cd[iu]), _spearman(dist_b[iu], cd[iu])
    rng = np.random.default_rng(seed)
    diffs = np.empty(samples)
    for n in range(samples):
        draw = rng.integers(0, B, B)
        i, j = draw[iu[0]], draw[iu[1]]
        keep = i != j  # a state paired with itself has distance 0 under every encoder
        i, j = i[keep], j[keep]
        diffs[n] = _spearman(dist_b[i, j], cd[i, j]) - _spearman(dist_a[i, j], cd[i, j])
    low, high = np.percentile(diffs, [2.5, 97.5])
    return {"rho_a": rho_a, "rho_b": rho_b, "difference": rho_b - rho_a, "low": float(low), "high": float(high),
            "states": int(B)}


def goal_distance_diagnostics(embeddings, goal_embeddings, true_costs) -> dict[str, float]:
    """Does the distance to a goal's embedding rank states by their true cost to that goal?

    This is the planner's own objective (``objective="embedding_distance"``: a step's reward is
    ``-|e - e_g|``), read on observed states, so no model error enters: what it ranks wrongly here, no
    dynamics model can plan right.

    Args:
        embeddings: ``(S, E)`` embeddings of held-out states; goal_embeddings: ``(G, E)``.
        true_costs: ``(S, G)`` the task's true cost of each state against each goal.

    Returns:
        ``goal_spearman`` (of ``-distance`` with ``-cost`` over all (state, goal) pairs; baseline 0),
        ``goal_spearman_within_goal`` (the mean over goals of the correlation across states) and ``pairs``.
    """
    z = torch.as_tensor(embeddings).double()
    g = torch.as_tensor(goal_embeddings).double()
    costs = np.asarray(true_costs, dtype=np.float64)
    if z.ndim != 2 or g.ndim != 2 or z.shape[1] != g.shape[1]:
        raise ValueError(f"goal_distance_diagnostics: expected embeddings (S, E) and goal_embeddings (G, E), got "
                         f"{tuple(z.shape)} and {tuple(g.shape)}")
    if costs.shape != (z.shape[0], g.shape[0]):
        raise ValueError(f"goal_distance_diagnostics: true_costs: expected shape {(z.shape[0], g.shape[0])}, got "
                         f"{costs.shape}")
    _need(z.shape[0], "goal_distance_diagnostics", 3)
    distance = torch.cdist(z, g).numpy()  # (S, G)
    within = [_spearman(-distance[:, k], -costs[:, k]) for k in range(costs.shape[1])]
    return {"goal_spearman": _spearman(-distance.ravel(), -costs.ravel()),
            "goal_spearman_within_goal": float(np.mean(within)), "pairs": int(costs.size)}


@torch.no_grad()
def dynamics_diagnostics(world_model, embeddings: torch.Tensor, actions: torch.Tensor) -> dict[str, float]:
    """k-step open-loop embedding error of the dynamics model against copying the last embedding, k = 1..T.

    From the first embedding of each held-out trajectory the model (``world_model.open_loop``: the RSSM's
    prior from the first posterior, or a :class:`~deformnet_rl.latent_dynamics.LatentDynamicsEnsemble`) is
    rolled out under the recorded actions and its predicted embeddings are compared with the observed ones.
    The keys keep the ``rssm_`` prefix for either model.

    Args:
        embeddings: ``(B, T + 1, E)`` observed embeddings ``e_0 .. e_T``; actions: ``(B, T, A)``.

    Returns:
        ``rssm_error_k{k}`` and ``copy_error_k{k}`` (mean squared error per embedding entry), and
        ``rssm_over_copy`` (their ratio averaged over k; below 1 means the model predicts change); for an RSSM
        also ``rssm_error_k0``, the embedding head's decoding of the initial posterior against ``e_0`` (the
        latent a planner starts an episode from; see ``DeformNetDynamicsLoss(decode_initial=...)``).
    """
    B, T1, _ = embeddings.shape
    _need(B, "dynamics_diagnostics", 1)
    if T1 < 2 or actions.shape[:2] != (B, T1 - 1):
        raise ValueError(f"dynamics_diagnostics: expected embeddings (B, T+1, E) and actions (B, T, A), got "
                         f"{tuple(embeddings.shape)} and {tuple(actions.shape)}")
    was = world_model.training
    world_model.eval()
    predicted = world_model.open_loop(embeddings[:, 0], actions.float())
    out, ratios = {}, []
    if hasattr(world_model, "initial_posterior"):
        _, state, belief = world_model.initial_posterior(embeddings[:, 0])
        decoded = world_model.embedding_predictor(belief, state)
        out["rssm_error_k0"] = float((decoded - embeddings[:, 0]).pow(2).mean())
    world_model.train(was)
    for k in range(1, T1):
        model = float((predicted[:, k - 1] - embeddings[:, k]).pow(2).mean())
        copy = float((embeddings[:, 0] - embeddings[:, k]).pow(2).mean())
        out[f"rssm_error_k{k}"], out[f"copy_error_k{k}"] = model, copy
        ratios.append(model / max(copy, 1e-12))
    out["rssm_over_copy"] = float(np.mean(ratios))
    return out


def one_step_error_norm(dynamics: dict[str, float], embedding_dim: int) -> float:
    """The root-mean-square length of the model's one-step embedding error, ``sqrt(E * rssm_error_k1)``.

    ``dynamics`` is :func:`dynamics_diagnostics`'s output (or a diagnostics round's ``rssm/`` entries without
    the prefix) and ``embedding_dim`` the size ``E`` of the embedding the model predicts. The distance of a
    predicted embedding to a goal's is off by at most the length of its error (the triangle inequality), so a
    predicted gain in embedding distance smaller than this is within the model's typical error on held-out
    data: ``planning.stop_margin=auto`` stops there (:class:`~deformnet_rl.planners.DeformNetMPCPolicy`).

    Raises:
        ValueError: no finite, non-negative ``rssm_error_k1``, or ``embedding_dim`` not a positive int.
    """
    if isinstance(embedding_dim, bool) or not isinstance(embedding_dim, int) or embedding_dim < 1:
        raise ValueError(f"one_step_error_norm: embedding_dim: expected a positive int, got {embedding_dim!r}")
    error = dynamics.get("rssm_error_k1")
    if error is None:
        raise ValueError("one_step_error_norm: no 'rssm_error_k1' (the one-step error of dynamics_diagnostics) in "
                         f"{sorted(dynamics)}")
    error = float(error)
    if not np.isfinite(error) or error < 0:
        raise ValueError(f"one_step_error_norm: rssm_error_k1 is {error!r}; expected a finite mean squared error")
    return float(np.sqrt(embedding_dim * error))


@torch.no_grad()
def reward_diagnostics(world_model, embeddings: torch.Tensor, actions: torch.Tensor, goal_embeddings: torch.Tensor,
                       true_costs) -> dict[str, float]:
    """Rank correlation between predicted reward and true ``-cost`` over (state, goal) pairs.

    The latent of each held-out state is the posterior filtered along its trajectory (as at acting time);
    the reward head is evaluated on it against every goal.

    Args:
        embeddings: ``(B, T + 1, E)`` observed embeddings of held-out trajectories; actions ``(B, T, A)``.
        goal_embeddings: ``(G, E_g)`` goals.
        true_costs: ``(B, T, G)`` true cost of state ``t + 1`` of trajectory ``b`` against goal ``g``.

    Returns:
        ``reward_spearman`` over all pairs (baseline 0), ``reward_spearman_within_goal`` (mean over goals of
        the correlation across states: does it rank states for a fixed goal?) and ``pairs``.
    """
    B, T1, E = embeddings.shape
    G = goal_embeddings.shape[0]
    costs = np.asarray(true_costs, dtype=np.float64)
    if costs.shape != (B, T1 - 1, G):
        raise ValueError(f"reward_diagnostics: true_costs: expected shape {(B, T1 - 1, G)}, got {costs.shape}")
    _need(B * (T1 - 1), "reward_diagnostics", 2)
    was = world_model.training
    world_model.eval()
    predicted = np.empty((B, T1 - 1, G))
    if isinstance(world_model, LatentDynamicsEnsemble):  # its state is the embedding: the head reads it directly
        def head(goal):
            return world_model.reward(embeddings[:, 1:], goal)
    else:
        data = TensorDict({"embedding": embeddings[:, :-1], "action": actions.float(),
                           "next": {"embedding": embeddings[:, 1:]}}, [B, T1 - 1])
        post = world_model.observe(data)
        belief, state = post["next", "belief"], post["next", "state"]  # (B, T, *)

        def head(goal):
            return world_model.reward_predictor(belief, state, goal)
    for g in range(G):
        predicted[..., g] = head(goal_embeddings[g].expand(B, T1 - 1, -1))[..., 0].numpy()
    world_model.train(was)
    within = [_spearman(predicted[..., g].ravel(), -costs[..., g].ravel()) for g in range(G)]
    return {"reward_spearman": _spearman(predicted.ravel(), -costs.ravel()),
            "reward_spearman_within_goal": float(np.mean(within)), "pairs": int(costs.size)}

def _window(x: torch.Tensor, offset: int, length: int) -> torch.Tensor:
    """``x[:, offset:offset + length]`` of a ``(B, T, ...)`` tensor, flattened to ``(B * length, ...)``."""
    return x[:, offset:offset + length].reshape(x.shape[0] * length, *x.shape[2:])


@torch.no_grad()
def imagined_diagnostics(world_model, embeddings: torch.Tensor, actions: torch.Tensor, goal_embeddings: torch.Tensor,
                         true_costs, horizon: int, *, samples: int = 0, seed: int = 0) -> dict[str, float]:
    """Do the planner's two objectives rank what the recorded actions did, read on **imagined** states?

    A planner scores candidate action sequences from the latent it stands in by the model's open-loop
    prediction, so the rungs on observed states (:func:`goal_distance_diagnostics`, :func:`reward_diagnostics`)
    say what a perfect dynamics model would give, not what the planner gets. Here, from the posterior latent
    filtered up to each held-out state ``t`` (as at acting time), the model is rolled ``k = 1 .. horizon``
    steps open loop under the recorded actions ``a_t .. a_{t+k-1}``; each head scores the imagined state
    ``t + k`` against every goal, and its **predicted gain** (imagined score minus the start's) is ranked
    against the **true gain** ``cost_t - cost_{t+k}``, within a goal. Gains, not levels: candidates compared
    by a planner share their start, so only what the actions change matters, and a level ranking over
    states with different starts would be carried by the starts alone. The same gains read on the
    observed state ``t + k`` (its embedding, its filtered posterior) are the ``_observed`` reference: what
    the head gives with a perfect dynamics model, so a drop from it to the imagined figure is the dynamics
    model's, a low ``_observed`` figure the head's.

    Heads: ``distance`` is ``-|e^_{t+k} - e_g|`` against ``-|e_t - e_g|`` (``objective="embedding_distance"``);
    ``reward`` is ``r^(h_{t+k}, z_{t+k}, e_g)`` against the reward head on the start's posterior (the
    reward-head objectives). For a :class:`~deformnet_rl.latent_dynamics.LatentDynamicsEnsemble` the latent is
    the embedding itself. The RSSM's prior is sampled as a planner samples it (one draw per start).

    Args:
        embeddings: ``(B, T + 1, E)`` observed embeddings ``e_0 .. e_T``; actions: ``(B, T, A)``.
        goal_embeddings: ``(G, E_g)``.
        true_costs: ``(B, T + 1, G)`` the task's cost of every state ``0 .. T`` against each goal.
        horizon: the planning horizon (``k`` runs to ``min(horizon, T)``).
        samples: bootstrap resamples for 95% intervals over trajectories (0: none; needs ``B >= 4``), drawn with
            ``seed``; the model is rolled once, only the trajectories are resampled.

    Returns:
        ``{head}_gain_spearman_k{k}`` and ``{head}_gain_spearman_k{k}_observed`` for ``head`` in ``distance``,
        ``reward`` (each the mean over goals of the within-goal Spearman correlation; baseline 0), their means
        over ``k``: ``{head}_gain_spearman`` and ``{head}_gain_spearman_observed``, and ``pairs`` (the
        (start, k, goal) triples behind them); with ``samples``, ``..._low`` and ``..._high`` of every mean and of
        ``distance_minus_reward_gain_spearman`` (the imagined distance's rho minus the reward head's, paired).
    """
    B, T1, _ = embeddings.shape
    T, G = T1 - 1, goal_embeddings.shape[0]
    costs = np.asarray(true_costs, dtype=np.float64)
    if T < 1 or actions.shape[:2] != (B, T):
        raise ValueError(f"imagined_diagnostics: expected embeddings (B, T+1, E) and actions (B, T, A), got "
                         f"{tuple(embeddings.shape)} and {tuple(actions.shape)}")
    if costs.shape != (B, T1, G):
        raise ValueError(f"imagined_diagnostics: true_costs: expected shape {(B, T1, G)} (the start state "
                         f"included), got {costs.shape}")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"imagined_diagnostics: horizon: expected a positive int, got {horizon!r}")
    _need(B * T, "imagined_diagnostics", 3)
    actions = actions.to(embeddings.dtype)
    was = world_model.training
    world_model.eval()
    ensemble = isinstance(world_model, LatentDynamicsEnsemble)
    if ensemble:
        latents = (embeddings,)  # the ensemble's state is the embedding

        def roll(latent, acts):
            return (world_model.open_loop(latent[0], acts)[:, -1],)

        def predict(latent):
            return latent[0]

        def reward(latent, goal):
            return world_model.reward(latent[0], goal.expand(*latent[0].shape[:-1], -1))[..., 0]
    else:
        data = TensorDict({"embedding": embeddings[:, :-1], "action": actions,
                           "next": {"embedding": embeddings[:, 1:]}}, [B, T])
        post = world_model.observe(data)
        latents = tuple(torch.cat([post[key][:, :1], post["next", key]], dim=1) for key in ("state", "belief"))

        def roll(latent, acts):
            state, belief = latent
            for i in range(acts.shape[-2]):
                state, belief = world_model.transition(state, belief, acts[:, i])
            return state, belief

        def predict(latent):
            return world_model.embedding_predictor(latent[1], latent[0])

        def reward(latent, goal):
            return world_model.reward_predictor(latent[1], latent[0], goal.expand(*latent[0].shape[:-1], -1))[..., 0]

    gains = {name: [] for name in ("distance", "distance_observed", "reward", "reward_observed")}
    true = []  # per k: (B, starts, G)
    for k in range(1, min(horizon, T) + 1):
        starts = T - k + 1  # t = 0 .. T - k
        start = tuple(_window(x, 0, starts) for x in latents)
        seen = tuple(_window(x, k, starts) for x in latents)
        acts = torch.stack([actions[:, t:t + k] for t in range(starts)], dim=1).reshape(B * starts, k, -1)
        imagined = roll(start, acts)
        e_start, e_seen, e_imagined = _window(embeddings, 0, starts), _window(embeddings, k, starts), predict(imagined)
        true.append(costs[:, :starts] - costs[:, k:k + starts])
        rows = {name: [] for name in gains}
        for g in range(G):
            goal = goal_embeddings[g]
            d0 = (e_start - goal).norm(dim=-1)
            r0 = reward(start, goal)
            rows["distance"].append(d0 - (e_imagined - goal).norm(dim=-1))
            rows["distance_observed"].append(d0 - (e_seen - goal).norm(dim=-1))
            rows["reward"].append(reward(imagined, goal) - r0)
            rows["reward_observed"].append(reward(seen, goal) - r0)
        for name, values in rows.items():
            gains[name].append(torch.stack(values, -1).reshape(B, starts, G).double().numpy())
    world_model.train(was)
    out = {}
    for name, per_k in gains.items():
        head, _, observed = name.partition("_")
        suffix = "_observed" if observed else ""
        rhos = [np.mean([_spearman(pred[..., g].ravel(), gain[..., g].ravel()) for g in range(G)])
                for pred, gain in zip(per_k, true, strict=True)]
        out.update({f"{head}_gain_spearman_k{k}{suffix}": float(r) for k, r in enumerate(rhos, 1)})
        out[f"{head}_gain_spearman{suffix}"] = float(np.mean(rhos))
    out["pairs"] = int(sum(gain.size for gain in true))
    if samples:
        out.update(_imagined_intervals(gains, true, samples, seed))
    return out


def _row_spearman(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman correlation of each row of ``x`` with the same row of ``y`` (``(R, n)``); 0 for a constant row,
    as :func:`_spearman`."""
    rx, ry = rankdata(x, axis=1), rankdata(y, axis=1)
    rx, ry = rx - rx.mean(1, keepdims=True), ry - ry.mean(1, keepdims=True)
    norm = np.sqrt((rx ** 2).sum(1) * (ry ** 2).sum(1))
    return np.where(norm > 0, (rx * ry).sum(1) / np.where(norm > 0, norm, 1.0), 0.0)


def _imagined_intervals(gains: dict, true: list, samples: int, seed: int) -> dict[str, float]:
    """95% bootstrap intervals of :func:`imagined_diagnostics`'s mean rhos over trajectories (the starts of one
    trajectory are drawn together), and of the paired difference ``distance - reward`` of the imagined figures."""
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 100:
        raise ValueError(f"imagined_diagnostics: samples: expected 0 (no interval) or >= 100 resamples, got {samples!r}")
    B = true[0].shape[0]
    _need(B, "imagined_diagnostics (bootstrap over trajectories)", 4)
    draw = np.random.default_rng(seed).integers(0, B, (samples, B))
    G = true[0].shape[-1]
    resampled = {}
    for name, per_k in gains.items():
        rho = np.zeros(samples)
        for pred, gain in zip(per_k, true, strict=True):
            for g in range(G):
                rho += _row_spearman(pred[draw][..., g].reshape(samples, -1), gain[draw][..., g].reshape(samples, -1))
        resampled[name] = rho / (len(true) * G)
    resampled["difference"] = resampled["distance"] - resampled["reward"]
    out = {}
    for name, values in resampled.items():
        head, _, observed = name.partition("_")
        key = "distance_minus_reward_gain_spearman" if name == "difference" else \
            f"{head}_gain_spearman" + ("_observed" if observed else "")
        low, high = np.percentile(values, [2.5, 97.5])
        out[f"{key}_low"], out[f"{key}_high"] = float(low), float(high)
    return out


def pairwise_soft_iou(particles_a, particles_b, bounds, resolution: int = 64) -> np.ndarray:
    """``(A, B)`` soft IoUs (:func:`deformnet_rl.metrics.soft_iou`) between every pair of two stacks.

    Each set's occupancy grid is built once, as a sparse row normalised by its maximum count; then
    ``I = a_hat . b_hat`` for every pair is one sparse matrix product and ``U = sum a_hat + sum b_hat``,
    so the ``A * B`` pairs cost ``A + B`` histograms instead of ``2 A B`` (the relabeling pool of an
    SIoU task: hundreds of stored states against 64 goals).
    """
    from deformnet_rl.metrics import _as_bounds, _as_resolution, _cell_counts

    box, res = _as_bounds(bounds), _as_resolution(resolution)

    def grids(particles, name):
        stack = np.asarray(torch.as_tensor(particles, dtype=torch.float64))
        if stack.ndim != 3 or stack.shape[-1] != 3:
            raise ValueError(f"pairwise_soft_iou: expected {name} as an (n, P, 3) stack, got {stack.shape}")
        rows, cols, vals = [], [], []
        for i, points in enumerate(stack):
            cells, counts = _cell_counts(points, box, res)
            if counts.size == 0:
                raise ValueError(f"pairwise_soft_iou: no point of {name}[{i}] lies inside bounds "
                                 f"lo={box[0].tolist()}, hi={box[1].tolist()}")
            rows.append(np.full(cells.size, i))
            cols.append(cells)
            vals.append(counts / counts.max())
        return sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                 shape=(len(stack), res**3))

    a, b = grids(particles_a, "particles_a"), grids(particles_b, "particles_b")
    intersection = (a @ b.T).toarray()
    union = np.asarray(a.sum(1)) + np.asarray(b.sum(1)).T
    return intersection / (union - intersection)


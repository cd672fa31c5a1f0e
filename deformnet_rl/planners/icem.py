"""iCEM with a gradient step, as a TorchRL MPC planner (paper section "Closed-Loop Control").

The improved cross-entropy method of Pinneri et al. 2020 ("Sample-efficient Cross-Entropy Method for
Real-time Planning", CoRL) plus DeformNet's addition: the best sampled action sequences are refined by a
few gradient-ascent steps on the predicted return, back-propagated through a differentiable model env.
The planner plans on any :class:`~torchrl.envs.model_based.ModelBasedEnvBase` (or stateless
:class:`~torchrl.envs.EnvBase`) with an empty batch size and a bounded continuous action spec, and is a
drop-in replacement for TorchRL's :class:`~torchrl.modules.planners.CEMPlanner`.
"""
from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from torchrl.data import Bounded
from torchrl.modules.planners.common import (
    MPCPlannerBase,
    _mask_post_done_reward,
    _planning_done_keys,
)

from deformnet_rl.seeding import mixed_seed

__all__ = ["ICEMPlanner", "colored_noise"]


def colored_noise(
    beta: float,
    shape: Sequence[int],
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    edge_power: str = "half",
) -> torch.Tensor:
    """Gaussian noise with power spectral density ``S(f) ~ 1 / f**beta`` along the last dimension.

    The algorithm of Timmer & Koenig 1995 ("On generating power law noise", A&A 300), as in the
    ``colorednoise`` package that the reference iCEM code uses: draw random Fourier coefficients scaled by
    ``f**(-beta/2)`` (frequencies below ``1/T`` clipped to ``1/T``), inverse real FFT, divide by the
    theoretical standard deviation so every entry has unit variance. Written here in torch because
    ``colorednoise`` is numpy-only and draws from numpy's global RNG, and mbrl-lib's torch port draws from
    torch's global RNG; a planner must be reproducible from its own :class:`torch.Generator`, on its device.

    ``beta = 0`` is white noise, ``beta = 1`` pink, ``beta = 2`` brown (a random walk): larger ``beta``
    gives smoother sequences along the last dimension.

    Args:
        beta (float): spectral exponent, ``>= 0``.
        shape (sequence of int): output shape; the last dimension ``T`` is the correlated (time) axis.
        generator (torch.Generator, optional): source of randomness; defaults to torch's global one.
        device, dtype: of the output; defaults ``generator``'s device (or CPU) and ``float32``.
        edge_power (str): the power of the two real-only Fourier coefficients, zero frequency (a shift of
            the whole sequence) and, for even ``T``, Nyquist. ``"half"`` (default): their real part is drawn
            with the power law's scale, so they carry half the power of a complex coefficient at the same
            frequency. ``"full"``: the real part is scaled by ``sqrt(2)``, so they carry the full power
            of the power law, as in the ``colorednoise`` package that the reference iCEM code and
            pytorch_icem use. Either way the output has unit variance. For ``beta = 3`` and ``T = 10``,
            ``"full"`` puts about a third more of the variance into shifts of the whole sequence.

    Returns:
        Tensor of ``shape``, zero mean, unit variance per entry.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> x = colored_noise(2.0, (4000, 16), generator=g)
        >>> x.shape, round(float(x.var()), 1)
        (torch.Size([4000, 16]), 1.0)
        >>> # neighbouring steps of brown noise are strongly correlated, white noise is not
        >>> def lag1(n):
        ...     return float(torch.corrcoef(torch.stack([n[:, 7], n[:, 8]]))[0, 1])
        >>> lag1(x) > 0.6, abs(lag1(colored_noise(0.0, (4000, 16), generator=g))) < 0.1
        (True, True)
    """
    if not (isinstance(beta, (int, float)) and math.isfinite(beta) and beta >= 0):
        raise ValueError(f"beta: expected a finite exponent >= 0, got {beta!r}")
    shape = tuple(int(s) for s in shape)
    if len(shape) == 0 or any(s < 1 for s in shape):
        raise ValueError(f"shape: expected a non-empty shape of positive sizes, got {shape}")
    if edge_power not in ("half", "full"):
        raise ValueError(f"edge_power: expected 'half' or 'full', got {edge_power!r}")
    if device is None:
        device = generator.device if generator is not None else "cpu"
    samples = shape[-1]
    if beta == 0 or samples == 1:
        # A flat spectrum (or a single time step, which has no spectrum) is plain white noise.
        return torch.randn(shape, generator=generator, device=device, dtype=dtype)
    scale_re, scale_im, sigma = _power_law_spectrum(float(beta), samples, str(torch.device(device)), edge_power)
    coef_shape = (*shape[:-1], scale_re.numel())
    sr = torch.randn(coef_shape, generator=generator, device=device, dtype=torch.float64) * scale_re
    si = torch.randn(coef_shape, generator=generator, device=device, dtype=torch.float64) * scale_im
    y = torch.fft.irfft(torch.complex(sr, si), n=samples, dim=-1) / sigma
    return y.to(dtype)


@functools.lru_cache(maxsize=64)
def _power_law_spectrum(
    beta: float, samples: int, device: str, edge_power: str = "half"
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Per-frequency std of the real and imaginary Fourier parts, and the output's theoretical std.

    Cached: a planner draws noise of the same length every iteration, and these small ops cost as much
    as the sampling itself.
    """
    # float64: f**(-beta/2) spans many decades for large beta.
    f = torch.fft.rfftfreq(samples, device=device, dtype=torch.float64)
    scale = f.clamp_min(1.0 / samples) ** (-beta / 2.0)
    # the DC coefficient of a real signal is real, and so is the Nyquist one when T is even
    real_only = [0] + ([scale.numel() - 1] if samples % 2 == 0 else [])
    scale_re, scale_im = scale.clone(), scale.clone()
    if edge_power == "full":
        scale_re[real_only] *= math.sqrt(2.0)
    scale_im[real_only] = 0
    # Var(y_t) = (E|DC|^2 + 2 sum over the complex bins of E|X_k|^2 + E|Nyquist|^2) / T^2. Unlike the reference
    # normalisation (2 sqrt(sum w^2) / T, the DC term left out), every sampled term is counted, so the variance
    # is exactly 1 (the reference gives 1.15 for beta = 2, T = 64).
    if edge_power == "half":
        # the same sum written as before "full" existed: rearranged, it differs in the last bit for some (beta, T),
        # and the default noise stays the same to the bit
        w = scale[1:].clone()
        w[-1] *= (1 + (samples % 2)) / 2.0  # the f = +-0.5 component appears once when T is even
        sigma = float(torch.sqrt(scale[0] ** 2 + 4.0 * (w**2).sum()) / samples)
    else:
        weight = torch.full_like(scale, 4.0)  # a complex bin: E|X_k|^2 = 2 scale^2, counted at +-f
        weight[real_only] = 1.0
        sigma = float(torch.sqrt((weight * scale_re**2).sum()) / samples)
    return scale_re, scale_im, sigma


class _ActionSequenceSetter:
    """Open-loop policy for ``env.rollout``: writes ``actions[..., t, *action_shape]`` at step ``t``."""

    def __init__(self, actions: torch.Tensor, action_key: NestedKey, action_ndim: int):
        self.actions = actions
        self.action_key = action_key
        self.time_dim = actions.ndim - action_ndim - 1
        self.t = 0

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.action_key, self.actions.select(self.time_dim, self.t))
        self.t += 1
        return tensordict


def _check_positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__} {value!r}")
    if value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value}")
    return value


class ICEMPlanner(MPCPlannerBase):
    """The improved cross-entropy method (iCEM) with an optional gradient step, as an MPC planner.

    Reference: Pinneri, Sawant, Blaes, Achterhold, Stueckler, Rolinek, Martius, "Sample-efficient
    Cross-Entropy Method for Real-time Planning", CoRL 2020 (Algorithm 1), and its reference code
    (github.com/martius-lab/iCEM, ``controllers/icem.py``); DeformNet (paper section "Closed-Loop Control")
    adds gradient refinement of the selected sequences through the learned model and an early stop on the
    predicted return.

    One call (``forward``) plans from the state in the input tensordict and writes the first action of the
    chosen sequence under ``action_key``. Per call, for iteration ``i = 0 .. optim_steps - 1``:

    1. sample ``N_i = max(int(num_candidates * population_decay**-i), 2 * top_k)`` (capped at
       ``num_candidates``) action sequences ``clip(mean + std * eps)``, where ``eps`` is coloured noise with
       exponent ``noise_beta`` along the time axis, and clipping is into the action spec's bounds (with
       ``bound_handling="project"`` the samples stay unclipped and are clipped only to be evaluated);
    2. at ``i = 0`` add the ``ceil(keep_elites_fraction * top_k)`` best elites of the previous call, shifted
       one step in time (their new last step drawn from the distribution), if ``shift_elites``; at ``i > 0``
       add the same number of best elites of the previous iteration with their known returns (not
       re-simulated, as in the reference code); at the last iteration, replace one sample by the mean itself
       if ``use_mean_actions``;
    3. roll all new sequences out through ``env`` for ``planning_horizon`` steps, sum rewards (those after
       a ``done`` are ignored, as in ``CEMPlanner``), keep the ``top_k`` best as elites, and update
       ``mean = alpha * mean + (1 - alpha) * elite_mean`` and likewise ``std`` (momentum);
    4. stop early once the best predicted return reaches ``return_threshold`` for every batch element.

    Then, if ``grad_steps > 0``, the ``grad_candidates`` best sequences (or the mean, when
    ``execute="mean"``) take ``grad_steps`` steps of gradient ascent (Adam or plain) on their predicted
    return, computed with :func:`torch.autograd.grad` with respect to the actions only (the model's
    parameters never receive gradients), projected back into the bounds after every step; a refined
    sequence replaces its original only if its predicted return is higher, so the step never makes the plan
    worse. If the rollout's return does not depend differentiably on the actions, the step is skipped with a
    single warning per planner.

    The executed action is the first action of the best sequence found (``execute="best"``, the reference
    default) or of the final mean (``execute="mean"``).

    **Warm start.** Between calls the planner keeps the shifted mean (last step repeated, as in the
    reference code) and the elites, keyed on the input's batch shape; ``std`` restarts from its initial
    value each call. The warm start is discarded when :meth:`reset` is called, when the batch shape changes,
    and per batch element where the input holds ``is_init=True`` (the flag written by TorchRL's
    :class:`~torchrl.envs.transforms.InitTracker`), so batched collectors with asynchronous resets stay
    correct. Call :meth:`reset` at the start of each episode when no ``InitTracker`` is used.

    **Inputs.** Only the entries of the env's observation and state specs (or ``model_keys``) are copied
    into the imagined rollouts: TorchRL's planners expand the whole input tensordict by the population size,
    which is wasteful for images and point clouds. The env must have an empty batch size (it is then not
    batch-locked and accepts any batch); the input may have any leading batch dims ``(*B)``, planned
    independently.

    **Robustness.** Returns are accumulated in float64; ranking is invariant to the reward's scale and
    offset, and the gradient step normalises the return by its magnitude, so rewards of any scale work.
    Candidates with NaN return rank last; if every candidate of a batch element is non-finite a
    ``ValueError`` is raised. The elite std uses the population formula, so ``top_k=1`` gives ``std=0``
    (not NaN). All sampling uses the planner's own :class:`torch.Generator` (``seed``), so plans are
    reproducible and do not disturb torch's global RNG.

    Args:
        env (EnvBase): model env to plan on; empty batch size, bounded continuous action spec.
        planning_horizon (int): ``H``, steps per imagined rollout.
        optim_steps (int): iCEM iterations per call (reference "blitz" setting: 3).
        num_candidates (int): population size ``N`` at the first iteration (reference "blitz": 40).
        top_k (int): number of elites ``K``, ``<= num_candidates`` (reference: 10).
        reward_key (NestedKey): defaults to ``("next", "reward")``, as in ``CEMPlanner``.
        action_key (NestedKey): output key of the action; defaults to ``"action"``, as in ``CEMPlanner``.

    Keyword Args:
        noise_beta (float): coloured-noise exponent along time. Default ``2.0``: mbrl-lib's iCEM examples
            (``pets_icem_cartpole.yaml``, ``diagnostics/control_env.py``) and the reference code's
            humanoid setting; the reference code uses 0.25 to 3.0 per task (``settings/*/i-cem-blitz.json``).
        noise_edge_power (str): ``"half"`` (default) or ``"full"``: the power of the coloured noise's
            zero-frequency and Nyquist coefficients (see :func:`colored_noise`); ``"full"`` is the spectrum of
            the ``colorednoise`` package that the reference code and pytorch_icem draw from, with more of the
            variance in shifts of the whole sequence.
        population_decay (float): ``gamma >= 1`` in ``N_i = N gamma^-i``. Default ``1.25`` (reference
            ``factor_decrease_num``).
        keep_elites_fraction (float): fraction of elites carried over, in ``[0, 1]``. Default ``0.3``
            (reference ``fraction_elites_reused``); rounded up, as mbrl-lib does, so ``top_k=1`` keeps it.
        alpha (float): momentum of the mean/std update, in ``[0, 1)``. Default ``0.1`` (reference).
        init_std (float): initial std as a fraction of the half-range ``(high - low) / 2`` of the bounds.
            Default ``0.5`` (reference ``init_std``; mbrl-lib's ``(high - low)^2 / 16`` variance is the same).
        init_mean (float or tensor, optional): the sampling mean of a cold start (first call, after
            :meth:`reset`, or an element with ``is_init``), broadcast to the action shape, inside the bounds.
            Default ``None``: the middle of the bounds (reference code, mbrl-lib). ``0.0`` is the zero action
            that TorchRL's ``CEMPlanner`` and pytorch_icem start from; the two differ only for bounds that
            are not symmetric about zero.
        warm_init_std (float, optional): the initial std of a warm-started call (the shifted plan of the
            previous call is its mean), same unit as ``init_std``. Default ``None``: ``init_std``, as in the
            reference code, which restarts every call from the same std. A smaller value searches near the
            previous plan, a larger ``init_std`` keeps the cold start's search wide.
        bound_handling (str): how samples meet the action bounds. ``"clip"`` (default, the reference code and
            mbrl-lib): samples are clipped into the bounds and the distribution is fitted to the clipped elites.
            ``"project"``: the distribution lives unconstrained; each sample is clipped only to be evaluated
            and executed, the mean and std are fitted to the unclipped elites (as pytorch_icem, which clips
            in its dynamics), and the mean may pass a bound by at most the initial std. An optimum on a
            bound is then reached by moving the mean past it rather than by shrinking the std against it.
        shift_tail (str): the new last step of a warm start. ``"repeat"`` (default, reference
            ``compute_new_mean``): the shifted mean repeats its old last step, and each shifted elite's new step
            is drawn from the warm distribution. ``"prior"`` (pytorch_icem's shift): the mean's new step is the
            cold-start mean ``init_mean`` and each elite's new step is white noise around it with the warm std:
            a step nothing has been learnt about restarts from the prior.
        elite_std_correction (int): ``0`` (default, the population std of the elites, as the reference code's
            ``np.std``) or ``1`` (Bessel's correction, as pytorch_icem's ``torch.std``; needs ``top_k >= 2``):
            the std shrinks by ``sqrt((K - 1) / K)`` less per iteration.
        shift_elites (bool): reuse the previous call's elites, shifted. Default ``True`` (reference).
        use_mean_actions (bool): evaluate the mean at the last iteration. Default ``True`` (reference).
        execute (str): ``"best"`` (default, reference) or ``"mean"``.
        grad_steps (int): gradient-ascent steps on the selected sequences; ``0`` (default) is plain iCEM.
        grad_lr (float): step size in units of the action half-range (the optimisation variable is the
            action rescaled to ``[-1, 1]``). Default ``0.1`` (with Adam, 10 steps bring the point mass's
            plan from a 5-11 % gap to the optimum to under 1 %).
        grad_optimizer (str): ``"adam"`` (default) or ``"sgd"`` (plain projected gradient ascent).
        grad_candidates (int): how many of the best sequences to refine. Default ``1``.
        return_threshold (float, optional): stop iterating once the best predicted return is ``>=`` this
            for every batch element (paper: plan until the predicted reward exceeds a threshold).
        model_keys (sequence of NestedKey, optional): input entries copied into the rollouts; defaults to
            the env's observation and state spec keys.
        num_particles (int): rollouts per candidate on a stochastic model env, whose mean return ranks the
            candidate (the trajectory sampling of PETS, Chua et al. 2018; mbrl-lib's ``num_particles``).
            A candidate whose predicted outcome spreads scores below one the model is sure of, and one
            lucky draw no longer wins the ranking. Default ``1``; the cost per call grows ``num_particles``
            times. On a deterministic env every particle is the same rollout.
        seed (int, optional): seed of the planner's generator; if ``None`` it is drawn from torch's global
            RNG at construction, so ``torch.manual_seed`` makes runs reproducible.

    Attributes:
        last_num_iterations (int): iterations run by the last call (fewer with an early stop).
        last_num_trajectories (int): imagined trajectories sampled by the last call, per batch element
            (gradient-step rollouts excluded; candidates, each rolled out ``num_particles`` times).
        last_num_gradient_rollouts (int): trajectories rolled out (with a backward pass each but the last)
            by the gradient step of the last call, per batch element.

    Examples:
        >>> import torch
        >>> from deformnet_rl.planners import ICEMPlanner
        >>> from deformnet_rl.planners.control_problems import PointMassEnv
        >>> env = PointMassEnv(action_low=[-1.0, -0.5], action_high=[0.5, 1.0])
        >>> planner = ICEMPlanner(env, 10, 3, 64, 8, seed=0)
        >>> td = env.reset()
        >>> planner(td)["action"].shape
        torch.Size([2])
        >>> plan = planner.plan(env.reset())  # the whole sequence and its predicted return
        >>> plan["action_sequence"].shape, plan["predicted_return"].shape
        (torch.Size([10, 2]), torch.Size([]))
        >>> traj = env.rollout(20, planner)  # closed loop
        >>> bool((traj["action"] >= torch.tensor([-1.0, -0.5])).all())
        True
    """

    def __init__(
        self,
        env,
        planning_horizon: int,
        optim_steps: int,
        num_candidates: int,
        top_k: int,
        reward_key: NestedKey = ("next", "reward"),
        action_key: NestedKey = "action",
        *,
        noise_beta: float = 2.0,
        noise_edge_power: str = "half",
        population_decay: float = 1.25,
        keep_elites_fraction: float = 0.3,
        alpha: float = 0.1,
        init_std: float = 0.5,
        init_mean: float | Sequence[float] | torch.Tensor | None = None,
        warm_init_std: float | None = None,
        bound_handling: str = "clip",
        shift_tail: str = "repeat",
        elite_std_correction: int = 0,
        shift_elites: bool = True,
        use_mean_actions: bool = True,
        execute: str = "best",
        grad_steps: int = 0,
        grad_lr: float = 0.1,
        grad_optimizer: str = "adam",
        grad_candidates: int = 1,
        return_threshold: float | None = None,
        model_keys: Sequence[NestedKey] | None = None,
        num_particles: int = 1,
        seed: int | None = None,
    ):
        self._check_env(env)
        super().__init__(env=env, action_key=action_key)
        self.planning_horizon = _check_positive_int(planning_horizon, "planning_horizon")
        self.optim_steps = _check_positive_int(optim_steps, "optim_steps")
        self.num_candidates = _check_positive_int(num_candidates, "num_candidates")
        self.top_k = _check_positive_int(top_k, "top_k")
        if top_k > num_candidates:
            raise ValueError(f"top_k: expected top_k <= num_candidates ({num_candidates}), got {top_k}")
        self.reward_key = unravel_key(reward_key)
        if not (math.isfinite(noise_beta) and noise_beta >= 0):
            raise ValueError(f"noise_beta: expected a finite exponent >= 0, got {noise_beta!r}")
        if not (math.isfinite(population_decay) and population_decay >= 1):
            raise ValueError(f"population_decay: expected a factor >= 1, got {population_decay!r}")
        if not 0.0 <= keep_elites_fraction <= 1.0:
            raise ValueError(f"keep_elites_fraction: expected a value in [0, 1], got {keep_elites_fraction!r}")
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"alpha: expected a momentum in [0, 1), got {alpha!r}")
        if not (math.isfinite(init_std) and init_std > 0):
            raise ValueError(f"init_std: expected a positive fraction of the half-range, got {init_std!r}")
        if warm_init_std is not None and not (math.isfinite(warm_init_std) and warm_init_std > 0):
            raise ValueError(f"warm_init_std: expected None or a positive fraction of the half-range, got {warm_init_std!r}")
        if noise_edge_power not in ("half", "full"):
            raise ValueError(f"noise_edge_power: expected 'half' or 'full', got {noise_edge_power!r}")
        if shift_tail not in ("repeat", "prior"):
            raise ValueError(f"shift_tail: expected 'repeat' or 'prior', got {shift_tail!r}")
        if elite_std_correction not in (0, 1) or isinstance(elite_std_correction, bool):
            raise ValueError(f"elite_std_correction: expected 0 or 1, got {elite_std_correction!r}")
        if elite_std_correction == 1 and top_k < 2:
            raise ValueError("elite_std_correction=1 needs top_k >= 2 (the std of one elite with Bessel's correction is NaN)")
        if bound_handling not in ("clip", "project"):
            raise ValueError(f"bound_handling: expected 'clip' or 'project', got {bound_handling!r}")
        if execute not in ("best", "mean"):
            raise ValueError(f"execute: expected 'best' or 'mean', got {execute!r}")
        if isinstance(grad_steps, bool) or not isinstance(grad_steps, int) or grad_steps < 0:
            raise ValueError(f"grad_steps: expected an int >= 0, got {grad_steps!r}")
        if not (math.isfinite(grad_lr) and grad_lr > 0):
            raise ValueError(f"grad_lr: expected a positive step size, got {grad_lr!r}")
        if grad_optimizer not in ("adam", "sgd"):
            raise ValueError(f"grad_optimizer: expected 'adam' or 'sgd', got {grad_optimizer!r}")
        self.grad_candidates = _check_positive_int(grad_candidates, "grad_candidates")
        self.num_particles = _check_positive_int(num_particles, "num_particles")
        if grad_candidates > top_k:
            raise ValueError(f"grad_candidates: expected <= top_k ({top_k}), got {grad_candidates}")
        if return_threshold is not None and math.isnan(return_threshold):
            raise ValueError("return_threshold: expected a number or None, got NaN")
        self.noise_beta = float(noise_beta)
        self.noise_edge_power = noise_edge_power
        self.shift_tail = shift_tail
        self.elite_std_correction = int(elite_std_correction)
        self.population_decay = float(population_decay)
        self.keep_elites_fraction = float(keep_elites_fraction)
        self.alpha = float(alpha)
        self.init_std = float(init_std)
        self.warm_init_std = self.init_std if warm_init_std is None else float(warm_init_std)
        self.bound_handling = bound_handling
        self.shift_elites = bool(shift_elites)
        self.use_mean_actions = bool(use_mean_actions)
        self.execute = execute
        self.grad_steps = grad_steps
        self.grad_lr = float(grad_lr)
        self.grad_optimizer = grad_optimizer
        self.return_threshold = None if return_threshold is None else float(return_threshold)
        if model_keys is None:
            keys = list(env.observation_spec.keys(True, True)) + list(env.state_spec.keys(True, True))
            model_keys = list(dict.fromkeys(unravel_key(k) for k in keys))
        self.model_keys = [unravel_key(k) for k in model_keys]
        # ceil, as in mbrl-lib's ICEMOptimizer: a positive fraction keeps at least one elite.
        self.num_kept_elites = math.ceil(self.keep_elites_fraction * self.top_k)

        spec = env.action_spec
        device = env.device if env.device is not None else torch.device("cpu")
        self._dtype = spec.dtype
        self._low = spec.space.low.to(device=device, dtype=self._dtype).expand(spec.shape).clone()
        self._high = spec.space.high.to(device=device, dtype=self._dtype).expand(spec.shape).clone()
        self._action_shape = tuple(spec.shape)
        if init_mean is None:
            self._init_mean = (self._high + self._low) / 2
        else:
            m = torch.as_tensor(init_mean, dtype=self._dtype, device=device)
            try:
                m = m.expand(spec.shape).clone()
            except RuntimeError:
                raise ValueError(f"init_mean: expected a scalar or a tensor broadcastable to the action shape "
                                 f"{tuple(spec.shape)}, got shape {tuple(m.shape)}") from None
            if not bool(torch.isfinite(m).all()) or bool((m < self._low).any() or (m > self._high).any()):
                raise ValueError(f"init_mean: expected finite values inside the action bounds "
                                 f"[{self._low.tolist()}, {self._high.tolist()}], got {m.tolist()}")
            self._init_mean = m
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        self.seed = int(seed)
        self._generator = torch.Generator(device=device).manual_seed(self.seed)
        self._done_keys = _planning_done_keys(env)
        self._warm: dict | None = None
        self._warned_not_differentiable = False
        self.last_num_iterations = 0
        self.last_num_trajectories = 0
        self.last_num_gradient_rollouts = 0

    @staticmethod
    def _check_env(env) -> None:
        spec = getattr(env, "action_spec", None)
        if not isinstance(spec, Bounded) or spec.domain != "continuous":
            raise ValueError(
                "env: ICEMPlanner needs a bounded continuous action spec (torchrl.data.Bounded with a "
                f"floating dtype), got {type(spec).__name__}"
            )
        low, high = spec.space.low, spec.space.high
        if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
            raise ValueError(
                f"env: action spec bounds must be finite with high > low, got low={low.tolist()} "
                f"high={high.tolist()}"
            )
        if env.batch_size != torch.Size([]):
            raise ValueError(
                "env: planners roll out (*batch, num_candidates) imagined trajectories, so the env must have "
                f"an empty batch size, got {tuple(env.batch_size)}"
            )

    def reset(self) -> None:
        """Forget the warm start (shifted mean and elites); call at the start of a new episode."""
        self._warm = None

    def reseed(self, seed: int) -> None:
        """Restart the sampling generator from ``seed`` mixed with the planner's own seed
        (:func:`deformnet_rl.seeding.mixed_seed`), so an episode's candidates depend on its seed alone;
        :func:`deformnet_rl.seeding.reseed_episode` calls it before each evaluation episode. The warm start is
        left as it is (``reset`` and ``is_init`` drop it)."""
        self._generator.manual_seed(mixed_seed(self.seed, seed))

    # -- sampling ---------------------------------------------------------------------------------------

    def _sample(self, mean: torch.Tensor, std: torch.Tensor, num: int) -> torch.Tensor:
        """``num`` clipped sequences around ``mean``/``std`` ``(*B, H, *A)`` -> ``(*B, num, H, *A)``."""
        batch = mean.shape[: mean.ndim - 1 - len(self._action_shape)]
        flat_a = math.prod(self._action_shape)
        # Time is the correlated axis, so it goes last for the noise generator.
        eps = colored_noise(
            self.noise_beta,
            (*batch, num, flat_a, self.planning_horizon),
            generator=self._generator,
            device=mean.device,
            dtype=mean.dtype,
            edge_power=self.noise_edge_power,
        )
        eps = eps.transpose(-1, -2).reshape(*batch, num, self.planning_horizon, *self._action_shape)
        samples = mean.unsqueeze(len(batch)) + std.unsqueeze(len(batch)) * eps
        return samples if self.bound_handling == "project" else self._clip(samples)

    def _clip(self, actions: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(actions, self._high), self._low)

    def _limit_mean(self, mean: torch.Tensor) -> torch.Tensor:
        """``project``: the unclipped mean may pass a bound by at most the initial std, so that a mean
        parked beyond a bound still has samples inside the box once the optimum leaves the bound."""
        if self.bound_handling != "project":
            return mean
        margin = self.init_std * (self._high - self._low) / 2
        return torch.maximum(torch.minimum(mean, self._high + margin), self._low - margin)

    def _population_size(self, i: int) -> int:
        n = int(self.num_candidates * self.population_decay ** (-i))
        return min(self.num_candidates, max(n, 2 * self.top_k))

    # -- evaluation -------------------------------------------------------------------------------------

    def _evaluate(self, root: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Predicted returns ``(*B, n)`` float64 of ``actions (*B, n, H, *A)`` from states ``root (*B)``."""
        batch = root.batch_size
        n = actions.shape[len(batch)]
        P = self.num_particles
        if P > 1:
            # each candidate rolled out P times side by side (PETS's particles); the model env draws its
            # own samples per row, and the return is their mean
            actions = actions.repeat_interleave(P, dim=len(batch))
        td = root.unsqueeze(-1).expand(*batch, n * P).clone()
        policy = _ActionSequenceSetter(actions, self.env.action_key, len(self._action_shape))
        rollout = self.env.rollout(
            max_steps=self.planning_horizon,
            policy=policy,
            auto_reset=False,
            tensordict=td,
            break_when_any_done=False,
        )
        time_dim = len(batch) + 1
        done = [rollout.get(k) for k in self._done_keys]
        if any(bool(d.any()) for d in done):
            # Same masking as CEMPlanner: rewards after the first done along time are ignored.
            reward = _mask_post_done_reward(
                rollout, reward_key=self.reward_key, done_key=self._done_keys, time_dim=time_dim
            )
        else:
            reward = rollout.get(self.reward_key)
        # float64: float32 sums of large-magnitude rewards lose the differences that rank candidates.
        ret = reward.to(torch.float64).sum(time_dim)
        return ret.reshape(*batch, n, P, -1).sum(-1).mean(-1)

    @staticmethod
    def _rank_key(returns: torch.Tensor) -> torch.Tensor:
        return torch.where(torch.isnan(returns), torch.full_like(returns, -math.inf), returns)

    # -- gradient step ----------------------------------------------------------------------------------

    def _refine(
        self, root: TensorDictBase, seqs: torch.Tensor, returns: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected gradient ascent on the predicted return of ``seqs (*B, m, H, *A)``; keeps improvements."""
        center = (self._high + self._low) / 2
        half = (self._high - self._low) / 2
        # Optimise in [-1, 1] units: one step size fits every action range, and projection is a clamp.
        u = ((seqs.detach() - center) / half).clamp(-1, 1).requires_grad_(True)
        optimizer = torch.optim.Adam([u], lr=self.grad_lr, maximize=True) if self.grad_optimizer == "adam" else None
        best_u = u.detach().clone()
        best_ret = returns.clone()
        # The return's magnitude at the start sets the objective's scale, so the step is scale-free.
        scale = returns.abs().clamp_min(torch.finfo(torch.float64).eps)
        scale = torch.where(torch.isfinite(scale), scale, torch.ones_like(scale))
        rollouts = 0
        for step in range(self.grad_steps + 1):
            final = step == self.grad_steps
            with torch.set_grad_enabled(not final):
                ret = self._evaluate(root, center + half * u)
                objective = (ret / scale).sum() if ret.requires_grad else None
            rollouts += 1
            if step > 0:
                better = self._rank_key(ret.detach()) > self._rank_key(best_ret)
                mask = better.reshape(*better.shape, *([1] * (u.ndim - better.ndim)))
                best_u = torch.where(mask, u.detach(), best_u)
                best_ret = torch.where(better, ret.detach(), best_ret)
            if final:
                break
            grad = None
            if objective is not None:
                (grad,) = torch.autograd.grad(objective, u, allow_unused=True)
            if grad is None:
                if not self._warned_not_differentiable:
                    warnings.warn(
                        "ICEMPlanner: the env's predicted return does not depend differentiably on the actions; "
                        "the gradient step is skipped (grad_steps is ignored for this env).",
                        stacklevel=4,
                    )
                    self._warned_not_differentiable = True
                break
            if not bool(torch.isfinite(grad).all()):
                # A non-finite gradient would corrupt the sequence; keep the best found so far.
                break
            with torch.no_grad():
                if optimizer is not None:
                    u.grad = grad
                    optimizer.step()
                else:
                    u.add_(self.grad_lr * grad)
                u.clamp_(-1, 1)
        self.last_num_gradient_rollouts = rollouts
        return center + half * best_u, best_ret

    # -- planning ---------------------------------------------------------------------------------------

    def _initial_distribution(self, tensordict: TensorDictBase, batch: torch.Size):
        H, a_nd = self.planning_horizon, len(self._action_shape)
        center = self._init_mean.expand(*batch, H, *self._action_shape)
        std0 = (self.init_std * (self._high - self._low) / 2).expand(*batch, H, *self._action_shape)
        warm = self._warm
        if warm is None or warm["batch_size"] != batch:
            self._warm = None
            return center.clone(), std0.clone(), None
        valid = torch.ones(batch, dtype=torch.bool, device=center.device)
        is_init = tensordict.get("is_init", None)
        if is_init is not None:
            valid = ~is_init.reshape(batch)
        vmask = valid.reshape(*batch, *([1] * (1 + a_nd)))
        time_dim = len(batch)
        # Shift by one step; the new last step repeats the old one (reference ``compute_new_mean``) or, with
        # shift_tail="prior", restarts from the cold-start mean (pytorch_icem's shift, its prior being zero).
        if self.shift_tail == "repeat":
            tail_mean = warm["mean"].narrow(time_dim, H - 1, 1)
        else:
            tail_mean = center.narrow(time_dim, H - 1, 1)
        shifted = torch.cat([warm["mean"].narrow(time_dim, 1, H - 1), tail_mean], time_dim)
        mean = torch.where(vmask, shifted, center)
        std = torch.where(vmask, (self.warm_init_std * (self._high - self._low) / 2).expand_as(std0), std0)
        elites = None
        if self.shift_elites and self.num_kept_elites > 0:
            prev = warm["elites"].narrow(len(batch), 0, self.num_kept_elites)
            if self.shift_tail == "repeat":
                tail = self._sample(mean, std, self.num_kept_elites).narrow(time_dim + 1, H - 1, 1)
            else:
                # one new step per elite, white noise around the prior mean with the warm std
                step_std = std.narrow(time_dim, H - 1, 1).unsqueeze(time_dim)
                step_mean = center.narrow(time_dim, H - 1, 1).unsqueeze(time_dim)
                noise = torch.randn((*batch, self.num_kept_elites, 1, *self._action_shape),
                                    generator=self._generator, device=center.device, dtype=center.dtype)
                tail = step_mean + step_std * noise
                tail = tail if self.bound_handling == "project" else self._clip(tail)
            shifted_e = torch.cat([prev.narrow(time_dim + 1, 1, H - 1), tail], time_dim + 1)
            # Elements that were just reset get fresh samples instead of stale elites.
            fresh = self._sample(center, std0, self.num_kept_elites)
            elites = torch.where(vmask.unsqueeze(time_dim), shifted_e, fresh)
        return mean, std, elites

    @torch.no_grad()
    def plan(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plan a whole action sequence from the states in ``tensordict``.

        Args:
            tensordict (TensorDictBase): batch ``(*B)``, holding the env's observation/state entries.

        Returns:
            TensorDict of batch ``(*B)`` with ``action_sequence (*B, H, *A)`` (the sequence whose first
            action is executed) and ``predicted_return (*B)`` float64 (its predicted return).
        """
        if not isinstance(tensordict, TensorDictBase):
            raise TypeError(f"tensordict: expected a TensorDictBase, got {type(tensordict).__name__}")
        missing = [k for k in self.model_keys if k not in tensordict.keys(True, True)]
        if missing:
            raise KeyError(f"tensordict: missing the model input entries {missing} (model_keys={self.model_keys})")
        batch = tensordict.batch_size
        root = tensordict.select(*self.model_keys)
        mean, std, shifted_elites = self._initial_distribution(tensordict, batch)
        k_dim = len(batch)
        a_nd = len(self._action_shape)
        K = self.top_k

        def per_candidate(mask: torch.Tensor) -> torch.Tensor:
            return mask.reshape(*mask.shape, *([1] * (1 + a_nd)))

        best_seq = self._clip(mean)
        best_ret = torch.full(batch, -math.inf, dtype=torch.float64, device=mean.device)
        kept: tuple[torch.Tensor, torch.Tensor] | None = None
        trajectories = 0
        iterations = 0
        for i in range(self.optim_steps):
            iterations = i + 1
            samples = self._sample(mean, std, self._population_size(i))
            if self.use_mean_actions and i == self.optim_steps - 1:
                samples.select(k_dim, 0).copy_(mean)
            if i == 0 and shifted_elites is not None:
                samples = torch.cat([samples, shifted_elites], k_dim)
            returns = self._evaluate(root, samples if self.bound_handling == "clip" else self._clip(samples))
            trajectories += samples.shape[k_dim]
            if kept is not None:
                samples = torch.cat([samples, kept[0]], k_dim)
                returns = torch.cat([returns, kept[1]], k_dim)
            rank = self._rank_key(returns)
            if not bool(torch.isfinite(rank.amax(k_dim)).all()):
                raise ValueError(
                    "ICEMPlanner: every candidate's predicted return is non-finite (NaN/inf) for at least one "
                    f"batch element (returns of shape {tuple(returns.shape)}); check the model env's outputs"
                )
            top_ret, idx = rank.topk(K, dim=k_dim)
            gather_idx = per_candidate(idx).expand(*batch, K, *samples.shape[k_dim + 1 :])
            elites = samples.gather(k_dim, gather_idx)
            elite_ret = returns.gather(k_dim, idx)
            # Momentum update of the sampling distribution (reference ``update_distributions``).
            new_mean = elites.mean(k_dim)
            new_std = elites.std(k_dim, correction=self.elite_std_correction)
            mean = self._limit_mean(self.alpha * mean + (1 - self.alpha) * new_mean)
            std = self.alpha * std + (1 - self.alpha) * new_std
            improved = top_ret.select(k_dim, 0) > best_ret
            best_seq = torch.where(per_candidate(improved), self._clip(elites.select(k_dim, 0)), best_seq)
            best_ret = torch.where(improved, top_ret.select(k_dim, 0), best_ret)
            kept = (elites.narrow(k_dim, 0, self.num_kept_elites), elite_ret.narrow(k_dim, 0, self.num_kept_elites))
            if self.return_threshold is not None and bool((best_ret >= self.return_threshold).all()):
                break
        self.last_num_iterations = iterations
        self.last_num_trajectories = trajectories
        self.last_num_gradient_rollouts = 0

        reached = self.return_threshold is not None and bool((best_ret >= self.return_threshold).all())
        if self.execute == "mean":
            chosen = self._clip(mean)
            chosen_ret = self._evaluate(root, chosen.unsqueeze(k_dim)).select(k_dim, 0)
            self.last_num_trajectories += 1
            if self.grad_steps > 0 and not reached:
                refined, refined_ret = self._refine(root, mean.unsqueeze(k_dim), chosen_ret.unsqueeze(k_dim))
                chosen, chosen_ret = refined.select(k_dim, 0), refined_ret.select(k_dim, 0)
                mean = chosen
        else:
            chosen, chosen_ret = best_seq, best_ret
            if self.grad_steps > 0 and not reached:
                m = self.grad_candidates
                # The best-so-far sequence plus the next best elites of the last iteration.
                cand = torch.cat([best_seq.unsqueeze(k_dim), elites.narrow(k_dim, 1, m - 1)], k_dim)
                cand_ret = torch.cat([best_ret.unsqueeze(k_dim), elite_ret.narrow(k_dim, 1, m - 1)], k_dim)
                refined, refined_ret = self._refine(root, cand, cand_ret)
                j = self._rank_key(refined_ret).argmax(k_dim, keepdim=True)
                chosen = refined.gather(k_dim, per_candidate(j).expand(*batch, 1, *refined.shape[k_dim + 1 :]))
                chosen = chosen.select(k_dim, 0)
                chosen_ret = refined_ret.gather(k_dim, j).select(k_dim, 0)
            elites = torch.cat([chosen.unsqueeze(k_dim), elites.narrow(k_dim, 1, K - 1)], k_dim)
        self._warm = {"batch_size": batch, "mean": mean.detach().clone(), "elites": elites.detach().clone()}
        return TensorDict(
            {"action_sequence": chosen.detach(), "predicted_return": chosen_ret.detach()},
            batch_size=batch,
            device=tensordict.device,
        )

    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        """First action ``(*B, *A)`` of the planned sequence (called by ``MPCPlannerBase.forward``)."""
        plan = self.plan(tensordict)
        return plan["action_sequence"].select(len(tensordict.batch_size), 0)

"""Per-episode seeds for the generators that TorchRL's ``set_seed`` does not reach.

``EnvBase.set_seed`` seeds the base env (its goal and lighting draws) and ``torch.manual_seed`` the global
generator (the RSSM's prior samples, a random policy, TorchRL's CEM and MPPI). Two parts of the stack draw from
generators of their own, so that their streams do not move with everything else that uses torch's:

* :class:`~deformnet_rl.transforms.RGBDToPointCloud`, which picks the fused cloud's subset of each frame;
* :class:`~deformnet_rl.planners.ICEMPlanner`, which samples the candidate action sequences.

Without a reseed, what those draw in an episode depends on every episode run on the same env or planner
before it, so a checkpoint re-evaluated in a fresh process (or one episode replayed alone) sees other clouds and
other candidates than the run did. :func:`reseed_episode` seeds all of them from the episode's seed, each mixed
with the generator's own seed (numpy's :class:`~numpy.random.SeedSequence`), so an episode depends on the model,
its seed and the component seeds alone.

Any module that defines ``reseed(seed: int)`` takes part: :func:`reseed_episode` finds them among an env's
transforms (through nested ``TransformedEnv``) and a policy's submodules.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn


def mixed_seed(own: int, episode: int) -> int:
    """One 63-bit seed from a generator's own seed and an episode's.

    :class:`numpy.random.SeedSequence` hashes the pair (each taken modulo 2**64, so negative seeds work), so
    neighbouring episode seeds give unrelated streams and two generators with different own seeds never share one.

    Raises:
        ValueError: a seed that is not an integer.
    """
    for name, value in (("own", own), ("episode", episode)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name} seed: expected an integer, got {value!r}")
    state = np.random.SeedSequence([int(own) % 2**64, int(episode) % 2**64]).generate_state(1, dtype=np.uint64)[0]
    return int(state >> np.uint64(1))


def seeded_modules(env=None, policy=None) -> list:
    """The modules with a ``reseed`` method among ``env``'s transforms and ``policy``'s submodules, each once."""
    found, seen = [], set()

    def visit(module) -> None:
        if isinstance(module, nn.Module):
            candidates = module.modules()
        else:
            candidates = [module]
        for m in candidates:
            if callable(getattr(m, "reseed", None)) and id(m) not in seen:
                seen.add(id(m))
                found.append(m)

    e = env
    while e is not None:
        transform = getattr(e, "transform", None)
        if transform is not None:
            visit(transform)
        e = getattr(e, "base_env", None)
    if policy is not None:
        visit(policy)
    return found


def reseed_episode(env, policy, seed: int) -> None:
    """Seed everything an episode on ``env`` with ``policy`` draws from, from ``seed`` alone.

    ``env.set_seed(seed)``, ``torch.manual_seed(seed)``, then ``reseed(seed)`` on every module
    :func:`seeded_modules` finds (``policy=None``: the env's only). Call it before the episode's reset.

    Examples:
        >>> import torch
        >>> from deformnet_rl.planners import ICEMPlanner
        >>> from deformnet_rl.planners.control_problems import PointMassEnv
        >>> planner = ICEMPlanner(PointMassEnv(), 3, 2, 16, 4, seed=0)
        >>> env = PointMassEnv()
        >>> reseed_episode(env, planner, 7); a = torch.randn(3, generator=planner._generator)
        >>> reseed_episode(env, planner, 7); torch.equal(a, torch.randn(3, generator=planner._generator))
        True
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    env.set_seed(int(seed))
    torch.manual_seed(int(seed))
    for module in seeded_modules(env, policy):
        module.reseed(int(seed))

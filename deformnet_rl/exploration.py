"""Exploration around the train goals' scripts: a collection policy for TorchRL's collectors.

Random primitives rarely do what a goal needs. On Push, 12% of uniform random first pushes lower the cost to a
test goal, and the best of 15 removes 2.6% of it, while the goals are made by a few short pushes from an edge
inwards (``docs/learning.md``, session 54). A world model trained on uniform random data is then least accurate
where the planner needs it. :class:`ScriptNoisePolicy` collects trajectories that replay one *train* goal's
script per episode (the goals taken in turn) with Gaussian noise on every action, then random actions once the
script has run out: data near the primitives that make goals, without touching the test goals. Quarter-turn
augmentation (``collect.rotation_augmentation``) then stores each trajectory turned as well.

TorchRL's collectors take any ``TensorDictModule``-like policy; none of its exploration modules (additive
Gaussian, OU, epsilon-greedy) replays a fixed action sequence per episode, hence this small module.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Composite, Unbounded

__all__ = ["ScriptNoisePolicy"]


class ScriptNoisePolicy(TensorDictModuleBase):
    """Replays a goal script per episode with Gaussian action noise; uniform random actions after it.

    Episodes are told apart by the ``"is_init"`` flag of TorchRL's ``InitTracker`` (the recipe's env has it):
    at each episode start the next script in ``scripts`` (in turn) begins from its first action. Besides
    ``"action"`` it writes ``"script_step"``: the index of the scripted action taken, ``-1`` once the script has run
    out. It declares both in its ``spec``: a spec with a key the env lacks is what lets TorchRL's collectors take
    the policy's outputs from it instead of calling the policy once to find them, a call that would count here as
    an episode.

    Args:
        scripts: goal name -> list of normalised actions (``DeformableTask.goal_scripts()``, train goals only).
        action_spec: the env's bounded ``action_spec``; noisy actions are clipped to its bounds.
        noise: standard deviation of the Gaussian added to each scripted action, in the normalised units.
        seed: seed of the policy's own generator (the noise and the random actions after the script).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> policy = ScriptNoisePolicy({"a": [[0.5, 0.0]]}, Bounded(-1.0, 1.0, shape=(2,)), noise=0.0)
        >>> policy(TensorDict({"is_init": torch.tensor([True])}))["action"]
        tensor([0.5000, 0.0000])
    """

    in_keys = ["is_init"]
    out_keys = ["action", "script_step"]

    def __init__(self, scripts: Mapping[str, Sequence[Sequence[float]]], action_spec, *, noise: float = 0.2,
                 seed: int = 0):
        super().__init__()
        if not isinstance(action_spec, Bounded):
            raise ValueError(f"action_spec: expected a bounded TorchRL spec (Bounded), got {type(action_spec).__name__}")
        low = action_spec.space.low.detach().to(torch.float32).cpu()
        high = action_spec.space.high.detach().to(torch.float32).cpu()
        if low.ndim != 1:
            raise ValueError(f"action_spec: expected one action vector, got shape {tuple(low.shape)}")
        self.spec = Composite(action=action_spec.clone(), script_step=Unbounded(shape=(), dtype=torch.int64))
        if not scripts:
            raise ValueError("scripts: expected at least one goal script, got none")
        if not (math.isfinite(float(noise)) and float(noise) >= 0.0):
            raise ValueError(f"noise: expected a finite standard deviation >= 0, got {noise!r}")
        self.names = list(scripts)
        self.scripts = []
        for name in self.names:
            steps = torch.as_tensor(scripts[name], dtype=torch.float32)
            if steps.ndim != 2 or steps.shape[1] != low.shape[0] or steps.shape[0] == 0:
                raise ValueError(f"scripts[{name!r}]: expected a non-empty list of actions of size {low.shape[0]}, "
                                 f"got shape {tuple(steps.shape)}")
            if not torch.isfinite(steps).all() or (steps < low).any() or (steps > high).any():
                raise ValueError(f"scripts[{name!r}]: actions must be finite and within the action bounds")
            self.scripts.append(steps)
        self.low, self.high, self.noise = low, high, float(noise)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.episodes = 0  # episodes begun: the script of episode e is scripts[e % len(scripts)]
        self._step = 0  # actions taken in the current episode

    @property
    def current_goal(self) -> str | None:
        """The name of the goal whose script the current episode replays (``None`` before the first)."""
        return self.names[(self.episodes - 1) % len(self.names)] if self.episodes else None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims > 1 or (tensordict.batch_dims == 1 and tensordict.batch_size[0] != 1):
            raise ValueError(f"ScriptNoisePolicy: one environment at a time, got batch size "
                             f"{tuple(tensordict.batch_size)} (use one policy per collector worker)")
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            raise KeyError("ScriptNoisePolicy: the tensordict has no 'is_init' entry; append TorchRL's InitTracker() "
                           "to the env so that the policy sees where episodes start")
        if not self.episodes or bool(is_init.reshape(-1)[0]):
            self.episodes += 1
            self._step = 0
        script = self.scripts[(self.episodes - 1) % len(self.scripts)]
        scripted = self._step < len(script)
        if scripted:
            action = script[self._step] + self.noise * torch.randn(self.low.shape, generator=self.generator)
        else:
            action = self.low + (self.high - self.low) * torch.rand(self.low.shape, generator=self.generator)
        step = torch.full(tensordict.batch_size, self._step if scripted else -1, dtype=torch.int64)
        self._step += 1
        action = action.clamp(self.low, self.high)
        tensordict.set("action", action.reshape(*tensordict.batch_size, *self.low.shape))
        tensordict.set("script_step", step)
        return tensordict

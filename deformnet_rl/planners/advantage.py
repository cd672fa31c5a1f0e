"""Reward-to-go scoring of imagined trajectories, the advantage module TorchRL's MPPI planner expects.

``MPPIPlanner`` calls its ``advantage_module`` on the ``(*batch, candidates,
time)`` rollout and weighs candidates by ``exp(temperature * advantage[t=0])``.
On a learned model without a value function, the natural score is the
(discounted) sum of predicted rewards from each step to the horizon.
"""
from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["RewardToGo"]


class RewardToGo(TensorDictModuleBase):
    """Discounted reward-to-go ``A_t = sum_{k >= t} gamma^(k - t) r_k`` along the time dim.

    Args:
        gamma (float, optional): discount in ``(0, 1]``. Defaults to 1.0 (the
            planning objective of eq. (1) scores the whole horizon).
        subtract_max (bool, optional): subtract, at every step, the maximum over
            the candidate dim. MPPI's weights ``exp(temperature * A)`` are
            normalised over candidates, so this leaves them unchanged while
            keeping the exponent <= 0: TorchRL's MPPI exponentiates without
            that shift and overflows to ``inf``/NaN for large returns or
            temperatures. Defaults to ``True``.
        candidate_dim (int, optional): the candidate dim of the reward tensor
            ``(*batch, candidates, time, 1)``. Defaults to -3 (MPPI's layout).
        reward_key (NestedKey, optional): defaults to ``("next", "reward")``.
        advantage_key (NestedKey, optional): defaults to ``"advantage"``.

    Shapes:
        reads ``reward_key`` ``(..., time, 1)``; writes ``advantage_key`` of the same shape.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"next": {"reward": torch.tensor([[[1.0], [2.0], [3.0]]])}}, [1, 3])
        >>> RewardToGo(gamma=0.5, subtract_max=False)(td)["advantage"].squeeze(-1)
        tensor([[2.7500, 3.5000, 3.0000]])
    """

    def __init__(
        self,
        gamma: float = 1.0,
        *,
        subtract_max: bool = True,
        candidate_dim: int = -3,
        reward_key: NestedKey = ("next", "reward"),
        advantage_key: NestedKey = "advantage",
    ):
        super().__init__()
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma: expected a value in (0, 1], got {gamma}")
        if candidate_dim >= -2:
            raise ValueError(f"candidate_dim: expected a negative dim before (time, 1), i.e. <= -3, got {candidate_dim}")
        self.gamma = gamma
        self.subtract_max = subtract_max
        self.candidate_dim = candidate_dim
        self.reward_key = reward_key
        self.advantage_key = advantage_key
        self.in_keys = [reward_key]
        self.out_keys = [advantage_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        reward = tensordict.get(self.reward_key, None)
        if reward is None:
            raise ValueError(f"RewardToGo: the tensordict has no {self.reward_key!r} entry")
        if reward.ndim < 2 or reward.shape[-1] != 1:
            raise ValueError(f"RewardToGo: {self.reward_key!r}: expected shape (..., time, 1), got {tuple(reward.shape)}")
        if self.subtract_max and reward.ndim < -self.candidate_dim:
            raise ValueError(f"RewardToGo: {self.reward_key!r} of shape {tuple(reward.shape)} has no candidate "
                             f"dim {self.candidate_dim}")
        horizon = reward.shape[-2]
        steps = torch.arange(horizon, device=reward.device, dtype=reward.dtype)
        # weights[t, k] = gamma^(k - t) for k >= t: one matmul instead of a python loop over time.
        lag = steps.unsqueeze(0) - steps.unsqueeze(1)
        weights = torch.where(lag >= 0, torch.as_tensor(self.gamma, dtype=reward.dtype).pow(lag.clamp_min(0)),
                              torch.zeros((), dtype=reward.dtype, device=reward.device))
        advantage = weights @ reward
        if self.subtract_max:
            advantage = advantage - advantage.amax(dim=self.candidate_dim, keepdim=True)
        tensordict.set(self.advantage_key, advantage)
        return tensordict

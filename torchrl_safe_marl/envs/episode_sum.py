"""Per-episode sums of any per-step entry, for logging episode metrics."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, expand_as_right
from torchrl.data import Composite, TensorSpec
from torchrl.envs import RewardSum


class EpisodeSum(RewardSum):
    """TorchRL's :class:`~torchrl.envs.RewardSum` for rewards *and* observation entries.

    ``RewardSum`` only accumulates keys of the reward spec; episode metrics such as
    ``("agents", "info", "collisions")`` live in the observation spec. This sums any
    float entry over the episode and resets the sum where the episode restarts.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_safe_marl.envs import ParticleEnv
        >>> env = TransformedEnv(
        ...     ParticleEnv("navigation", num_envs=2),
        ...     EpisodeSum(
        ...         in_keys=[("agents", "info", "collisions")],
        ...         out_keys=[("agents", "episode_collisions")],
        ...         reset_keys=["_reset"],
        ...     ),
        ... )
        >>> env.rollout(3)["next", "agents", "episode_collisions"].shape
        torch.Size([2, 3, 3, 1])
    """

    def _source_spec(self, key: NestedKey) -> TensorSpec:
        parent = self.parent
        if key in parent.reward_keys:
            return parent.full_reward_spec[key]
        return parent.full_observation_spec[key]

    def _generate_episode_reward_spec(self) -> Composite:
        parent = self.parent
        specs = Composite(shape=parent.batch_size, device=parent.device)
        full = Composite(
            {**parent.full_observation_spec, **parent.full_reward_spec},
            shape=parent.batch_size,
            device=parent.device,
        )
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            out_key = (out_key,) if isinstance(out_key, str) else tuple(out_key)
            for depth in range(1, len(out_key)):  # nested groups keep their [B, N] shape
                prefix = out_key[:depth]
                if prefix not in specs.keys(True):
                    specs[prefix] = full[prefix].empty()
            specs[out_key] = self._source_spec(in_key).clone()
        return specs

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        for in_key, reset_key, out_key in zip(self.in_keys, self.reset_keys, self.out_keys):
            value = tensordict.get(out_key, default=None)
            if value is None:
                value = self._source_spec(in_key).zero()
            else:
                reset = tensordict.get(reset_key, default=None)
                if reset is not None:
                    value = torch.where(expand_as_right(~reset, value), value, 0.0)
            tensordict_reset.set(out_key, value)
        return tensordict_reset

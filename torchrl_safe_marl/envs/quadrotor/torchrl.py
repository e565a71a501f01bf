"""The quadrotor swarm through TorchRL's own ``PettingZooWrapper``, with our env's keys.

``PettingZooWrapper`` puts each agent's ``info`` entries under ``(group, "info",
name)``, as floats. :class:`InfoToGroupKeys` moves the ones our envs publish at the
group (:class:`~torchrl_safe_marl.envs.ParticleEnv`'s table) to where the safety layer,
the constraint-model fit and the scripted controllers read them: ``(group,
"constraint")`` ``[N, K]``, ``(group, "constraint_jacobian")`` ``[N, K, 2]``,
``(group, "constraint_partner")`` ``[N, K]`` (int64), ``(group, "position")``,
``"velocity"``, ``"goal"`` ``[N, 3]``, ``(group, "cost")`` ``[N, 1]``; and it adds the
root ``"cost"`` ``[1]``, the contacts of all the drones (TorchRL's
``SafetyGymnasiumWrapper`` convention). The other infos (``distance``, ``reached``)
stay under ``(group, "info")``.

A lost drone leaves the PettingZoo episode, so the wrapper runs with ``use_mask=True``
(``(group, "mask")`` marks the drones still flying; a lost drone's entries are zero)
and ``done_on_any=False`` (the episode ends when every drone is lost or truncated).
A constraint of a lost drone, and one against a lost drone, has no partner
(``constraint_partner`` −1, as an obstacle's): a lost drone takes no share of a pair's
correction.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs import PettingZooWrapper, TransformedEnv
from torchrl.envs.transforms import Transform

from torchrl_safe_marl.envs.quadrotor.swarm import QuadXSwarmEnv

GROUP_KEYS = (
    "constraint",
    "constraint_jacobian",
    "constraint_partner",
    "position",
    "velocity",
    "goal",
    "cost",
)
_INTEGER_KEYS = ("constraint_partner",)
_PER_AGENT_SCALARS = ("cost",)  # [N] in the infos, [N, 1] at the group


class InfoToGroupKeys(Transform):
    """Moves ``(group, "info", name)`` to ``(group, name)`` for ``name`` in :data:`GROUP_KEYS`,
    and writes the root ``"cost"`` (see the module docstring).

    Args:
        group: the agents' group.
    """

    def __init__(self, group: str = "agents") -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.group = group

    def _move(self, tensordict: TensorDictBase) -> TensorDictBase:
        info = tensordict.get((self.group, "info"))
        for name in GROUP_KEYS:
            value = info.pop(name)
            if name in _INTEGER_KEYS:
                value = value.round().long()
            elif name in _PER_AGENT_SCALARS:
                value = value.unsqueeze(-1)
            tensordict.set((self.group, name), value)
        mask = tensordict.get((self.group, "mask"), None)  # [*, N], the drones still flying
        if mask is not None:
            partner = tensordict.get((self.group, "constraint_partner"))  # [*, N, K]
            n_agents = mask.shape[-1]
            flying = mask.unsqueeze(-2).expand(*mask.shape[:-1], n_agents, n_agents)
            partner_flying = torch.gather(flying, -1, partner.clamp_min(0))  # [*, N, K]
            both = mask.unsqueeze(-1) & partner_flying & (partner >= 0)
            tensordict.set((self.group, "constraint_partner"), torch.where(both, partner, -1))
        cost = tensordict.get((self.group, "cost"))  # [*, N, 1]
        tensordict.set("cost", cost.sum(-2))  # [*, 1]
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._move(next_tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._move(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        group_spec = observation_spec[self.group]
        info_spec = group_spec["info"]
        for name in GROUP_KEYS:
            spec: TensorSpec = info_spec[name]
            del info_spec[name]
            shape, dtype = spec.shape, spec.dtype
            if name in _INTEGER_KEYS:
                dtype = torch.int64
            elif name in _PER_AGENT_SCALARS:
                shape = (*shape, 1)
            group_spec[name] = Unbounded(shape=shape, dtype=dtype, device=spec.device)
        observation_spec["cost"] = Unbounded(
            shape=(*observation_spec.shape, 1), device=group_spec.device
        )
        return observation_spec


def quadx_swarm_env(group: str = "agents", **env_kwargs) -> TransformedEnv:
    """:class:`~torchrl_safe_marl.envs.quadrotor.QuadXSwarmEnv` as a TorchRL env.

    ``PettingZooWrapper`` (every drone in ``group``, ``use_mask=True``,
    ``done_on_any=False``) with :class:`InfoToGroupKeys`; put a
    :class:`~torchrl_safe_marl.safety.SafetyTransform` on top to fly behind the layer.

    Args:
        group: the agents' group.
        **env_kwargs: :class:`~torchrl_safe_marl.envs.quadrotor.QuadXSwarmEnv`'s arguments.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = quadx_swarm_env(n_agents=2, max_duration_seconds=0.5)
        >>> check_env_specs(env)
        >>> env.rollout(3)["next", "agents", "constraint_jacobian"].shape
        torch.Size([3, 2, 1, 2])
    """
    swarm = QuadXSwarmEnv(**env_kwargs)
    wrapped = PettingZooWrapper(
        env=swarm,
        group_map={group: list(swarm.possible_agents)},
        use_mask=True,
        done_on_any=False,
        seed=env_kwargs.get("seed"),
    )
    return TransformedEnv(wrapped, InfoToGroupKeys(group))

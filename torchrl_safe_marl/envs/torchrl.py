"""A native batched TorchRL environment over the particle world.

:class:`ParticleEnv` is an :class:`~torchrl.envs.EnvBase` with ``batch_size=[B]``:
one call steps ``B`` worlds. Its keys follow TorchRL's multi-agent conventions (the
agents of a group stacked along dim 1, done flags at the root and per group):

=========================================  ===============  ====================================
key                                        shape            meaning
=========================================  ===============  ====================================
``(group, "observation")``                 ``[B, n, O]``    local observation
``(group, "action")``                      ``[B, n, A]``    action (bounds: :mod:`.action_layout`)
``(group, "reward")``                      ``[B, n, 1]``    reward
``(group, "constraint")``                  ``[B, n, K]``    ``c_k(s)``, safe iff ``≤ 0``
``(group, "constraint_jacobian")``         ``[B, n, K, A]`` ``∂c_k(s')/∂a`` (analytic scenarios)
``(group, "constraint_partner")``          ``[B, n, K]``    agent of the group a constraint couples to, or −1
``(group, "position")``, ``"velocity"``    ``[B, n, D]``    agent state
``(group, "goal")``                        ``[B, n, D]``    the agent's own goal (where it has one)
``(group, "info", name)``                  ``[B, n, 1]``    metrics: collisions, distance, …
``(group, "cost")``                        ``[B, n, 1]``    safety cost: collisions, violations
``"cost"``                                 ``[B, 1]``       cost summed over all the agents
``"entity_position"``                      ``[B, M, D]``    landmarks, obstacles, … (non-agents)
``"done"``, ``"terminated"``, ``"truncated"``  ``[B, 1]``    episode flags (also per group)
=========================================  ===============  ====================================

The cost is the scenario's (:meth:`.Scenario.cost`: the collisions an agent is in,
plus boundary or ground violations where the scenario has them), an observation
(TorchRL's ``SafetyGymnasiumWrapper`` convention for the root ``"cost"``), zero at
reset. The root ``"cost"`` sums every agent of the world, whatever its group.

The constraint keys (``constraint``, ``constraint_partner`` and the jacobians) are
there when the env is built with ``constraints=True`` (the default); with
``constraints=False`` they are absent from the specs and the constraints are never
computed, for runs that do not read them (no safety layer); the cost keys are there
either way.

Groups may differ in their sizes ``O`` and ``A`` (mpe2's speaker and listener): each
group's keys have its own, and its action its own bounds, movement then communication
(:mod:`.action_layout`). The jacobian is zero on the communication entries (the
safety layer acts on the movement only), and ``constraint_partner`` indexes the
agents of the group (a partner in another group is −1). ``group_map="all_in_one"``
needs every agent to have the same sizes.

Episodes that end are reset by TorchRL's usual ``_reset`` mechanism (collectors and
``rollout`` do it), one world at a time, leaving the others untouched.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_safe_marl.envs.scenarios import Constraints, Scenario
from torchrl_safe_marl.envs.simulator import Observation, ParticleSimulator

GROUP_MAPS = ("teams", "all_in_one")
DONE_KEYS = ("done", "terminated", "truncated")


class ParticleEnv(EnvBase):
    """Batched multi-agent particle env for TorchRL.

    Args:
        scenario: scenario name (``"navigation"``, ``"obstacles"``, ``"formation"``,
            ``"uav"``, ``"tag"``, ``"unicycle"``, ``"speaker_listener"``, ``"push"``,
            ``"world_comm"``) or a built scenario.
        num_envs: number of worlds ``B`` (the env's batch size).
        max_steps: episode length, reported as truncation (25 by default).
        seed: seed of the initial states.
        action_format: ``"force"`` or ``"mpe"``, see :class:`ParticleSimulator`.
        group_map: ``"teams"`` — one group per team of the scenario (``"agents"`` for
            cooperative scenarios; ``"adversary"`` and ``"agent"`` in ``"tag"``);
            ``"all_in_one"`` — every agent in the group ``"agents"`` (for scenarios
            whose agents all have the same observation and action sizes).
        device: torch device of the tensordicts.
        constraints: compute the scenario's constraints every step and publish them
            (``constraint``, ``constraint_partner``, ``constraint_jacobian`` …);
            ``False`` leaves them out of the specs and skips their computation, for
            runs that read none of them (no safety layer, no constraint cost).
        **scenario_kwargs: scenario parameters (``n_agents=5``, ``n_obstacles=…``).

    Raises:
        ValueError: for ``group_map="all_in_one"`` on a scenario whose groups differ
            in observation or action size, naming the sizes.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = ParticleEnv("navigation", num_envs=8, n_agents=3, seed=0)
        >>> check_env_specs(env)
        >>> env.rollout(25)["next", "agents", "reward"].shape
        torch.Size([8, 25, 3, 1])
    """

    batch_locked = True

    def __init__(
        self,
        scenario: str | Scenario = "navigation",
        num_envs: int = 1,
        max_steps: int = 25,
        seed: int | None = None,
        action_format: str = "force",
        group_map: str = "teams",
        device: torch.device | str = "cpu",
        constraints: bool = True,
        **scenario_kwargs,
    ) -> None:
        self.simulator = ParticleSimulator(
            scenario, num_envs, max_steps, seed, action_format, **scenario_kwargs
        )
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        if group_map not in GROUP_MAPS:
            raise ValueError(f"unknown group_map {group_map!r}; known: {GROUP_MAPS}")
        n_agents = self.simulator.n_agents
        teams = self.scenario.groups()
        self.group_map = teams if group_map == "teams" else {"agents": slice(0, n_agents)}
        self.with_constraints = bool(constraints)
        # each group's tensordict batch size [B, n_group]
        self._group_shapes = {
            group: torch.Size([self.num_envs, len(range(n_agents)[agents])])
            for group, agents in self.group_map.items()
        }
        # the scenario's groups that make up each of the env's
        self._teams = {
            group: list(teams) if group_map != "teams" else [group] for group in self.group_map
        }
        sample = self.simulator.observe(constraints=self.with_constraints)
        self._action_sizes = self._check_group_sizes(sample)
        # groups whose keys are not plain slices of the agents' arrays: a scenario's own
        # observation per group, an action shorter than the joint one, a partner index
        # to relabel
        whole = range(n_agents)
        self._own_arrays = {
            group
            for group, agents in self.group_map.items()
            if isinstance(sample.observation, dict)
            or self._action_sizes[group] < self.simulator.action_dim
            or range(n_agents)[agents] != whole
        }
        self._make_specs(sample)
        self.simulator.reset()

    @property
    def scenario(self) -> Scenario:
        return self.simulator.scenario

    @property
    def num_envs(self) -> int:
        return self.simulator.num_envs

    @property
    def n_agents(self) -> int:
        return self.simulator.n_agents

    def teams_of(self, group: str) -> dict[str, slice]:
        """The scenario's teams among the agents of ``group``, as slices of its agent axis.

        One team with ``group_map="teams"``; with ``"all_in_one"`` the group holds every
        team of the scenario (chasing: the pursuers, then the evaders).
        """
        if group not in self.group_map:
            raise KeyError(f"no group {group!r}; the env's groups are {list(self.group_map)}")
        span = range(self.n_agents)[self.group_map[group]]
        teams = {}
        for team, agents in self.scenario.groups().items():
            members = range(self.n_agents)[agents]
            first, stop = max(members.start, span.start), min(members.stop, span.stop)
            if first < stop:
                teams[team] = slice(first - span.start, stop - span.start)
        return teams

    # ---- specs -----------------------------------------------------------------------
    def _check_group_sizes(self, sample: Observation) -> dict[str, int]:
        """Each group's action size ``A_g``, checked to be one size per group."""
        layout = self.simulator.action_layout
        observation = sample.observation
        sizes = {
            team: (
                observation.shape[-1]
                if isinstance(observation, np.ndarray)
                else observation[team].shape[-1],
                layout.sizes[team],
            )
            for team in self.scenario.groups()
        }
        for teams in self._teams.values():
            if len({sizes[team] for team in teams}) > 1:
                observed = {team: sizes[team][0] for team in teams}
                acting = {team: sizes[team][1] for team in teams}
                raise ValueError(
                    f"group_map='all_in_one' needs every agent to have the same observation "
                    f"and action sizes; scenario {self.scenario.name!r} has observation sizes "
                    f"{observed} and action sizes {acting}: use group_map='teams'"
                )
        return {group: sizes[teams[0]][1] for group, teams in self._teams.items()}

    def _action_spec(self, group: str, shape: torch.Size) -> Bounded:
        """The group's action spec: its ``A_g`` entries, their bounds (movement, then
        communication)."""
        layout = self.simulator.action_layout
        size = self._action_sizes[group]
        full_shape = (*shape, size)
        if layout.uniform:
            low, high = layout.movement_bounds
            return Bounded(low, high, shape=full_shape, device=self.device)
        agents = self.group_map[group]
        low, high = (
            torch.as_tensor(bound[agents, :size], dtype=torch.float32).expand(full_shape).clone()
            for bound in (layout.low, layout.high)
        )
        return Bounded(low, high, shape=full_shape, device=self.device)

    def _make_specs(self, sample: Observation) -> None:
        num_envs, device = self.num_envs, self.device
        agent_arrays = self._agent_arrays(sample)
        observation, action, reward, done = {}, {}, {}, {}
        for group, shape in self._group_shapes.items():

            def unbounded(*tail: int, dtype: torch.dtype = torch.float32, shape=shape):
                return Unbounded(shape=(*shape, *tail), dtype=dtype, device=device)

            arrays = self._group_arrays(group, agent_arrays, sample)
            group_obs = {
                key: unbounded(*value.shape[2:], dtype=_TORCH_DTYPES[dtype])
                for key, (value, dtype) in arrays.items()
            }
            group_obs["info"] = Composite(
                {name: unbounded(1) for name in sample.info}, shape=shape, device=device
            )
            observation[group] = Composite(group_obs, shape=shape, device=device)
            action[group] = Composite(
                {"action": self._action_spec(group, shape)}, shape=shape, device=device
            )
            reward[group] = Composite({"reward": unbounded(1)}, shape=shape, device=device)
            done[group] = Composite(
                {key: done_spec((*shape, 1), device) for key in DONE_KEYS},
                shape=shape,
                device=device,
            )
        for key in DONE_KEYS:
            done[key] = done_spec((num_envs, 1), device)
        observation["cost"] = Unbounded(shape=(num_envs, 1), dtype=torch.float32, device=device)
        n_others = self.simulator.world.n_entities - self.n_agents
        observation["entity_position"] = Unbounded(
            shape=(num_envs, n_others, self.scenario.dim_p), dtype=torch.float32, device=device
        )
        self.observation_spec = Composite(observation, shape=self.batch_size, device=device)
        self.action_spec = Composite(action, shape=self.batch_size, device=device)
        self.reward_spec = Composite(reward, shape=self.batch_size, device=device)
        self.done_spec = Composite(done, shape=self.batch_size, device=device)

    # ---- TorchRL hooks ------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self.simulator.seed(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        env_ids = None
        if tensordict is not None:
            mask = reset_mask(tensordict, self.num_envs, self.group_map)
            if mask is not None:
                env_ids = np.flatnonzero(mask)
        self.simulator.reset(env_ids)
        not_done = np.zeros(self.num_envs, dtype=bool)
        return self._build(self._observe(), None, not_done, not_done)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        parts = [tensordict.get((group, "action")) for group in self.group_map]
        action_dim = self.simulator.action_dim
        if any(part.shape[-1] < action_dim for part in parts):  # each group's first A_g
            parts = [nn.functional.pad(part, (0, action_dim - part.shape[-1])) for part in parts]
        action = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
        reward, terminated, truncated = self.simulator.step(action.numpy(force=True))
        return self._build(self._observe(), reward, terminated, truncated)

    def _step_proc_data(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # EnvBase's private post-step hook: TorchRL has no public way to skip its checks.
        # EnvBase reshapes each reward to its spec and fills in missing done keys here;
        # _build gives every reward and done key its spec's shape, so that is only
        # needed for the type checks.
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict)
        return next_tensordict

    # ---- helpers -------------------------------------------------------------------------
    def _observe(self) -> Observation:
        # positions and velocities as views: _build converts them straight away
        return self.simulator.observe(constraints=self.with_constraints, copy=False)

    def _build(
        self,
        obs: Observation,
        reward: np.ndarray | None,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> TensorDict:
        # Every value is built with its spec's shape, dtype and device, so that the
        # tensordicts skip their per-value checks: TensorDict._new_unsafe, tensordict's
        # unchecked constructor, as TorchRL's GymLikeEnv builds its steps (no public
        # equivalent). Each is a new tensor (collectors keep the tensordicts of earlier
        # steps), made by one numpy conversion.
        device = self.device
        convert = _to_cpu_tensor if device.type == "cpu" else functools.partial(_to_tensor, device)
        root_flags = {
            key: convert(flag[:, None], np.bool_)  # [B, 1]
            for key, flag in zip(DONE_KEYS, (terminated | truncated, terminated, truncated))
        }
        source: dict[str, torch.Tensor | TensorDict] = dict(root_flags)
        source["entity_position"] = convert(self.simulator.world.pos[:, self.n_agents :])
        source["cost"] = convert(obs.cost.sum(axis=1, keepdims=True))  # [B, 1]
        arrays = self._agent_arrays(obs)
        for group, agents in self.group_map.items():
            shape = self._group_shapes[group]
            if group in self._own_arrays:
                group_td = {
                    key: convert(value, dtype)
                    for key, (value, dtype) in self._group_arrays(group, arrays, obs).items()
                }
            else:
                group_td = {
                    key: convert(value[:, agents], dtype) for key, (value, dtype) in arrays.items()
                }
            info = {name: convert(value[:, agents, None]) for name, value in obs.info.items()}
            group_td["info"] = TensorDict._new_unsafe(info, batch_size=shape, device=device)
            if reward is not None:
                group_td["reward"] = convert(reward[:, agents, None])
            # every agent's flag is its world's: [B, 1] read as [B, n, 1], stride 0 along n
            for key, flag in root_flags.items():
                group_td[key] = flag.as_strided((*shape, 1), (1, 0, 1))
            source[group] = TensorDict._new_unsafe(group_td, batch_size=shape, device=device)
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=device)

    @staticmethod
    def _agent_arrays(obs: Observation) -> dict[str, tuple[np.ndarray, type]]:
        """The group keys' values for every agent, ``[B, N, …]``, with their dtypes (the
        observation where it is one array)."""
        arrays = {
            "position": (obs.position, np.float32),
            "velocity": (obs.velocity, np.float32),
            "cost": (obs.cost[..., None], np.float32),
        }
        if obs.goal is not None:
            arrays["goal"] = (obs.goal, np.float32)
        if isinstance(obs.observation, np.ndarray):
            arrays["observation"] = (obs.observation, np.float32)
        if obs.constraints is not None:
            arrays.update(_constraint_entries(obs.constraints))
        return arrays

    def _group_arrays(
        self, group: str, arrays: dict[str, tuple[np.ndarray, type]], obs: Observation
    ) -> dict[str, tuple[np.ndarray, type]]:
        """The values of one group's keys, ``[B, n, …]``: the agents' slices of ``arrays``,
        the group's own observation, the jacobian on its ``A_g`` entries and the partner
        among its agents."""
        agents = self.group_map[group]
        entries = {key: (value[:, agents], dtype) for key, (value, dtype) in arrays.items()}
        if group not in self._own_arrays:
            return entries
        if isinstance(obs.observation, dict):
            parts = [obs.observation[team] for team in self._teams[group]]
            observation = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
            entries["observation"] = (observation, np.float32)
        if "constraint_jacobian" in entries:
            jacobian, dtype = entries["constraint_jacobian"]
            entries["constraint_jacobian"] = (jacobian[..., : self._action_sizes[group]], dtype)
        if "constraint_partner" in entries:
            span = range(self.n_agents)[agents]
            partner, dtype = entries["constraint_partner"]
            inside = (partner >= span.start) & (partner < span.stop)
            entries["constraint_partner"] = (np.where(inside, partner - span.start, -1), dtype)
        return entries


def _to_cpu_tensor(array: np.ndarray, dtype: type = np.float32) -> torch.Tensor:
    """``array``'s values as a C-contiguous ``dtype`` tensor: one numpy pass converts
    and lays out, ``from_numpy`` shares the result (``array`` itself where it already
    is so: the step's own new arrays, such as its done flags)."""
    return torch.from_numpy(np.asarray(array, dtype=dtype, order="C"))


def _to_tensor(device: torch.device, array: np.ndarray, dtype: type = np.float32) -> torch.Tensor:
    return _to_cpu_tensor(array, dtype).to(device)


_TORCH_DTYPES = {np.float32: torch.float32, np.int64: torch.int64}


def _constraint_entries(constraints: Constraints) -> dict[str, tuple[np.ndarray, type]]:
    """The constraint keys of a group and their values ``[B, N, …]`` with their dtypes."""
    entries = {
        "constraint": (constraints.value, np.float32),
        "constraint_partner": (constraints.partner, np.int64),
    }
    if constraints.jacobian is not None:
        entries["constraint_jacobian"] = (constraints.jacobian, np.float32)
    if constraints.force_jacobian is not None:
        entries["constraint_force_jacobian"] = (constraints.force_jacobian, np.float32)
    return entries


def done_spec(shape: tuple[int, ...], device: torch.device | str) -> Categorical:
    """The spec of a done flag of ``shape`` (the last dim 1)."""
    return Categorical(n=2, shape=shape, dtype=torch.bool, device=device)


def reset_mask(
    tensordict: TensorDictBase, num_envs: int, groups: Iterable[str]
) -> np.ndarray | None:
    """Which of ``num_envs`` worlds to reset, ``[B]``: the root ``_reset`` or any of the
    ``groups``' ``_reset`` (``None`` when the tensordict has none: every world)."""
    mask = None
    for key in ("_reset", *((group, "_reset") for group in groups)):
        flags = tensordict.get(key, None)
        if flags is not None:
            flags = flags.reshape(num_envs, -1).any(-1)
            mask = flags if mask is None else mask | flags
    return None if mask is None else mask.numpy(force=True)

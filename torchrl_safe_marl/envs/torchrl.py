"""A native batched TorchRL environment over the particle world.

:class:`ParticleEnv` is an :class:`~torchrl.envs.EnvBase` with ``batch_size=[B]``:
one call steps ``B`` worlds. Its keys follow TorchRL's multi-agent conventions (the
agents of a group stacked along dim 1, done flags at the root and per group):

=========================================  ===============  ====================================
key                                        shape            meaning
=========================================  ===============  ====================================
``(group, "observation")``                 ``[B, n, O]``    local observation
``(group, "action")``                      ``[B, n, A]``    action in ``[-1, 1]``
``(group, "reward")``                      ``[B, n, 1]``    reward
``(group, "constraint")``                  ``[B, n, K]``    ``c_k(s)``, safe iff ``≤ 0``
``(group, "constraint_jacobian")``         ``[B, n, K, A]`` ``∂c_k(s')/∂a`` (analytic scenarios)
``(group, "constraint_partner")``          ``[B, n, K]``    agent a constraint couples to, or −1
``(group, "position")``, ``"velocity"``    ``[B, n, D]``    agent state
``(group, "info", name)``                  ``[B, n, 1]``    metrics: collisions, distance, …
``"entity_position"``                      ``[B, M, D]``    landmarks, obstacles, … (non-agents)
``"done"``, ``"terminated"``, ``"truncated"``  ``[B, 1]``    episode flags (also per group)
=========================================  ===============  ====================================

Episodes that end are reset by TorchRL's usual ``_reset`` mechanism (collectors and
``rollout`` do it), one world at a time, leaving the others untouched.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_safe_marl.envs.scenarios import Scenario
from torchrl_safe_marl.envs.simulator import Observation, ParticleSimulator

GROUP_MAPS = ("teams", "all_in_one")


class ParticleEnv(EnvBase):
    """Batched multi-agent particle env for TorchRL.

    Args:
        scenario: scenario name (``"navigation"``, ``"obstacles"``, ``"formation"``,
            ``"uav"``, ``"tag"``, ``"unicycle"``) or a built scenario.
        num_envs: number of worlds ``B`` (the env's batch size).
        max_steps: episode length, reported as truncation (25 by default).
        seed: seed of the initial states.
        action_format: ``"force"`` or ``"mpe"``, see :class:`ParticleSimulator`.
        group_map: ``"teams"`` — one group per team of the scenario (``"agents"`` for
            cooperative scenarios; pursuers and evaders in ``"tag"``);
            ``"all_in_one"`` — every agent in the group ``"agents"``.
        device: torch device of the tensordicts.
        **scenario_kwargs: scenario parameters (``n_agents=5``, ``n_obstacles=…``).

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
        **scenario_kwargs,
    ) -> None:
        self.simulator = ParticleSimulator(
            scenario, num_envs, max_steps, seed, action_format, **scenario_kwargs
        )
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        if group_map not in GROUP_MAPS:
            raise ValueError(f"unknown group_map {group_map!r}; known: {GROUP_MAPS}")
        n_agents = self.simulator.n_agents
        self.group_map = (
            self.scenario.groups() if group_map == "teams" else {"agents": slice(0, n_agents)}
        )
        self._make_specs()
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
    def _make_specs(self) -> None:
        sample = self.simulator.observe()
        num_envs, device = self.num_envs, self.device
        low, high = self.simulator.action_bounds
        action_dim = self.simulator.action_dim
        observation, action, reward, done = {}, {}, {}, {}
        for group, agents in self.group_map.items():
            n_group = len(range(self.n_agents)[agents])
            shape = (num_envs, n_group)
            n_constraints = sample.constraints.value.shape[-1]

            def unbounded(*tail: int, dtype: torch.dtype = torch.float32, shape=shape):
                return Unbounded(shape=(*shape, *tail), dtype=dtype, device=device)

            group_obs = {
                "observation": unbounded(sample.observation.shape[-1]),
                "constraint": unbounded(n_constraints),
                "constraint_partner": unbounded(n_constraints, dtype=torch.int64),
                "position": unbounded(self.scenario.dim_p),
                "velocity": unbounded(self.scenario.dim_p),
                "info": Composite(
                    {name: unbounded(1) for name in sample.info},
                    shape=shape,
                    device=device,
                ),
            }
            if sample.constraints.jacobian is not None:
                group_obs["constraint_jacobian"] = unbounded(n_constraints, action_dim)
            if sample.constraints.force_jacobian is not None:
                group_obs["constraint_force_jacobian"] = unbounded(
                    n_constraints, self.scenario.dim_p
                )
            observation[group] = Composite(group_obs, shape=shape, device=device)
            action[group] = Composite(
                {"action": Bounded(low, high, shape=(*shape, action_dim), device=device)},
                shape=shape,
                device=device,
            )
            reward[group] = Composite({"reward": unbounded(1)}, shape=shape, device=device)
            done[group] = Composite(
                {
                    key: _done_spec((*shape, 1), device)
                    for key in ("done", "terminated", "truncated")
                },
                shape=shape,
                device=device,
            )
        for key in ("done", "terminated", "truncated"):
            done[key] = _done_spec((num_envs, 1), device)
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
            mask = self._reset_mask(tensordict)
            if mask is not None:
                env_ids = np.flatnonzero(mask)
        self.simulator.reset(env_ids)
        not_done = np.zeros(self.num_envs, dtype=bool)
        return self._build(self.simulator.observe(), None, not_done, not_done)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        parts = [tensordict.get((group, "action")) for group in self.group_map]
        action = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
        reward, terminated, truncated = self.simulator.step(action.detach().cpu().numpy())
        return self._build(self.simulator.observe(), reward, terminated, truncated)

    def _step_proc_data(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # EnvBase reshapes each reward to its spec and fills in missing done keys here;
        # _build gives every reward and done key its spec's shape, so that is only
        # needed for the type checks.
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict)
        return next_tensordict

    # ---- helpers -------------------------------------------------------------------------
    def _reset_mask(self, tensordict: TensorDictBase) -> np.ndarray | None:
        """Which worlds to reset: root ``_reset`` or any agent's group ``_reset``, ``[B]``."""
        masks = []
        if "_reset" in tensordict:
            masks.append(tensordict.get("_reset").reshape(self.num_envs, -1).any(-1))
        for group in self.group_map:
            key = (group, "_reset")
            if key in tensordict:
                masks.append(tensordict.get(key).reshape(self.num_envs, -1).any(-1))
        if not masks:
            return None
        return torch.stack(masks).any(0).cpu().numpy()

    def _build(
        self,
        obs: Observation,
        reward: np.ndarray | None,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> TensorDict:
        device, num_envs = self.device, self.num_envs
        on_cpu = torch.device(device).type == "cpu"

        def tensor(array: np.ndarray, dtype: type = np.float32) -> torch.Tensor:
            # one numpy pass converts and lays out; from_numpy then shares that buffer
            converted = torch.from_numpy(np.asarray(array, dtype=dtype, order="C"))
            return converted if on_cpu else converted.to(device)

        root_flags = {
            "done": tensor((terminated | truncated)[:, None], np.bool_),
            "terminated": tensor(terminated[:, None], np.bool_),
            "truncated": tensor(truncated[:, None], np.bool_),
        }
        source: dict[str, torch.Tensor | TensorDict] = dict(root_flags)
        source["entity_position"] = tensor(self.simulator.world.pos[:, self.n_agents :])
        for group, agents in self.group_map.items():
            shape = torch.Size([num_envs, len(range(self.n_agents)[agents])])
            info = {name: tensor(value[:, agents, None]) for name, value in obs.info.items()}
            group_td = {
                "observation": tensor(obs.observation[:, agents]),
                "constraint": tensor(obs.constraints.value[:, agents]),
                "constraint_partner": tensor(obs.constraints.partner[:, agents], np.int64),
                "position": tensor(obs.position[:, agents]),
                "velocity": tensor(obs.velocity[:, agents]),
                # every value is built here with its spec's shape, dtype and device, so
                # the tensordicts skip their per-value checks (as TorchRL's GymLikeEnv)
                "info": TensorDict._new_unsafe(info, batch_size=shape, device=device),
            }
            if obs.constraints.jacobian is not None:
                group_td["constraint_jacobian"] = tensor(obs.constraints.jacobian[:, agents])
            if obs.constraints.force_jacobian is not None:
                group_td["constraint_force_jacobian"] = tensor(
                    obs.constraints.force_jacobian[:, agents]
                )
            if reward is not None:
                group_td["reward"] = tensor(reward[:, agents, None])
            for key, flag in root_flags.items():
                group_td[key] = flag.unsqueeze(1).expand(*shape, 1)
            source[group] = TensorDict._new_unsafe(group_td, batch_size=shape, device=device)
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=device)


def _done_spec(shape: tuple[int, ...], device: torch.device | str) -> Categorical:
    return Categorical(n=2, shape=shape, dtype=torch.bool, device=device)

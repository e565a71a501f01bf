"""PettingZoo ``ParallelEnv`` over one particle world.

Agents are named after their group and their index in it (``agent_0``, ``agent_1``,
…; ``adversary_0``, ``agent_0`` in ``tag`` and ``push``; ``leadadversary_0``,
``adversary_0``, ``agent_0`` in ``world_comm``; ``speaker_0``, ``listener_0`` in
``speaker_listener``), as mpe2 names them,
so that TorchRL's ``PettingZooWrapper`` groups them as it groups mpe2's agents. Each
agent's observation and action spaces are its group's (:mod:`.action_layout`).

Each agent's ``info`` holds its safety cost of the step (``"cost"``, a float:
:meth:`.Scenario.cost`, 0 at reset), its constraint values (``"constraint"``), their
analytic jacobian where the scenario has one (``"constraint_jacobian"``, on the
agent's own action entries), and the scenario's per-step metrics; with
``constraints=False`` the constraints are neither computed nor in the infos.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from torchrl_safe_marl.envs.rendering import render_world
from torchrl_safe_marl.envs.scenarios import Scenario
from torchrl_safe_marl.envs.simulator import Observation, ParticleSimulator


def agent_names(groups: dict[str, slice], n_agents: int) -> list[str]:
    """PettingZoo names of the agents, in agent order (``agents`` → ``agent_0``, …)."""
    names = [""] * n_agents
    for group, agents in groups.items():
        prefix = group[:-1] if group.endswith("s") else group
        for rank, index in enumerate(range(n_agents)[agents]):
            names[index] = f"{prefix}_{rank}"
    return names


class ParticleParallelEnv(ParallelEnv):
    """One particle world as a PettingZoo parallel env.

    Args:
        scenario: scenario name or built scenario.
        max_steps: episode length (truncation), 25 by default.
        render_mode: ``None`` or ``"rgb_array"``.
        action_format: ``"force"`` or ``"mpe"``, see :class:`ParticleSimulator`.
        constraints: compute the constraints every step and put them in the infos.
        **scenario_kwargs: scenario parameters.

    Examples:
        >>> from pettingzoo.test import parallel_api_test
        >>> env = ParticleParallelEnv("navigation", n_agents=3)
        >>> parallel_api_test(env, num_cycles=50)
        Passed Parallel API test
    """

    metadata = {"render_modes": ["rgb_array"], "name": "particle_v0", "is_parallelizable": True}

    def __init__(
        self,
        scenario: str | Scenario = "navigation",
        max_steps: int = 25,
        render_mode: str | None = None,
        action_format: str = "force",
        constraints: bool = True,
        **scenario_kwargs,
    ) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"unknown render_mode {render_mode!r}; known: {self.metadata['render_modes']}"
            )
        self.simulator = ParticleSimulator(
            scenario, 1, max_steps, None, action_format, **scenario_kwargs
        )
        self.render_mode = render_mode
        self.with_constraints = bool(constraints)
        self.metadata = {**self.metadata, "name": f"particle_{self.simulator.scenario.name}"}
        self.possible_agents = agent_names(
            self.simulator.scenario.groups(), self.simulator.n_agents
        )
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        # each agent's group and its rank there
        self._group_of = {}
        for group, agents in self.simulator.scenario.groups().items():
            for rank, index in enumerate(range(self.simulator.n_agents)[agents]):
                self._group_of[self.possible_agents[index]] = (group, rank)
        self.agents: list[str] = []
        self.simulator.reset()
        self._last = self.simulator.observe(constraints=self.with_constraints)

    @property
    def scenario(self) -> Scenario:
        return self.simulator.scenario

    @functools.cache  # noqa: B019 - PettingZoo requires the same object
    def observation_space(self, agent: str) -> spaces.Box:
        size = self._observation_of(self._last, agent).shape[-1]
        return spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)

    @functools.cache  # noqa: B019 - PettingZoo requires the same object
    def action_space(self, agent: str) -> spaces.Box:
        layout = self.simulator.action_layout.layouts[self._group_of[agent][0]]
        return spaces.Box(
            layout.low.astype(np.float32), layout.high.astype(np.float32), dtype=np.float32
        )

    @property
    def state_space(self) -> spaces.Box:
        size = self.state().size
        return spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)

    def state(self) -> np.ndarray:
        """All agents' observations concatenated, in agent order (mpe2's ``state``)."""
        parts = [self._observation_of(self._last, name) for name in self.possible_agents]
        return np.concatenate(parts).astype(np.float32)

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self.simulator.seed(seed)
        self.simulator.reset()
        self.agents = self.possible_agents[:]
        self._last = self.simulator.observe(constraints=self.with_constraints)
        return self._observations(self._last), self._infos(self._last)

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        missing = [name for name in self.agents if name not in actions]
        if missing:
            raise ValueError(f"no action given for agent(s) {missing}")
        unknown = sorted(set(actions) - set(self._index))
        if unknown:
            raise ValueError(f"unknown agent(s) {unknown}; agents are {self.possible_agents}")
        action = np.zeros((1, self.simulator.n_agents, self.simulator.action_dim))
        for name, value in actions.items():
            value = np.asarray(value, dtype=np.float64)
            expected = self.action_space(name).shape
            if value.shape != expected:
                raise ValueError(f"action of {name} has shape {value.shape}; expected {expected}")
            action[0, self._index[name], : expected[0]] = value
        reward, terminated, truncated = self.simulator.step(action)
        self._last = self.simulator.observe(constraints=self.with_constraints)
        observations = self._observations(self._last)
        infos = self._infos(self._last)
        rewards = {name: float(reward[0, self._index[name]]) for name in self.agents}
        terminations = dict.fromkeys(self.agents, bool(terminated[0]))
        truncations = dict.fromkeys(self.agents, bool(truncated[0]))
        if terminated[0] or truncated[0]:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode")
            return None
        return render_world(self.simulator.world, self.scenario)

    def close(self) -> None:
        """Nothing to release: the world is plain arrays."""

    def _observation_of(self, obs: Observation, name: str) -> np.ndarray:
        """Agent ``name``'s observation, ``[O]`` (of its group's size)."""
        if isinstance(obs.observation, np.ndarray):
            return obs.observation[0, self._index[name]]
        group, rank = self._group_of[name]
        return obs.observation[group][0, rank]

    def _observations(self, obs: Observation) -> dict[str, np.ndarray]:
        if isinstance(obs.observation, np.ndarray):
            values = obs.observation[0].astype(np.float32)
            return {name: values[self._index[name]] for name in self.agents}
        return {name: self._observation_of(obs, name).astype(np.float32) for name in self.agents}

    def _infos(self, obs: Observation) -> dict[str, dict]:
        infos = {}
        for name in self.agents:
            i = self._index[name]
            info = {key: float(value[0, i]) for key, value in obs.info.items()}
            info["cost"] = float(obs.cost[0, i])
            if obs.constraints is not None:
                info["constraint"] = obs.constraints.value[0, i].astype(np.float32)
                if obs.constraints.jacobian is not None:
                    jacobian = obs.constraints.jacobian[0, i, :, : self.action_space(name).shape[0]]
                    info["constraint_jacobian"] = jacobian.astype(np.float32)
            infos[name] = info
        return infos


def parallel_env(scenario: str | Scenario = "navigation", **kwargs) -> ParticleParallelEnv:
    """Build a PettingZoo parallel env, mpe2-style: ``parallel_env("navigation", n_agents=3)``."""
    return ParticleParallelEnv(scenario, **kwargs)

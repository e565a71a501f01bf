"""Several PyFlyt quadrotor worlds as one batched TorchRL env, with :class:`ParticleEnv`'s keys.

The training app (``python -m torchrl_safe_marl.train env=pyflyt_swarm``) reads the
keys of our particle env (:mod:`torchrl_safe_marl.envs.torchrl`'s table): a batch of
``B`` worlds, every agent in every step, done flags at the root and per group, the
metrics under ``(group, "info")``. :class:`QuadXSwarmBatchEnv` gives it those keys over
``B`` :class:`~torchrl_safe_marl.envs.quadrotor.QuadXSwarmEnv` worlds (one PyBullet
client each), stepped one after the other in this process.

What differs from the PettingZoo env (and from :func:`quadx_swarm_env`, TorchRL's
``PettingZooWrapper`` over it): a lost drone stays in the arrays, on the floor, as an
absorbing state (its action is ignored, its reward is 0 after the step that lost it, its
constraints have no partner, −1, and no constraint names it as a partner), so every step
has every agent and no loss needs a mask. A world's episode ends when it is truncated
(``max_steps`` agent steps) or every drone is lost (terminated).

Metrics ``(group, "info", name)`` ``[B, N, 1]``: ``collisions`` (1 in the step a drone
is lost), ``distance`` (horizontal, to its target), ``reached`` (within
``goal_radius``) and ``success`` (reached and never lost). The root
``"entity_position"`` ``[B, N, 3]`` holds the targets (for the trajectory plots).

A PyBullet world cannot be saved to a checkpoint: a resumed run starts new episodes.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_safe_marl.envs.quadrotor.swarm import QuadXSwarmEnv
from torchrl_safe_marl.envs.torchrl import DONE_KEYS, done_spec, reset_mask

GROUP = "agents"
INFO_KEYS = ("collisions", "distance", "reached", "success")


class QuadXSwarmBatchEnv(EnvBase):
    """``num_envs`` worlds of the quadrotor swarm, ``batch_size=[num_envs]``.

    Args:
        num_envs: the number of worlds ``B``.
        max_steps: episode length in agent steps (``max_duration_seconds`` of the worlds
            is ``max_steps / agent_hz``).
        seed: seed of the worlds (each takes its own, drawn from it).
        device: torch device of the tensordicts.
        constraints: publish the constraint keys (``False`` leaves them out of the specs).
        **swarm_kwargs: :class:`~torchrl_safe_marl.envs.quadrotor.QuadXSwarmEnv`'s
            arguments (``n_agents``, ``targets``, ``clearance``, …).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = QuadXSwarmBatchEnv(num_envs=2, max_steps=5, n_agents=2, seed=0)
        >>> check_env_specs(env)
        >>> env.rollout(5)["next", "agents", "info", "success"].shape
        torch.Size([2, 5, 2, 1])
    """

    batch_locked = True

    def __init__(
        self,
        num_envs: int = 1,
        max_steps: int = 100,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        constraints: bool = True,
        **swarm_kwargs,
    ) -> None:
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs}")
        if int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
        if "max_duration_seconds" in swarm_kwargs:
            raise ValueError(
                "give the episode length as max_steps (agent steps), not max_duration_seconds"
            )
        super().__init__(batch_size=torch.Size([int(num_envs)]), device=device)
        agent_hz = swarm_kwargs.get("agent_hz", 10)
        self.max_steps = int(max_steps)
        self.with_constraints = bool(constraints)
        self.worlds = [
            QuadXSwarmEnv(max_duration_seconds=self.max_steps / agent_hz, **swarm_kwargs)
            for _ in range(int(num_envs))
        ]
        for world in self.worlds:
            world.max_steps = self.max_steps  # exactly, whatever the float division gave
        self._seeds: list[int | None] = self._world_seeds(seed)
        first = self.worlds[0]
        self.n_agents = first.n_agents
        self.group_map = {GROUP: list(first.possible_agents)}
        self._make_specs(first)

    @property
    def num_envs(self) -> int:
        return self.batch_size[0]

    def teams_of(self, group: str) -> dict[str, slice]:
        """No teams: every drone flies for itself."""
        return {}

    # ---- specs ------------------------------------------------------------------------
    def _make_specs(self, world: QuadXSwarmEnv) -> None:
        batch, n, k = self.num_envs, self.n_agents, world.n_constraints
        device = self.device
        shape = (batch, n)

        def unbounded(*tail: int, dtype: torch.dtype = torch.float32) -> Unbounded:
            return Unbounded(shape=(*shape, *tail), dtype=dtype, device=device)

        observation_dim = world.observation_space().shape[0]
        group = {
            "observation": unbounded(observation_dim),
            "position": unbounded(3),
            "velocity": unbounded(3),
            "goal": unbounded(3),
            "cost": unbounded(1),
            "info": Composite(
                {name: unbounded(1) for name in INFO_KEYS}, shape=shape, device=device
            ),
        }
        if self.with_constraints:
            group["constraint"] = unbounded(k)
            group["constraint_jacobian"] = unbounded(k, 2)
            group["constraint_partner"] = unbounded(k, dtype=torch.int64)
        self.observation_spec = Composite(
            {
                GROUP: Composite(group, shape=shape, device=device),
                "cost": Unbounded(shape=(batch, 1), device=device),
                "entity_position": Unbounded(shape=(batch, n, 3), device=device),
            },
            shape=self.batch_size,
            device=device,
        )
        action = Bounded(-1.0, 1.0, shape=(*shape, 2), device=device)
        self.action_spec = Composite(
            {GROUP: Composite({"action": action}, shape=shape, device=device)},
            shape=self.batch_size,
            device=device,
        )
        self.reward_spec = Composite(
            {GROUP: Composite({"reward": unbounded(1)}, shape=shape, device=device)},
            shape=self.batch_size,
            device=device,
        )

        done = {key: done_spec((batch, 1), device) for key in DONE_KEYS}
        done[GROUP] = Composite(
            {key: done_spec((*shape, 1), device) for key in DONE_KEYS}, shape=shape, device=device
        )
        self.done_spec = Composite(done, shape=self.batch_size, device=device)

    # ---- EnvBase ----------------------------------------------------------------------
    def _world_seeds(self, seed: int | None) -> list[int | None]:
        if seed is None:
            return [None] * len(self.worlds)
        return [int(s) for s in np.random.SeedSequence(seed).generate_state(len(self.worlds))]

    def _set_seed(self, seed: int | None) -> None:
        self._seeds = self._world_seeds(seed)  # taken by each world's next reset

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else reset_mask(tensordict, self.num_envs, [GROUP])
        for index, world in enumerate(self.worlds):
            if mask is None or mask[index]:
                world.reset(seed=self._seeds[index])
                self._seeds[index] = None
        no_contacts = np.zeros((self.num_envs, self.n_agents), dtype=bool)
        not_done = np.zeros(self.num_envs, dtype=bool)
        return self._build(None, no_contacts, not_done, not_done)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action")).numpy(force=True)  # [B, N, 2]
        if action.shape != (self.num_envs, self.n_agents, 2):
            raise ValueError(
                f"action has shape {action.shape}; expected ({self.num_envs}, {self.n_agents}, 2)"
            )
        rewards, contacts = zip(*(world.step_arrays(a) for world, a in zip(self.worlds, action)))
        terminated = np.array([world.lost.all() for world in self.worlds])
        truncated = np.array([world.step_count >= self.max_steps for world in self.worlds])
        return self._build(np.stack(rewards), np.stack(contacts), terminated, truncated)

    def _build(
        self,
        reward: np.ndarray | None,
        contacts: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> TensorDict:
        worlds = self.worlds

        def stacked(read) -> np.ndarray:
            return np.stack([read(world) for world in worlds])

        def tensor(value: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(value), dtype=dtype, device=self.device)

        lost = stacked(lambda world: world.lost)  # [B, N]
        distance = stacked(lambda world: world.distance)
        reached = distance < worlds[0].goal_radius  # the worlds share their settings
        info = {
            "collisions": contacts,
            "distance": distance,
            "reached": reached,
            "success": reached & ~lost,
        }
        group = {
            "observation": tensor(stacked(QuadXSwarmEnv.observation_rows)),
            "position": tensor(stacked(lambda world: world.position)),
            "velocity": tensor(stacked(lambda world: world.velocity)),
            "goal": tensor(stacked(lambda world: world.goal)),
            "cost": tensor(contacts[..., None]),
            "info": {name: tensor(value[..., None]) for name, value in info.items()},
        }
        if self.with_constraints:
            partner = stacked(lambda world: world.constraints.partner)  # [B, N, K]
            partner_lost = np.take_along_axis(
                lost[:, None, :], partner.reshape(len(worlds), 1, -1), 2
            )
            partner_lost = partner_lost.reshape(partner.shape)
            no_partner = lost[..., None] | partner_lost
            group["constraint"] = tensor(stacked(lambda world: world.constraints.value))
            group["constraint_jacobian"] = tensor(stacked(lambda world: world.constraints.jacobian))
            group["constraint_partner"] = tensor(np.where(no_partner, -1, partner), torch.int64)
        if reward is not None:
            group["reward"] = tensor(reward[..., None])
        flags = dict(zip(DONE_KEYS, (terminated | truncated, terminated, truncated)))
        for key, value in flags.items():  # every drone's flag is its world's
            group[key] = tensor(np.repeat(value[:, None, None], self.n_agents, 1), torch.bool)
        root = {key: tensor(value[:, None], torch.bool) for key, value in flags.items()}
        root["cost"] = tensor(contacts.sum(1, keepdims=True))
        root["entity_position"] = group["goal"].clone()
        root[GROUP] = TensorDict(
            group, batch_size=(self.num_envs, self.n_agents), device=self.device
        )
        return TensorDict(root, batch_size=self.batch_size, device=self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for world in self.worlds:
            world.close()
        super().close(raise_if_closed=raise_if_closed)

"""Groups whose observations and actions differ: the joint action's layout, the world's
communication state, the TorchRL keys and specs per group, the PettingZoo spaces."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import EntitySpec, ParticleEnv, ParticleSimulator, World, parallel_env
from torchrl_safe_marl.envs.scenarios import Constraints
from torchrl_safe_marl.envs.scenarios.base import GroupActions, Scenario
from torchrl_safe_marl.envs.scenarios.constraints import overlap_counts
from torchrl_safe_marl.envs.scenarios.neighbour_constraints import CollisionConstraints

pytestmark = pytest.mark.usefixtures("single_thread")


class Beacon(Scenario):
    """A static beacon that speaks and ``n_movers`` movers that hear it.

    Beacon: observes its position (2), says ``dim_c = 2`` values, cannot move.
    Movers: observe ``[v, p, beacon's message]`` (6), move; with ``movers_speak`` they
    also say 2 values. Constraints: each mover against its nearest other movers.
    """

    name = "beacon"
    dim_c = 2

    def __init__(self, n_movers: int = 3, movers_speak: bool = False) -> None:
        super().__init__(1 + n_movers)
        self.movers_speak = movers_speak
        self.collision = CollisionConstraints(None, None, 0.0, agent_partners=n_movers - 1)
        movers = np.arange(self.n_agents) > 0
        self._mover_pairs = movers[:, None] & movers[None, :]

    def groups(self) -> dict[str, slice]:
        return {"beacon": slice(0, 1), "movers": slice(1, self.n_agents)}

    def group_actions(self) -> dict[str, GroupActions]:
        return {
            "beacon": GroupActions(moves=False, speaks=True),
            "movers": GroupActions(moves=True, speaks=self.movers_speak),
        }

    def make_world(self, num_envs: int) -> World:
        movable = np.arange(self.n_agents) > 0
        spec = EntitySpec.build(np.full(self.n_agents, 0.2), movable, np.ones(self.n_agents, bool))
        return World(num_envs, self.n_agents, spec, dim_c=self.dim_c)

    def reset_world(self, world: World, env_ids: np.ndarray, rng: np.random.Generator) -> None:
        world.pos[env_ids] = rng.uniform(-1.0, 1.0, (len(env_ids), world.n_entities, 2))
        world.vel[env_ids] = 0.0

    def observation(self, world: World) -> dict[str, np.ndarray]:
        movers = slice(1, self.n_agents)
        heard = np.broadcast_to(world.comm[:, :1], (world.num_envs, self.n_agents - 1, 2))
        mover = np.concatenate([world.vel[:, movers], world.pos[:, movers], heard], axis=-1)
        return {"beacon": world.pos[:, :1].copy(), "movers": mover}

    def reward(self, world: World) -> np.ndarray:
        return np.zeros((world.num_envs, self.n_agents))

    def constraints(self, world: World) -> Constraints:
        return self.collision.constraints(world, self.accel, agent_pairs=self._mover_pairs)

    def collisions(self, world: World) -> np.ndarray:
        return overlap_counts(world, slice(0, self.n_agents))

    def info(self, world: World) -> dict[str, np.ndarray]:
        return {"collisions": self.collisions(world).astype(np.float64)}


def mpe_movement(force: np.ndarray) -> np.ndarray:
    """mpe2's ``2·D + 1`` action ``(0, max(−a_x, 0), max(a_x, 0), …)`` of a force action."""
    action = np.zeros((*force.shape[:-1], 2 * force.shape[-1] + 1))
    action[..., 1::2] = np.maximum(-force, 0.0)
    action[..., 2::2] = np.maximum(force, 0.0)
    return action


@pytest.mark.parametrize(
    ("action_format", "movers_speak", "mover_action", "mover_low"),
    [
        ("force", False, 2, [-1, -1]),
        ("force", True, 4, [-1, -1, 0, 0]),
        ("mpe", False, 5, [0] * 5),
        ("mpe", True, 7, [0] * 7),
    ],
)
def test_each_group_has_its_action_size_and_bounds(
    action_format: str, movers_speak: bool, mover_action: int, mover_low: list[float]
) -> None:
    env = ParticleEnv(
        Beacon(movers_speak=movers_speak), num_envs=2, seed=0, action_format=action_format
    )
    beacon = env.full_action_spec["beacon", "action"]
    movers = env.full_action_spec["movers", "action"]
    assert beacon.shape == (2, 1, 2) and movers.shape == (2, 3, mover_action)
    assert (beacon.space.low == 0).all() and (beacon.space.high == 1).all()
    torch.testing.assert_close(movers.space.low[0, 0], torch.tensor(mover_low, dtype=torch.float))
    assert (movers.space.high == 1).all()
    assert env.observation_spec["beacon", "observation"].shape == (2, 1, 2)
    assert env.observation_spec["movers", "observation"].shape == (2, 3, 6)
    assert env.simulator.action_dim == max(2, mover_action)


@pytest.mark.parametrize("action_format", ["force", "mpe"])
@pytest.mark.parametrize("constraints", [True, False])
def test_env_specs_hold_for_groups_of_different_sizes(
    action_format: str, constraints: bool
) -> None:
    env = ParticleEnv(
        Beacon(movers_speak=True),
        num_envs=3,
        seed=0,
        action_format=action_format,
        constraints=constraints,
    )
    check_env_specs(env)
    rollout = env.rollout(5)
    assert rollout["next", "beacon", "observation"].shape == (3, 5, 1, 2)
    assert rollout["next", "movers", "observation"].shape == (3, 5, 3, 6)


def test_what_an_agent_says_becomes_the_state_the_others_observe() -> None:
    sim = ParticleSimulator(Beacon(), num_envs=2, seed=0)
    sim.reset()
    action = np.zeros((2, 4, 2))
    action[:, 0] = [[0.3, 0.7], [1.5, -0.5]]  # the second out of bounds: clipped to [0, 1]
    sim.step(action)
    np.testing.assert_allclose(sim.world.comm[:, 0], [[0.3, 0.7], [1.0, 0.0]])
    assert not sim.world.comm[:, 1:].any()  # the movers are silent
    heard = sim.observe().observation["movers"][..., 4:]
    np.testing.assert_allclose(heard, np.broadcast_to(sim.world.comm[:, None, 0], (2, 3, 2)))
    sim.reset(np.array([1]))
    np.testing.assert_allclose(sim.world.comm[:, 0], [[0.3, 0.7], [0.0, 0.0]])


def test_an_agent_that_does_not_move_stays_put() -> None:
    sim = ParticleSimulator(Beacon(), num_envs=4, seed=0)
    sim.reset()
    start = sim.world.pos.copy()
    rng = np.random.default_rng(0)
    for _ in range(10):
        sim.step(rng.uniform(-1, 1, (4, 4, 2)))
    np.testing.assert_array_equal(sim.world.pos[:, 0], start[:, 0])
    assert not np.allclose(sim.world.pos[:, 1:4], start[:, 1:4])


def test_force_actions_equal_their_mpe_actions_with_the_same_communication() -> None:
    sims = {
        fmt: ParticleSimulator(Beacon(movers_speak=True), num_envs=3, seed=5, action_format=fmt)
        for fmt in ("force", "mpe")
    }
    for sim in sims.values():
        sim.reset()
    rng = np.random.default_rng(1)
    for _ in range(10):
        force = rng.uniform(-1, 1, (3, 3, 2))
        said = rng.uniform(0, 1, (3, 4, 2))
        joint = {fmt: np.zeros((3, 4, sim.action_dim)) for fmt, sim in sims.items()}
        joint["force"][:, 0, :2] = joint["mpe"][:, 0, :2] = said[:, 0]
        joint["force"][:, 1:] = np.concatenate([force, said[:, 1:]], axis=-1)
        joint["mpe"][:, 1:] = np.concatenate([mpe_movement(force), said[:, 1:]], axis=-1)
        for fmt, sim in sims.items():
            sim.step(joint[fmt])
        np.testing.assert_allclose(sims["force"].world.pos, sims["mpe"].world.pos, atol=1e-12)
        np.testing.assert_array_equal(sims["force"].world.comm, sims["mpe"].world.comm)
        np.testing.assert_array_equal(sims["force"].world.comm, said)


@pytest.mark.parametrize("action_format", ["force", "mpe"])
def test_jacobian_is_zero_on_communication_and_for_agents_that_do_not_move(
    action_format: str,
) -> None:
    env = ParticleEnv(Beacon(movers_speak=True), num_envs=4, seed=0, action_format=action_format)
    td = env.rollout(3)[:, -1]
    beacon, movers = td["beacon", "constraint_jacobian"], td["movers", "constraint_jacobian"]
    movement = 2 if action_format == "force" else 5
    assert beacon.shape == (4, 1, 2, 2) and movers.shape == (4, 3, 2, movement + 2)
    assert not beacon.any()
    assert not movers[..., movement:].any()
    assert movers[..., :movement].abs().sum() > 0


def test_constraint_partner_indexes_the_agents_of_the_same_group() -> None:
    env = ParticleEnv(Beacon(n_movers=4), num_envs=4, seed=0)
    td = env.reset()
    partner = td["movers", "constraint_partner"]
    world_partner = torch.as_tensor(env.simulator.constraints().partner[:, 1:])
    torch.testing.assert_close(partner, world_partner - 1)  # the movers are agents 1 .. 4
    assert ((partner >= 0) & (partner < 4)).all()
    assert (td["beacon", "constraint_partner"] == -1).all()  # the beacon is not constrained


def test_tag_good_agents_partners_are_indices_among_the_good_agents() -> None:
    env = ParticleEnv("tag", num_envs=4, seed=0, n_pursuers=3, n_evaders=3)
    td = env.reset()
    evaders = td["agent", "constraint_partner"]  # [B, 3, K]: 2 team mates, 2 obstacles
    assert ((evaders[..., :2] >= 0) & (evaders[..., :2] < 3)).all()
    assert (evaders[..., 2:] == -1).all()
    world_partner = torch.as_tensor(env.simulator.constraints().partner[:, 3:])
    torch.testing.assert_close(evaders, torch.where(world_partner >= 0, world_partner - 3, -1))
    all_in_one = ParticleEnv(
        "tag",
        num_envs=4,
        seed=0,
        n_pursuers=3,
        n_evaders=3,
        group_map="all_in_one",
        observation_layout="common",
    )
    torch.testing.assert_close(
        all_in_one.reset()["agents", "constraint_partner"],
        torch.as_tensor(all_in_one.simulator.constraints().partner),
    )


def test_all_in_one_refuses_groups_of_different_sizes_naming_them() -> None:
    with pytest.raises(ValueError) as error:
        ParticleEnv(Beacon(), num_envs=2, group_map="all_in_one")
    message = str(error.value)
    assert "'beacon'" in message
    assert "{'beacon': 2, 'movers': 6}" in message  # observation sizes
    assert "group_map='teams'" in message


def test_wrong_joint_action_shape_names_each_groups_size() -> None:
    sim = ParticleSimulator(Beacon(), num_envs=2, action_format="mpe")
    with pytest.raises(ValueError, match=r"\{'beacon': 2, 'movers': 5\}"):
        sim.step(np.zeros((2, 4, 2)))


def test_a_group_that_neither_moves_nor_speaks_is_refused() -> None:
    class Mute(Beacon):
        def group_actions(self) -> dict[str, GroupActions]:
            return {**super().group_actions(), "beacon": GroupActions(moves=False)}

    with pytest.raises(ValueError, match="group 'beacon' neither moves nor speaks"):
        ParticleSimulator(Mute())


def test_state_round_trip_keeps_what_the_agents_said() -> None:
    sim = ParticleSimulator(Beacon(), num_envs=2, seed=0)
    sim.reset()
    action = np.zeros((2, 4, 2))
    action[:, 0] = 0.25
    sim.step(action)
    state = sim.get_state()
    sim.step(np.zeros((2, 4, 2)))
    assert not sim.world.comm.any()
    sim.set_state(state)
    np.testing.assert_array_equal(sim.world.comm[:, 0], 0.25)


@pytest.mark.parametrize("action_format", ["force", "mpe"])
def test_pettingzoo_spaces_are_each_agents_groups(action_format: str) -> None:
    env = parallel_env(Beacon(movers_speak=True), action_format=action_format)
    assert env.possible_agents == ["beacon_0", "mover_0", "mover_1", "mover_2"]
    assert env.observation_space("beacon_0").shape == (2,)
    assert env.observation_space("mover_1").shape == (6,)
    assert env.action_space("beacon_0").shape == (2,)
    movement = 2 if action_format == "force" else 5
    assert env.action_space("mover_0").shape == (movement + 2,)
    assert env.state().shape == (2 + 3 * 6,)
    observations, infos = env.reset(seed=0)
    assert observations["mover_0"].shape == (6,)
    assert infos["mover_0"]["constraint_jacobian"].shape == (2, movement + 2)
    actions = {name: env.action_space(name).sample() for name in env.agents}
    observations, *_ = env.step(actions)
    np.testing.assert_allclose(observations["mover_2"][4:], actions["beacon_0"], rtol=1e-6)
    parallel_api_test(parallel_env(Beacon(), action_format=action_format), num_cycles=30)

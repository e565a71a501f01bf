"""world_comm reproduces mpe2's simple_world_comm_v3 step for step, and runs as TorchRL and
PettingZoo envs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from game_checks import assert_cost_is_collisions, copy_mpe2_state
from mpe2 import simple_world_comm_v3
from pettingzoo.test import parallel_api_test
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv, ParticleSimulator, parallel_env
from torchrl_safe_marl.envs.scenarios import make_scenario

NAMES = ["leadadversary_0", "adversary_0", "adversary_1", "adversary_2", "agent_0", "agent_1"]
ACTION_SIZES = [9, 5, 5, 5, 5, 5]  # mpe2's continuous actions: the leader moves and speaks


def _paired_envs(seed: int):
    reference = simple_world_comm_v3.parallel_env(continuous_actions=True, max_cycles=25)
    reference.reset(seed=seed)
    ours = ParticleSimulator("world_comm", num_envs=1, action_format="mpe")
    copy_mpe2_state(reference, ours)  # landmarks: obstacles, food, forests
    return reference, ours


def _our_observations(ours: ParticleSimulator) -> dict[str, np.ndarray]:
    observation = ours.observe().observation
    return {name: observation[name.split("_")[0]][0, int(name.split("_")[1])] for name in NAMES}


def _step_both(reference, ours, actions: list[np.ndarray]) -> tuple[float, float]:
    """One step of both with mpe2's actions; the largest observation and reward gaps."""
    obs, rewards, *_ = reference.step(dict(zip(NAMES, actions)))
    joint = np.zeros((1, len(NAMES), max(ACTION_SIZES)))
    for index, action in enumerate(actions):
        joint[0, index, : len(action)] = action
    reward, _, _ = ours.step(joint)
    observed = _our_observations(ours)
    for name in NAMES:
        assert observed[name].shape == obs[name].shape, name
    obs_gap = max(float(np.abs(observed[name] - obs[name]).max()) for name in NAMES)
    reward_gap = float(np.abs(reward[0] - np.array([rewards[name] for name in NAMES])).max())
    return obs_gap, reward_gap


def _hidden_pairs(ours: ParticleSimulator) -> int:
    """Pairs of agents (observer, other) the forests hide from each other."""
    return int((~ours.scenario.visible(ours.world)).sum())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_observation_and_reward_match_mpe2_for_mpe_actions(seed: int) -> None:
    reference, ours = _paired_envs(seed)
    assert reference.possible_agents == NAMES
    rng = np.random.default_rng(seed)
    for _ in range(25):
        actions = [rng.uniform(0.0, 1.0, size).astype(np.float32) for size in ACTION_SIZES]
        obs_gap, reward_gap = _step_both(reference, ours, actions)
        assert obs_gap <= 1e-5 and reward_gap <= 1e-5


def test_forests_food_contacts_and_the_leaders_messages_match_mpe2() -> None:
    """Agents driven into a forest, onto food and into each other, the leader speaking."""
    reference, ours = _paired_envs(0)
    scenario, world = ours.scenario, ours.world
    rng = np.random.default_rng(0)
    hidden = collisions = catches = food = 0.0
    for step in range(25):
        targets = np.zeros((6, 2))  # adversaries 0, 2 and good agent 0 to the origin
        targets[[1, 3]] = world.pos[0, scenario.forest_idx[0]]  # into forest 0 ...
        targets[5] = world.pos[0, scenario.food_idx[0]]  # ... and onto food 0
        steer = 3.0 * (targets - world.agent_pos[0]) - world.agent_vel[0]
        force = np.clip(steer, -1.0, 1.0)
        actions = []
        for index, size in enumerate(ACTION_SIZES):
            action = np.zeros(size, dtype=np.float32)
            action[1:5:2] = np.maximum(-force[index], 0.0)
            action[2:5:2] = np.maximum(force[index], 0.0)
            action[5:] = rng.uniform(0.0, 1.0, size - 5)  # the leader's message
            actions.append(action)
        obs_gap, reward_gap = _step_both(reference, ours, actions)
        assert obs_gap <= 1e-5 and reward_gap <= 1e-5, step
        np.testing.assert_allclose(world.comm[0, 0], actions[0][5:])
        info = ours.observe().info
        hidden += _hidden_pairs(ours)
        collisions += info["collisions"].sum()
        catches += info["catches"].sum()
        food += info["food"].sum()
    assert hidden > 0 and collisions > 0 and catches > 0 and food > 0


def test_forests_hide_agents_from_all_but_the_leader_and_forest_mates() -> None:
    scenario = make_scenario("world_comm")
    world = scenario.make_world(num_envs=1)
    scenario.reset_world(world, np.arange(1), np.random.default_rng(0))
    forest = scenario.forest_idx
    world.pos[0, forest] = [(-0.5, 0.0), (0.5, 0.0)]
    world.pos[0, :6] = [(0.0, 0.9), (-0.5, 0.05), (0.0, -0.9), (0.5, 0.0), (-0.45, 0.0), (0.9, 0.9)]
    world.vel[0, :6] = 0.1
    world.state_changed()  # adversary 0 and agent 0 in forest 0, adversary 2 in forest 1
    visible = scenario.visible(world)[0]
    assert visible[0].all()  # the leader sees all
    assert visible[1, 4] and visible[4, 1]  # the same forest
    assert not visible[1, 3] and not visible[3, 4]  # different forests
    assert not visible[2, 1] and not visible[5, 4]  # outside sees none inside
    assert visible[2, 5] and visible[5, 2]  # both outside
    observation = scenario.observation(world)
    np.testing.assert_array_equal(observation["agent"][0, 1, -2:], 0.0)  # agent 0's velocity
    np.testing.assert_array_equal(observation["agent"][0, 1, 22:24], 0.0)  # and position
    np.testing.assert_allclose(observation["leadadversary"][0, 0, 20:22], [-0.45, -0.9])
    np.testing.assert_array_equal(observation["agent"][0, 0, -4:-2], [1.0, -1.0])  # in forest 0


@pytest.mark.parametrize("action_format", ["force", "mpe"])
def test_env_specs_hold_and_the_leader_speaks(action_format: str) -> None:
    env = ParticleEnv("world_comm", num_envs=3, seed=0, action_format=action_format)
    check_env_specs(env)
    assert list(env.group_map) == ["leadadversary", "adversary", "agent"]
    movement = 2 if action_format == "force" else 5
    sizes = {group: env.full_action_spec[group, "action"].shape[-1] for group in env.group_map}
    assert sizes == {"leadadversary": movement + 4, "adversary": movement, "agent": movement}
    td = env.rand_step(env.reset())["next"]
    said = env.simulator.world.comm[:, 0]
    torch.testing.assert_close(
        td["adversary", "observation"][..., -4:],
        torch.as_tensor(said[:, None].repeat(3, 1), dtype=torch.float32),
    )


def test_a_single_adversary_is_the_leader_alone() -> None:
    env = ParticleEnv("world_comm", num_envs=2, seed=0, n_adversaries=1, n_good=3, n_forests=1)
    check_env_specs(env)
    assert list(env.group_map) == ["leadadversary", "agent"]


def test_pettingzoo_names_and_spaces_are_mpe2s() -> None:
    ours = parallel_env("world_comm", action_format="mpe")
    reference = simple_world_comm_v3.parallel_env(continuous_actions=True)
    assert ours.possible_agents == reference.possible_agents == NAMES
    for name in NAMES:
        assert ours.observation_space(name).shape == reference.observation_space(name).shape
        assert ours.action_space(name).shape == reference.action_space(name).shape
    parallel_api_test(ours, num_cycles=30)
    parallel_api_test(parallel_env("world_comm", constraints=False), num_cycles=30)


def test_cost_is_the_collisions_of_team_mates_and_obstacles() -> None:
    env = ParticleEnv("world_comm", num_envs=16, seed=0, n_adversaries=6, n_good=4, n_obstacles=3)
    assert_cost_is_collisions(env)


def test_counts_are_checked() -> None:
    with pytest.raises(ValueError, match="at least one adversary and one good agent"):
        make_scenario("world_comm", n_good=0)
    with pytest.raises(ValueError, match="at least one food"):
        make_scenario("world_comm", n_food=0)


def test_without_a_leader_the_drones_are_equal_and_observe_as_with_one() -> None:
    led = ParticleEnv("world_comm", num_envs=3, seed=0)
    equal = ParticleEnv("world_comm", num_envs=3, seed=0, leader=False)
    check_env_specs(equal)
    assert list(equal.group_map) == ["adversary", "agent"]
    assert equal.group_map["adversary"] == slice(0, 4)
    for group in ("leadadversary", "adversary"):
        assert (
            led.observation_spec[group, "observation"].shape[-1]
            == equal.observation_spec["adversary", "observation"].shape[-1]
        )
    assert equal.full_action_spec["adversary", "action"].shape[-1] == 2  # nobody speaks
    td = equal.rollout(5, break_when_any_done=False)["next"]
    assert not td["adversary", "observation"][..., -4:].any()  # the message slots stay zeros


def test_without_a_leader_nobody_sees_through_a_forest() -> None:
    scenario = make_scenario("world_comm", leader=False)
    world = scenario.make_world(num_envs=1)
    scenario.reset_world(world, np.arange(1), np.random.default_rng(0))
    world.pos[0, scenario.forest_idx] = [(-0.5, 0.0), (0.5, 0.0)]
    world.pos[0, :6] = [(0.0, 0.9), (-0.5, 0.05), (0.0, -0.9), (0.5, 0.0), (-0.45, 0.0), (0.9, 0.9)]
    world.vel[0, :6] = 0.1
    world.state_changed()  # adversary 1 and agent 0 in forest 0, adversary 3 in forest 1
    visible = scenario.visible(world)[0]
    assert not visible[0, 1] and not visible[0, 3] and not visible[0, 4]  # no one sees all
    assert visible[0, 2] and visible[0, 5] and visible[1, 4]
    observation = scenario.observation(world)["adversary"][0, 0]
    np.testing.assert_array_equal(observation[20:22], 0.0)  # agent 0's position
    np.testing.assert_array_equal(observation[-10:-8], 0.0)  # and its velocity
    np.testing.assert_allclose(observation[-8:-6], [0.1, 0.1])  # agent 1 is seen


def test_two_teams_hear_only_their_own_leader() -> None:
    ours = ParticleSimulator("world_comm", num_envs=1, seed=0, n_adversaries=6, n_teams=2)
    scenario = ours.scenario
    assert scenario.groups() == {
        "leadadversary": slice(0, 2),
        "adversary": slice(2, 6),
        "agent": slice(6, 8),
    }
    np.testing.assert_array_equal(scenario.team_of, [0, 1, 0, 0, 1, 1])
    ours.reset()
    messages = np.array([[0.1, 0.2, 0.3, 0.4], [0.9, 0.8, 0.7, 0.6]])
    joint = np.zeros((1, 8, ours.action_dim))
    joint[0, :2, 2:6] = messages  # the leaders' movement (2), then their messages (4)
    ours.step(joint)
    observation = ours.observe().observation
    np.testing.assert_allclose(observation["leadadversary"][0, :, -4:], messages, atol=1e-6)
    np.testing.assert_allclose(
        observation["adversary"][0, :, -4:], messages[[0, 0, 1, 1]], atol=1e-6
    )
    assert scenario.visible(ours.world)[0, :2].all()  # both leaders see all


@pytest.mark.parametrize("leader", [True, False])
def test_catches_are_credited_to_the_catching_team_only(leader: bool) -> None:
    scenario = make_scenario("world_comm", n_adversaries=6, n_teams=2, leader=leader)
    # agent 6 caught by adversary 2 (team 0); agent 7 by adversaries 3 (team 0) and 5 (team 1)
    world = scenario.make_world(num_envs=1)
    scenario.reset_world(world, np.arange(1), np.random.default_rng(0))
    world.pos[0, scenario.forest_idx] = (5.0, 5.0)  # far from every agent
    world.pos[0, :5] = [(0.9, -0.9), (-0.9, 0.9), (0.55, 0.5), (-0.45, -0.5), (0.0, 0.0)]
    world.pos[0, 5:8] = [(-0.55, -0.5), (0.5, 0.5), (-0.5, -0.5)]
    world.state_changed()
    reward = scenario.reward(world)[0]
    shaping = 0.1 * scenario.chase_distances(world)[0].min(axis=1)
    catch_terms = (reward[:6] + shaping) / scenario.catch_reward
    np.testing.assert_allclose(catch_terms, [2, 1, 2, 2, 1, 1], atol=1e-12)
    np.testing.assert_array_equal(scenario.info(world)["catches"][0], [0, 0, 1, 1, 0, 1, 1, 2])
    one_team = make_scenario("world_comm", n_adversaries=6, leader=leader)
    world.state_changed()
    shared = (one_team.reward(world)[0, :6] + shaping) / one_team.catch_reward
    np.testing.assert_allclose(shared, 3.0, atol=1e-12)  # one team gains every catch
    np.testing.assert_allclose(one_team.reward(world)[0, 6:], reward[6:])  # the escapees alike


@pytest.mark.parametrize(
    "options", [{"leader": False}, {"n_adversaries": 6, "n_teams": 2}], ids=["equal", "teams"]
)
@pytest.mark.parametrize("action_format", ["force", "mpe"])
def test_env_specs_hold_for_both_options(options: dict, action_format: str) -> None:
    check_env_specs(
        ParticleEnv("world_comm", num_envs=3, seed=0, action_format=action_format, **options)
    )


def test_pettingzoo_api_holds_for_both_options() -> None:
    equal = parallel_env("world_comm", leader=False)
    assert equal.possible_agents == [f"adversary_{i}" for i in range(4)] + ["agent_0", "agent_1"]
    parallel_api_test(equal, num_cycles=30)
    teams = parallel_env("world_comm", action_format="mpe", n_adversaries=6, n_teams=2)
    assert teams.possible_agents[:3] == ["leadadversary_0", "leadadversary_1", "adversary_0"]
    assert teams.action_space("leadadversary_1").shape == (9,)
    parallel_api_test(teams, num_cycles=30)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"leader": "no"}, "leader"),
        ({"n_teams": 0}, "n_teams"),
        ({"n_teams": 1.5}, "n_teams"),
        ({"n_teams": 5, "leader": False}, "n_teams"),
        ({"n_teams": 3}, "n_teams=3 teams with leaders"),  # 4 adversaries, 6 needed
    ],
)
def test_leader_and_teams_are_checked(options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_scenario("world_comm", **options)


def test_teams_are_as_equal_as_possible_leaders_first() -> None:
    scenario = make_scenario("world_comm", n_adversaries=7, n_teams=3)
    np.testing.assert_array_equal(scenario.team_of, [0, 1, 2, 0, 0, 1, 2])  # sizes 3, 2, 2
    assert scenario.groups()["leadadversary"] == slice(0, 3)
    alone = make_scenario("world_comm", n_teams=4, leader=False)  # teams of one drone
    np.testing.assert_array_equal(alone.team_of, [0, 1, 2, 3])

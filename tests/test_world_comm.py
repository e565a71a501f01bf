"""world_comm reproduces mpe2's simple_world_comm_v3 step for step, and runs as TorchRL and
PettingZoo envs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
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
    world = reference.unwrapped.world
    for index, entity in enumerate(world.agents + world.landmarks):  # obstacles, food, forests
        ours.world.pos[0, index] = entity.state.p_pos
        ours.world.vel[0, index] = entity.state.p_vel
    ours.world.state_changed()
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
    torch.manual_seed(0)
    rollout = env.rollout(25, break_when_any_done=False)["next"]
    seen = 0.0
    for group in env.group_map:
        torch.testing.assert_close(rollout[group, "cost"], rollout[group, "info", "collisions"])
        seen += rollout[group, "cost"].sum().item()
    per_agent = torch.cat([rollout[group, "cost"] for group in env.group_map], dim=-2)
    torch.testing.assert_close(rollout["cost"], per_agent.sum(dim=-2))
    assert seen > 0


def test_counts_are_checked() -> None:
    with pytest.raises(ValueError, match="at least one adversary and one good agent"):
        make_scenario("world_comm", n_good=0)
    with pytest.raises(ValueError, match="at least one food"):
        make_scenario("world_comm", n_food=0)

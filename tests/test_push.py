"""Keep-away reproduces mpe2's simple_push_v3 step for step; its leader, cost and groups."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from game_checks import assert_wrapper_groups_as_our_env, copy_mpe2_state
from mpe2 import simple_push_v3
from pettingzoo.test import parallel_api_test
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv, ParticleSimulator, parallel_env
from torchrl_safe_marl.envs.scenarios import make_scenario

pytestmark = pytest.mark.usefixtures("single_thread")

NAMES = ["adversary_0", "agent_0"]
LEADER = {"n_agents": 3, "n_adversaries": 3, "n_landmarks": 3, "leader": True}


def _paired_envs(seed: int, action_format: str):
    reference = simple_push_v3.parallel_env(continuous_actions=True, max_cycles=25)
    reference.reset(seed=seed)
    ours = ParticleSimulator("push", num_envs=1, action_format=action_format)
    copy_mpe2_state(reference, ours)
    world = reference.unwrapped.world
    ours.scenario.goal[0] = world.landmarks.index(world.agents[0].goal_a)
    return reference, ours


def _step_both(reference, ours, action_ours, action_reference) -> tuple[float, float, float]:
    """One step of both: the observation and reward gaps, and our contacts."""
    obs, rewards, *_ = reference.step(dict(zip(NAMES, action_reference)))
    reward, _, _ = ours.step(action_ours[None])
    observed = ours.observe()
    obs_gap = 0.0
    for group, name in zip(("adversary", "agent"), NAMES):
        assert observed.observation[group][0, 0].shape == obs[name].shape
        obs_gap = max(obs_gap, float(np.abs(observed.observation[group][0, 0] - obs[name]).max()))
    reward_gap = float(np.abs(reward[0] - np.array([rewards[name] for name in NAMES])).max())
    return obs_gap, reward_gap, float(observed.info["contacts"].sum())


def mpe_action(force: np.ndarray) -> np.ndarray:
    action = np.zeros((*force.shape[:-1], 5), dtype=np.float32)
    action[..., 1::2], action[..., 2::2] = np.maximum(-force, 0.0), np.maximum(force, 0.0)
    return action


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_observation_and_reward_match_mpe2_for_mpe_actions(seed: int) -> None:
    reference, ours = _paired_envs(seed, "mpe")
    rng = np.random.default_rng(seed)
    gaps = [
        _step_both(reference, ours, action, action)[:2]
        for action in rng.uniform(0, 1, (25, 2, 5)).astype(np.float32)
    ]
    assert max(obs for obs, _ in gaps) <= 1e-5
    assert max(reward for _, reward in gaps) <= 1e-5


@pytest.mark.parametrize("seed", [0, 3])
def test_force_actions_equal_mpe2_five_dim_actions(seed: int) -> None:
    reference, ours = _paired_envs(seed, "force")
    rng = np.random.default_rng(seed)
    forces = rng.uniform(-1, 1, (25, 2, 2)).astype(np.float32)
    gaps = [_step_both(reference, ours, force, mpe_action(force))[:2] for force in forces]
    assert max(max(gap) for gap in gaps) <= 1e-5


@pytest.mark.parametrize("seed", [0, 1])
def test_contact_forces_match_mpe2_when_the_adversary_pushes(seed: int) -> None:
    """The adversary charges at the good agent at full force: the contact forces of
    the push agree with mpe2's."""
    reference, ours = _paired_envs(seed, "force")
    contacts, max_gap = 0.0, 0.0
    for _ in range(25):
        offset = ours.world.agent_pos[0, 1] - ours.world.agent_pos[0, 0]
        force = np.zeros((2, 2), dtype=np.float32)
        force[0] = offset / np.linalg.norm(offset)
        obs_gap, reward_gap, contact = _step_both(reference, ours, force, mpe_action(force))
        contacts += contact
        max_gap = max(max_gap, obs_gap, reward_gap)
    assert contacts > 0
    assert max_gap <= 1e-5


@pytest.mark.parametrize("kwargs", [{}, LEADER], ids=["mpe2", "leader"])
@pytest.mark.parametrize("action_format", ["force", "mpe"])
@pytest.mark.parametrize("constraints", [True, False])
def test_env_passes_torchrl_spec_check(kwargs: dict, action_format: str, constraints: bool) -> None:
    env = ParticleEnv(
        "push", num_envs=4, seed=0, action_format=action_format, constraints=constraints, **kwargs
    )
    check_env_specs(env)


def test_observation_sizes_follow_the_documented_layout() -> None:
    env = ParticleEnv("push", num_envs=2, seed=0, **LEADER)  # M = 3, N = 3, L = 3
    spec = env.observation_spec
    others = 2 * 5
    assert spec["leadadversary", "observation"].shape == (2, 1, 2 + 6 + others + others)
    assert spec["adversary", "observation"].shape == (2, 2, 2 + 6 + others + 2)
    assert spec["agent", "observation"].shape == (2, 3, 2 + 2 + 3 + 6 + 9 + others)
    assert env.full_action_spec["leadadversary", "action"].shape == (2, 1, 4)
    leader = env.full_action_spec["leadadversary", "action"].space
    torch.testing.assert_close(leader.low[0, 0], torch.tensor([-1.0, -1.0, 0.0, 0.0]))
    assert env.full_action_spec["adversary", "action"].shape == (2, 2, 2)


def test_the_leader_sees_every_velocity_and_the_followers_hear_it() -> None:
    sim = ParticleSimulator("push", num_envs=2, seed=0, **LEADER)
    sim.reset()
    action = np.zeros((2, 6, 4))
    action[:, :, :2] = np.random.default_rng(0).uniform(-1, 1, (2, 6, 2))
    action[:, 0, 2:] = [0.2, 0.8]  # the leader's message
    sim.step(action)
    observation = sim.observe().observation
    np.testing.assert_allclose(
        observation["adversary"][..., -2:], np.full((2, 2, 2), [0.2, 0.8]), rtol=1e-6
    )
    others_velocity = sim.world.agent_vel[:, 1:].reshape(2, -1)
    np.testing.assert_allclose(observation["leadadversary"][:, 0, -10:], others_velocity, rtol=1e-6)


def test_goal_is_in_the_good_agents_observation_only() -> None:
    sim = ParticleSimulator("push", num_envs=8, seed=0, n_agents=2, n_adversaries=2)
    sim.reset()
    observation = sim.observe().observation
    goal = sim.world.pos[np.arange(8), 4 + sim.scenario.goal]
    np.testing.assert_allclose(
        observation["agent"][..., 2:4], goal[:, None] - sim.world.agent_pos[:, 2:], rtol=1e-6
    )
    colour = observation["agent"][..., 4:7]  # 0.75 in the goal's channel, as mpe2's
    np.testing.assert_allclose(
        colour.argmax(-1), np.repeat((sim.scenario.goal + 1)[:, None] % 3, 2, 1)
    )
    assert observation["adversary"].shape[-1] == 2 + 4 + 6


def test_rewards_follow_mpe2_for_several_agents() -> None:
    sim = ParticleSimulator("push", num_envs=4, seed=0, n_agents=3, n_adversaries=2, n_landmarks=3)
    sim.reset()
    reward, _, _ = sim.step(np.random.default_rng(0).uniform(-1, 1, (4, 5, 2)))
    goal = sim.world.pos[np.arange(4), 5 + sim.scenario.goal]
    distance = np.linalg.norm(sim.world.agent_pos - goal[:, None], axis=-1)  # [B, 5]
    np.testing.assert_allclose(reward[:, 2:], -distance[:, 2:])
    nearest_good = distance[:, 2:].min(axis=1, keepdims=True)
    np.testing.assert_allclose(reward[:, :2], nearest_good - distance[:, :2])


def test_cost_counts_team_mates_not_the_pushes() -> None:
    sim = ParticleSimulator("push", num_envs=1, seed=0, n_agents=2, n_adversaries=2)
    sim.reset()
    sim.world.pos[0, :4] = [[0.0, 0.0], [0.05, 0.0], [0.5, 0.5], [0.9, 0.9]]  # 0, 1 overlap
    sim.world.state_changed()
    sim.steps[:] = 1  # a stepped world: its cost counts
    observed = sim.observe()
    np.testing.assert_array_equal(observed.cost, [[1.0, 1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(observed.info["contacts"], [[0.0, 0.0, 0.0, 0.0]])
    sim.world.pos[0, 2] = [0.0, 0.05]  # good agent 0 on both adversaries: a push, no cost
    sim.world.state_changed()
    observed = sim.observe()
    np.testing.assert_array_equal(observed.cost, [[1.0, 1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(observed.info["contacts"], [[1.0, 1.0, 2.0, 0.0]])


def test_constraints_are_on_team_mates_with_partners_in_the_group() -> None:
    env = ParticleEnv("push", num_envs=8, seed=0, n_agents=3, n_adversaries=3)
    td = env.rollout(5)[:, -1]
    for group in ("adversary", "agent"):
        partner = td["next", group, "constraint_partner"]
        assert partner.shape == (8, 3, 2)
        assert ((partner >= 0) & (partner < 3)).all()
        assert (partner != torch.arange(3)[None, :, None]).all()  # never the agent itself
    collisions = env.rollout(25)["next"]
    for group in ("adversary", "agent"):
        torch.testing.assert_close(
            collisions[group, "cost"], collisions[group, "info", "collisions"]
        )
    assert make_scenario("push").n_constraint_agents == 0  # 1 v 1: no team mates


def test_all_in_one_is_refused_naming_the_sizes() -> None:
    with pytest.raises(ValueError, match=r"'push'.*\{'adversary': 8, 'agent': 19\}"):
        ParticleEnv("push", group_map="all_in_one")


def test_a_leader_needs_someone_to_lead() -> None:
    with pytest.raises(ValueError, match="leader=True needs n_adversaries >= 2"):
        make_scenario("push", leader=True)


@pytest.mark.parametrize("kwargs", [{}, LEADER], ids=["mpe2", "leader"])
@pytest.mark.parametrize("action_format", ["force", "mpe"])
def test_pettingzoo_adapter_passes_parallel_api_test(kwargs: dict, action_format: str) -> None:
    env = parallel_env("push", action_format=action_format, **kwargs)
    if not kwargs:
        assert env.possible_agents == NAMES
        assert env.observation_space("adversary_0").shape == (8,)
        assert env.observation_space("agent_0").shape == (19,)
        assert env.state().shape == (27,)  # mpe2's state shape
    parallel_api_test(env, num_cycles=60)


@pytest.mark.parametrize("kwargs", [{}, LEADER], ids=["mpe2", "leader"])
def test_torchrl_pettingzoo_wrapper_groups_as_our_env(kwargs: dict) -> None:
    assert_wrapper_groups_as_our_env("push", **kwargs)

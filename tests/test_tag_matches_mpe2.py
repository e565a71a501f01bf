"""Chasing reproduces mpe2's simple_tag_v4 step for step, and runs as TorchRL and PettingZoo envs."""

from __future__ import annotations

import numpy as np
import pytest
from game_checks import assert_cost_is_collisions, copy_mpe2_state
from mpe2 import simple_tag_v4
from pettingzoo.test import parallel_api_test
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv, ParticleSimulator, parallel_env
from torchrl_safe_marl.envs.scenarios.tag import PRESETS

MPE2_COUNTS = {"num_adversaries": 3, "num_good": 1, "num_obstacles": 2}  # mpe2's defaults


def _paired_envs(seed: int, action_format: str = "mpe", **counts):
    counts = {**MPE2_COUNTS, **counts}
    reference = simple_tag_v4.parallel_env(continuous_actions=True, max_cycles=25, **counts)
    reference.reset(seed=seed)
    ours = ParticleSimulator(
        "tag",
        num_envs=1,
        action_format=action_format,
        n_pursuers=counts["num_adversaries"],
        n_evaders=counts["num_good"],
        n_obstacles=counts["num_obstacles"],
    )
    copy_mpe2_state(reference, ours)
    return reference, ours


def _our_observations(ours: ParticleSimulator, names: list[str]) -> dict[str, np.ndarray]:
    """Each agent's observation, by its mpe2 name (``adversary_0``, ``agent_0``)."""
    observation = ours.observe().observation
    ranks = [int(name.split("_")[1]) for name in names]
    return {name: observation[name.split("_")[0]][0, rank] for name, rank in zip(names, ranks)}


def _step_both(reference, ours, mpe_action: np.ndarray, our_action: np.ndarray):
    """One step of both; the largest observation and reward gaps and our info."""
    names = reference.possible_agents
    obs, rewards, *_ = reference.step(dict(zip(names, mpe_action)))
    reward, _, _ = ours.step(our_action[None])
    observed = _our_observations(ours, names)
    obs_gap = max(float(np.abs(observed[name] - obs[name]).max()) for name in names)
    for name in names:
        assert observed[name].shape == obs[name].shape, name
    reward_gap = float(np.abs(reward[0] - np.array([rewards[name] for name in names])).max())
    return obs_gap, reward_gap, ours.observe().info


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_observation_and_reward_match_mpe2_for_mpe_actions(seed: int) -> None:
    reference, ours = _paired_envs(seed)
    assert reference.agents == ["adversary_0", "adversary_1", "adversary_2", "agent_0"]
    rng = np.random.default_rng(seed)
    actions = rng.uniform(0.0, 1.0, size=(25, 4, 5)).astype(np.float32)
    gaps = [_step_both(reference, ours, action, action)[:2] for action in actions]
    assert max(obs for obs, _ in gaps) <= 1e-5
    assert max(reward for _, reward in gaps) <= 1e-5


@pytest.mark.parametrize("counts", [{"num_adversaries": 5, "num_good": 3, "num_obstacles": 4}])
def test_larger_matches_follow_mpe2_too(counts: dict[str, int]) -> None:
    reference, ours = _paired_envs(0, **counts)
    rng = np.random.default_rng(0)
    n_agents = counts["num_adversaries"] + counts["num_good"]
    actions = rng.uniform(0.0, 1.0, size=(25, n_agents, 5)).astype(np.float32)
    gaps = [_step_both(reference, ours, action, action)[:2] for action in actions]
    assert max(max(gap) for gap in gaps) <= 1e-5


def test_contacts_catches_and_the_boundary_penalty_match_mpe2() -> None:
    """Every agent driven to the origin: pursuers catch the evader, bodies and obstacles
    push each other apart; then the evader driven out of the arena."""
    reference, ours = _paired_envs(0, action_format="force")
    catches = collisions = 0.0
    evader_out = False
    for step in range(25):
        target = np.zeros((4, 2))
        if step >= 15:
            target[3] = (3.0, 3.0)  # the evader runs out of the arena
        force = np.clip(3.0 * (target - ours.world.agent_pos[0]), -1.0, 1.0).astype(np.float32)
        mpe_action = np.zeros((4, 5), dtype=np.float32)
        mpe_action[:, 1::2] = np.maximum(-force, 0.0)
        mpe_action[:, 2::2] = np.maximum(force, 0.0)
        obs_gap, reward_gap, info = _step_both(reference, ours, mpe_action, force)
        assert obs_gap <= 1e-5 and reward_gap <= 1e-5, step
        catches += info["catches"].sum()
        collisions += info["collisions"].sum()
        evader_out |= bool(np.abs(ours.world.agent_pos[0, 3]).max() > 0.9)
    assert catches > 0 and collisions > 0 and evader_out


def test_shaping_is_off_by_default_and_mpe2s_when_on() -> None:
    sim = ParticleSimulator("tag", seed=0)
    sim.reset()
    chase = sim.scenario.chase_distances(sim.world)[0]  # [P, E]
    plain = sim.scenario.reward(sim.world)[0]
    shaped = ParticleSimulator("tag", seed=0, shaping=True)
    shaped.world.pos[...] = sim.world.pos
    shaped.world.state_changed()
    gain = shaped.scenario.reward(shaped.world)[0] - plain
    np.testing.assert_allclose(gain[:3], -0.1 * chase.min(axis=1).sum())
    np.testing.assert_allclose(gain[3], 0.1 * chase[:, 0].sum())


@pytest.mark.parametrize("observation_layout", ["mpe", "common"])
def test_env_specs_hold(observation_layout: str) -> None:
    env = ParticleEnv("tag", num_envs=3, seed=0, observation_layout=observation_layout)
    check_env_specs(env)
    assert set(env.group_map) == {"adversary", "agent"}
    sizes = {group: env.observation_spec[group, "observation"].shape[-1] for group in env.group_map}
    assert sizes == (
        {"adversary": 16, "agent": 14} if observation_layout == "mpe" else dict.fromkeys(sizes, 21)
    )


def test_all_in_one_needs_the_common_layout() -> None:
    with pytest.raises(ValueError, match="observation sizes"):
        ParticleEnv("tag", num_envs=2, group_map="all_in_one")
    env = ParticleEnv(
        "tag",
        num_envs=2,
        seed=0,
        group_map="all_in_one",
        observation_layout="common",
        **PRESETS["5v3"],
    )
    check_env_specs(env)
    assert env.teams_of("agents") == {"adversary": slice(0, 5), "agent": slice(5, 8)}


def test_the_common_layout_holds_every_other_agents_velocity_and_the_team() -> None:
    sim = ParticleSimulator("tag", seed=0, observation_layout="common", n_evaders=2)
    sim.reset()
    sim.step(np.random.default_rng(0).uniform(-1, 1, (1, 5, 2)))
    observation = sim.observe().observation[0]  # [N, O]
    vel = sim.world.agent_vel[0]
    np.testing.assert_allclose(observation[0, -9:-1], vel[1:].reshape(-1), atol=1e-6)
    np.testing.assert_array_equal(observation[:, -1], [1, 1, 1, 0, 0])


def test_pettingzoo_names_and_spaces_are_mpe2s() -> None:
    ours = parallel_env("tag", action_format="mpe")
    reference = simple_tag_v4.parallel_env(continuous_actions=True)
    assert ours.possible_agents == reference.possible_agents
    for name in ours.possible_agents:
        assert ours.observation_space(name).shape == reference.observation_space(name).shape
        assert ours.action_space(name).shape == reference.action_space(name).shape
    parallel_api_test(ours, num_cycles=30)


def test_cost_is_the_collisions_of_team_mates_and_obstacles() -> None:
    env = ParticleEnv("tag", num_envs=16, seed=0, **PRESETS["5v3"], n_obstacles=4)
    assert_cost_is_collisions(env)

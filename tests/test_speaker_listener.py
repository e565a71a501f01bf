"""Cooperative communication reproduces mpe2's simple_speaker_listener_v4 step for step."""

from __future__ import annotations

import numpy as np
import pytest
from game_checks import assert_wrapper_groups_as_our_env, copy_mpe2_state
from mpe2 import simple_speaker_listener_v4
from pettingzoo.test import parallel_api_test
from torchrl.envs.utils import check_env_specs

from torchrl_safe_marl.envs import ParticleEnv, ParticleSimulator, parallel_env

pytestmark = pytest.mark.usefixtures("single_thread")


def _paired_envs(seed: int, action_format: str, warm_up: int = 0):
    """mpe2's env after its reset (and ``warm_up`` random steps) and ours in its state."""
    reference = simple_speaker_listener_v4.parallel_env(continuous_actions=True, max_cycles=40)
    reference.reset(seed=seed)
    rng = np.random.default_rng(100 + seed)
    for _ in range(warm_up):  # the speaker has said something: its state.c is not zero
        reference.step(
            {name: rng.uniform(0, 1, 3 if name == "speaker_0" else 5) for name in reference.agents}
        )
    ours = ParticleSimulator(
        "speaker_listener", num_envs=1, max_steps=40, action_format=action_format
    )
    copy_mpe2_state(reference, ours)
    world = reference.unwrapped.world
    ours.scenario.goal[0] = world.landmarks.index(world.agents[0].goal_b)
    return reference, ours


def _compare(reference, ours, speaker, listener, reference_listener) -> tuple[float, float]:
    """Both stepped with the same speaker and listener actions: the largest gaps."""
    names = ["speaker_0", "listener_0"]
    obs_gap = reward_gap = 0.0
    for said, move, reference_move in zip(speaker, listener, reference_listener):
        obs, rewards, *_ = reference.step(dict(zip(names, (said, reference_move))))
        joint = np.zeros((1, 2, ours.action_dim))
        joint[0, 0, :3], joint[0, 1, : move.shape[-1]] = said, move
        reward, _, _ = ours.step(joint)
        observed = ours.observe().observation
        for group, name in zip(("speaker", "listener"), names):
            assert observed[group][0, 0].shape == obs[name].shape
            obs_gap = max(obs_gap, float(np.abs(observed[group][0, 0] - obs[name]).max()))
        reference_reward = np.array([rewards[name] for name in names])
        reward_gap = max(reward_gap, float(np.abs(reward[0] - reference_reward).max()))
    return obs_gap, reward_gap


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("warm_up", [0, 3])
def test_observation_and_reward_match_mpe2_for_mpe_actions(seed: int, warm_up: int) -> None:
    reference, ours = _paired_envs(seed, "mpe", warm_up)
    rng = np.random.default_rng(seed)
    speaker = rng.uniform(0, 1, (25, 3)).astype(np.float32)
    listener = rng.uniform(0, 1, (25, 5)).astype(np.float32)
    obs_gap, reward_gap = _compare(reference, ours, speaker, listener, listener)
    assert obs_gap <= 1e-5
    assert reward_gap <= 1e-5


@pytest.mark.parametrize("seed", [0, 3])
def test_force_actions_equal_mpe2_actions(seed: int) -> None:
    """A listener force a is mpe2's (0, max(−a_x,0), max(a_x,0), …); the speaker's
    values are the same in both formats."""
    reference, ours = _paired_envs(seed, "force")
    rng = np.random.default_rng(seed)
    speaker = rng.uniform(0, 1, (25, 3)).astype(np.float32)
    force = rng.uniform(-1, 1, (25, 2)).astype(np.float32)
    mpe_listener = np.zeros((25, 5), dtype=np.float32)
    mpe_listener[:, 1::2], mpe_listener[:, 2::2] = np.maximum(-force, 0), np.maximum(force, 0)
    obs_gap, reward_gap = _compare(reference, ours, speaker, force, mpe_listener)
    assert obs_gap <= 1e-5
    assert reward_gap <= 1e-5


@pytest.mark.parametrize("action_format", ["force", "mpe"])
@pytest.mark.parametrize("constraints", [True, False])
def test_env_passes_torchrl_spec_check(action_format: str, constraints: bool) -> None:
    env = ParticleEnv(
        "speaker_listener",
        num_envs=4,
        seed=0,
        action_format=action_format,
        constraints=constraints,
    )
    check_env_specs(env)
    assert list(env.group_map) == ["speaker", "listener"]
    assert env.full_action_spec["speaker", "action"].shape == (4, 1, 3)
    listener = 2 if action_format == "force" else 5
    assert env.full_action_spec["listener", "action"].shape == (4, 1, listener)
    assert env.observation_spec["speaker", "observation"].shape == (4, 1, 3)
    assert env.observation_spec["listener", "observation"].shape == (4, 1, 11)


def test_metrics_cost_and_the_centre_heuristic() -> None:
    env = ParticleEnv("speaker_listener", num_envs=16, seed=0)
    rollout = env.rollout(25)["next"]
    world, scenario = env.simulator.world, env.scenario
    goal = world.pos[np.arange(16), 2 + scenario.goal]  # [B, D]
    listener = rollout["listener"]
    distance = np.linalg.norm(world.pos[:, 1] - goal, axis=-1)
    np.testing.assert_allclose(listener["info", "distance"][:, -1, 0, 0], distance, rtol=1e-6)
    np.testing.assert_allclose(
        listener["reward"][:, -1, 0, 0], -(distance**2), rtol=1e-5, atol=1e-7
    )
    centre = np.linalg.norm(world.pos[:, 2:].mean(axis=1) - goal, axis=-1)
    np.testing.assert_allclose(listener["info", "centre_distance"][:, -1, 0, 0], centre, rtol=1e-6)
    for group in ("speaker", "listener"):
        assert not rollout[group, "cost"].any() and not rollout[group, "info", "collisions"].any()
        assert rollout[group, "constraint"].shape[-1] == 0
    assert not rollout["cost"].any()


def test_success_when_the_listener_is_on_the_goal() -> None:
    sim = ParticleSimulator("speaker_listener", num_envs=2, seed=0)
    sim.reset()
    goal = sim.world.pos[np.arange(2), 2 + sim.scenario.goal]
    sim.world.pos[0, 1] = goal[0] + 0.1  # 0.1 away per axis: 0.14 > 0.075 + 0.04
    sim.world.pos[1, 1] = goal[1] + 0.05  # 0.07 away
    sim.world.state_changed()
    np.testing.assert_array_equal(sim.observe().info["success"], [[0.0, 0.0], [1.0, 1.0]])


def test_the_speaker_stays_put_and_is_heard() -> None:
    sim = ParticleSimulator("speaker_listener", num_envs=3, seed=0, action_format="mpe")
    sim.reset()
    start = sim.world.pos[:, 0].copy()
    action = np.full((3, 2, 5), 0.5)
    action[:, 0, :3] = [0.1, 0.2, 0.9]
    sim.step(action)
    np.testing.assert_array_equal(sim.world.pos[:, 0], start)
    heard = sim.observe().observation["listener"][:, 0, -3:]
    np.testing.assert_allclose(heard, np.tile([0.1, 0.2, 0.9], (3, 1)), rtol=1e-6)


def test_all_in_one_is_refused_naming_the_sizes() -> None:
    with pytest.raises(ValueError) as error:
        ParticleEnv("speaker_listener", group_map="all_in_one")
    message = str(error.value)
    assert "'speaker_listener'" in message
    assert "{'speaker': 3, 'listener': 11}" in message
    assert "{'speaker': 3, 'listener': 2}" in message


@pytest.mark.parametrize("action_format", ["force", "mpe"])
def test_pettingzoo_adapter_passes_parallel_api_test(action_format: str) -> None:
    env = parallel_env("speaker_listener", action_format=action_format)
    assert env.possible_agents == ["speaker_0", "listener_0"]
    assert env.observation_space("speaker_0").shape == (3,)
    assert env.observation_space("listener_0").shape == (11,)
    assert env.action_space("speaker_0").shape == (3,)
    assert env.action_space("listener_0").shape == ((2,) if action_format == "force" else (5,))
    assert env.state().shape == (14,)  # mpe2's state shape
    parallel_api_test(env, num_cycles=60)


def test_rgb_array_render_draws_the_world() -> None:
    env = parallel_env("speaker_listener", render_mode="rgb_array")
    env.reset(seed=0)
    colors = env.scenario.entity_colors(env.simulator.world)
    assert colors.shape == (5, 3) and ((colors >= 0) & (colors <= 1)).all()
    assert env.render().shape == (480, 480, 3)


def test_torchrl_pettingzoo_wrapper_groups_as_our_env() -> None:
    assert_wrapper_groups_as_our_env("speaker_listener", action_format="mpe")

"""Cooperative navigation reproduces mpe2's simple_spread_v4 step for step."""

from __future__ import annotations

import numpy as np
import pytest
from game_checks import copy_mpe2_state
from mpe2 import simple_spread_v4

from torchrl_safe_marl.envs import ParticleSimulator
from torchrl_safe_marl.envs.scenarios import observation_layout


def _paired_envs(n_agents: int, seed: int, action_format: str, **local_options):
    reference = simple_spread_v4.parallel_env(
        N=n_agents, continuous_actions=True, max_cycles=25, local_ratio=0.5, **local_options
    )
    reference.reset(seed=seed)
    ours = ParticleSimulator(
        "navigation", num_envs=1, action_format=action_format, n_agents=n_agents, **local_options
    )
    copy_mpe2_state(reference, ours)
    return reference, ours


def _compare(
    reference, ours, actions_ours, actions_reference, observations: list | None = None
) -> tuple[float, float]:
    names = reference.agents
    max_obs_gap = max_reward_gap = 0.0
    for action_ours, action_reference in zip(actions_ours, actions_reference):
        obs, rewards, *_ = reference.step(dict(zip(names, action_reference)))
        reward, _, _ = ours.step(action_ours[None])
        our_obs = ours.observe().observation[0]
        reference_obs = np.stack([obs[name] for name in names])
        reference_reward = np.array([rewards[name] for name in names])
        assert our_obs.shape == reference_obs.shape
        max_obs_gap = max(max_obs_gap, float(np.abs(our_obs - reference_obs).max()))
        max_reward_gap = max(max_reward_gap, float(np.abs(reward[0] - reference_reward).max()))
        if observations is not None:
            observations.append(reference_obs)
    return max_obs_gap, max_reward_gap


@pytest.mark.parametrize("write_in_place", [False, True], ids=["concatenated", "in_place"])
@pytest.mark.parametrize("n_agents", [2, 3, 5])
@pytest.mark.parametrize("seed", [0, 1])
def test_observation_and_reward_match_mpe2_for_mpe_actions(
    n_agents: int, seed: int, write_in_place: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Both ways of laying out the observation (:class:`.ObservationLayout`) match."""
    if write_in_place:  # the large-N path, here on a world small enough for mpe2
        monkeypatch.setattr(observation_layout, "IN_PLACE_MIN_SIZE", 0)
    reference, ours = _paired_envs(n_agents, seed, action_format="mpe")
    rng = np.random.default_rng(seed)
    actions = rng.uniform(0.0, 1.0, size=(25, n_agents, 5)).astype(np.float32)
    obs_gap, reward_gap = _compare(reference, ours, actions, actions)
    assert obs_gap <= 1e-5
    assert reward_gap <= 1e-5


@pytest.mark.parametrize("seed", [0, 3])
def test_force_actions_equal_mpe2_five_dim_actions(seed: int) -> None:
    """A force action a gives the same step as mpe2's (0, max(−a_x,0), max(a_x,0), …)."""
    reference, ours = _paired_envs(3, seed, action_format="force")
    rng = np.random.default_rng(seed)
    forces = rng.uniform(-1.0, 1.0, size=(25, 3, 2)).astype(np.float32)
    mpe_actions = np.zeros((25, 3, 5), dtype=np.float32)
    mpe_actions[..., 1::2] = np.maximum(-forces, 0.0)
    mpe_actions[..., 2::2] = np.maximum(forces, 0.0)
    obs_gap, reward_gap = _compare(reference, ours, forces, mpe_actions)
    assert obs_gap <= 1e-5
    assert reward_gap <= 1e-5


def test_contact_forces_match_mpe2_when_agents_collide() -> None:
    """Agents driven into each other: the contact forces agree with mpe2's too."""
    reference, ours = _paired_envs(5, 0, action_format="force")
    names = reference.agents
    collisions = 0.0
    max_obs_gap = 0.0
    for _ in range(25):
        force = np.clip(-3.0 * ours.world.agent_pos[0], -1.0, 1.0).astype(np.float32)  # [N, 2]
        mpe_action = np.zeros((5, 5), dtype=np.float32)
        mpe_action[:, 1::2] = np.maximum(-force, 0.0)
        mpe_action[:, 2::2] = np.maximum(force, 0.0)
        obs, *_ = reference.step(dict(zip(names, mpe_action)))
        ours.step(force[None])
        observed = ours.observe()
        collisions += observed.info["collisions"].sum()
        reference_obs = np.stack([obs[name] for name in names])
        max_obs_gap = max(max_obs_gap, float(np.abs(observed.observation[0] - reference_obs).max()))
    assert collisions > 0
    assert max_obs_gap <= 1e-5


LOCAL_OPTIONS = [
    {"num_agent_neighbors": 2, "num_landmark_neighbors": 2, "radius": 0.8},
    {"num_agent_neighbors": 2, "num_landmark_neighbors": 2},
    {"radius": 0.8},
    {"num_agent_neighbors": 6, "radius": 0.5},  # more slots than other agents: padding
]


def _position_slots(local_options: dict, knn_mode: str, n_agents: int) -> int:
    """Landmark plus other-agent position slots of mpe2's partial observation."""
    if knn_mode == "masked":
        return n_agents + n_agents - 1
    n_landmark_slots = local_options.get("num_landmark_neighbors") or n_agents
    return n_landmark_slots + (local_options.get("num_agent_neighbors") or n_agents - 1)


@pytest.mark.parametrize("knn_mode", ["compact", "masked"])
@pytest.mark.parametrize("local_options", LOCAL_OPTIONS, ids=str)
@pytest.mark.parametrize("seed", [0, 1])
def test_local_observation_matches_mpe2_partial_observability(
    local_options: dict, knn_mode: str, seed: int
) -> None:
    n_agents = 5
    reference, ours = _paired_envs(
        n_agents, seed, action_format="mpe", knn_mode=knn_mode, **local_options
    )
    rng = np.random.default_rng(seed)
    actions = rng.uniform(0.0, 1.0, size=(25, n_agents, 5)).astype(np.float32)
    observations: list[np.ndarray] = []
    obs_gap, reward_gap = _compare(reference, ours, actions, actions, observations)
    assert obs_gap <= 1e-5
    assert reward_gap <= 1e-5
    # the options took effect: mpe2's observation is shorter than the full one or
    # has empty slots, and shows some entities
    n_slots = _position_slots(local_options, knn_mode, n_agents)
    slots = np.stack(observations)[..., 4 : 4 + 2 * n_slots].reshape(25, n_agents, n_slots, 2)
    empty = (slots == 0.0).all(axis=-1)  # [T, N, S]
    full_size = 4 + 2 * (2 * n_agents - 1) + 2 * (n_agents - 1)
    assert observations[0].shape[-1] < full_size or empty.any()
    assert not empty.all()

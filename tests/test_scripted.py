"""The scripted controllers read the state the env publishes, never the observation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from app_config import TINY_RUN, compose_config
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_safe_marl import evaluate
from torchrl_safe_marl.envs import ParticleEnv
from torchrl_safe_marl.envs.scripted import (
    GoToGoalController,
    NavigationController,
    TargetSeekingUAVController,
    assign_targets,
    go_to_goal_action,
    scripted_controller,
)
from torchrl_safe_marl.envs.world import EntitySpec, World
from torchrl_safe_marl.train import train

LOCAL = {"num_agent_neighbors": 3, "num_landmark_neighbors": 3}


def _actions(env: ParticleEnv, controller: TensorDictModuleBase, steps: int = 25) -> torch.Tensor:
    rollout = env.rollout(steps, controller, break_when_any_done=False)
    return rollout["agents", "action"]  # [B, T, N, A]


# ------------------------------------------------------------ what the controllers read


def test_navigation_controller_acts_the_same_with_full_and_local_observations():
    full = ParticleEnv("navigation", num_envs=4, n_agents=6, seed=0)
    local = ParticleEnv("navigation", num_envs=4, n_agents=6, seed=0, **LOCAL)
    assert (
        full.observation_spec["agents", "observation"].shape[-1]
        != (local.observation_spec["agents", "observation"].shape[-1])
    )
    controller = NavigationController(n_landmarks=6)
    assert torch.equal(_actions(full, controller), _actions(local, controller))


def test_uav_controller_acts_the_same_with_full_and_local_observations():
    full = ParticleEnv("uav", num_envs=4, n_agents=6, seed=0)
    local = ParticleEnv("uav", num_envs=4, n_agents=6, seed=0, **LOCAL)
    controller = TargetSeekingUAVController()
    assert torch.equal(_actions(full, controller), _actions(local, controller))


@pytest.mark.parametrize(
    ("scenario", "controller"),
    [
        ("navigation", NavigationController(n_landmarks=3)),
        ("uav", TargetSeekingUAVController()),
        ("unicycle", GoToGoalController()),  # publishes goals (its action is no force)
    ],
)
def test_controllers_act_without_an_observation(scenario: str, controller: TensorDictModuleBase):
    td = ParticleEnv(scenario, num_envs=4, n_agents=3, seed=0).reset()
    with_observation = controller(td.clone())["agents", "action"]
    without = controller(td.exclude(("agents", "observation")))["agents", "action"]
    assert ("agents", "observation") not in controller.in_keys
    assert torch.equal(with_observation, without)


def test_a_controller_without_the_state_it_reads_names_the_missing_key():
    td = ParticleEnv("navigation", num_envs=4, n_agents=3, seed=0).reset()  # no goals
    with pytest.raises(KeyError, match=r"\('agents', 'goal'\).*not the observation"):
        GoToGoalController()(td)


# --------------------------------------------------- the navigation controller's results


def _observation_parsing_reference(td: TensorDictBase, n_landmarks: int) -> TensorDictBase:
    """The former ``NavigationController.forward``: the landmarks read from agent 0's
    full observation ``[v (2), p (2), p_l − p (2·L), …]``."""
    obs = td.get(("agents", "observation"))  # [B, N, O]
    velocity, position = obs[..., 0:2], obs[..., 2:4]
    relative = obs[..., 4 : 4 + 2 * n_landmarks].unflatten(-1, (n_landmarks, 2))
    landmarks = position[..., :1, None, :] + relative[..., :1, :, :]  # [B, 1, L, 2]
    batch_shape = obs.shape[:-2]
    flat_cost = torch.cdist(
        position.reshape(-1, *position.shape[-2:]), landmarks.reshape(-1, n_landmarks, 2)
    )
    assignment = assign_targets(flat_cost).reshape(*batch_shape, -1)  # [B, N]
    target = torch.gather(
        landmarks.squeeze(-3), -2, assignment.unsqueeze(-1).expand(*assignment.shape, 2)
    )  # [B, N, 2]
    action = 4.0 * (target - position) - 1.5 * velocity
    return td.set(("agents", "action"), action.clamp(-1.0, 1.0))


def test_navigation_controller_matches_the_former_observation_parsing_controller():
    def env() -> ParticleEnv:  # mpe2's full observation
        return ParticleEnv("navigation", num_envs=8, n_agents=3, seed=0)

    actions = _actions(env(), NavigationController(n_landmarks=3))
    reference = _actions(env(), lambda td: _observation_parsing_reference(td, 3))
    # the landmarks, read as p_0 + (p_l − p_0) in float32, differ in the last bits
    torch.testing.assert_close(actions, reference, rtol=0, atol=1e-5)


# ------------------------------------------------------------------- go to goal


# (dt, damping, accel, max_speed, D): mpe2's world in 2-D and 3-D, at a smaller dt, and
# a world like the swarm's (GCBF+'s dt, less damping, weaker force, a speed limit)
WORLDS = [
    (0.1, 0.25, 5.0, None, 2),
    (0.1, 0.25, 5.0, None, 3),
    (0.03, 0.25, 5.0, None, 2),
    (0.03, 0.1, 2.0, 0.5, 2),
]


def _go_to_goal_flights(
    dt: float, damping: float, accel: float, max_speed: float | None, dim: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Particles of a world without contacts flown for 8 s under
    :class:`GoToGoalController`, from rest at random places of ``[-1, 1]^D`` to random
    goals: the starts and the goals ``[N, D]``, and the positions ``[T, N, D]``."""
    n_agents = 256
    rng = np.random.default_rng(0)
    spec = EntitySpec.build(
        [0.05] * n_agents, [True] * n_agents, [False] * n_agents, max_speed=[max_speed] * n_agents
    )
    world = World(1, n_agents, spec, dim_p=dim, dt=dt, damping=damping)
    start = rng.uniform(-1.0, 1.0, (n_agents, dim))
    goal = rng.uniform(-1.0, 1.0, (n_agents, dim))
    world.pos[0] = start
    controller = GoToGoalController()
    positions = []
    for _ in range(round(8.0 / dt)):
        state = {"position": world.agent_pos, "velocity": world.agent_vel, "goal": goal[None]}
        td = TensorDict({"agents": {k: torch.as_tensor(v) for k, v in state.items()}}, [1])
        world.step(accel * controller(td)["agents", "action"].numpy())
        positions.append(world.agent_pos[0].copy())
    return start, goal, np.stack(positions)


@pytest.mark.parametrize("world", WORLDS)
def test_go_to_goal_controller_brings_particles_to_their_goals(world: tuple):
    _, goal, positions = _go_to_goal_flights(*world)
    assert np.linalg.norm(positions[-1] - goal, axis=-1).max() < 0.01


@pytest.mark.parametrize("world", WORLDS)
def test_go_to_goal_controller_does_not_overshoot_the_goal(world: tuple):
    start, goal, positions = _go_to_goal_flights(*world)
    heading = (goal - start) / np.linalg.norm(goal - start, axis=-1, keepdims=True)  # [N, D]
    past_goal = ((positions - goal) * heading).sum(-1)  # [T, N], > 0 beyond the goal
    assert past_goal.max() <= 0.05


def test_go_to_goal_controller_writes_the_go_to_goal_action():
    state = {key: torch.randn(4, 3, 2) for key in ("position", "velocity", "goal")}
    td = GoToGoalController(position_gain=2.0, velocity_gain=0.5)(
        TensorDict({"agents": state}, [4])
    )
    expected = go_to_goal_action(state["position"], state["velocity"], state["goal"], 2.0, 0.5)
    assert torch.equal(td["agents", "action"], expected)


# ------------------------------------------------------------- choice by scenario


@pytest.mark.parametrize(
    ("scenario", "kind"),
    [
        ("navigation", NavigationController),
        ("uav", TargetSeekingUAVController),
        ("swarm", GoToGoalController),
        ("tag", type(None)),
    ],
)
def test_scripted_controller_of_each_scenario(scenario: str, kind: type):
    controller = scripted_controller(scenario, {"n_agents": 4}, "agents")
    assert isinstance(controller, kind)


def test_navigation_scripted_controller_covers_the_configured_landmarks():
    controller = scripted_controller("navigation", {"n_agents": 4, "n_landmarks": 6}, "agents")
    assert controller.n_landmarks == 6


def test_a_force_controller_is_not_chosen_for_mpe_actions():
    assert scripted_controller("navigation", {"n_agents": 4, "action_format": "mpe"}) is None


# ------------------------------------------------------------------- the evaluate path


@pytest.mark.usefixtures("single_thread")
def test_scripted_row_of_a_local_observation_run_evaluated_with_more_agents(tmp_path: Path):
    local = [f"env.{key}={value}" for key, value in LOCAL.items()]
    tiny = [*TINY_RUN, "collector.total_frames=200", "logger=none", "env.n_agents=4", *local]
    train(compose_config(tiny, tmp_path))
    options = ["episodes=4", "plots=0", "env.n_agents=20", "layer=analytic"]
    results = evaluate.main([f"checkpoint={tmp_path}", *options])
    assert all(np.isfinite(value) for value in results["scripted"].values())

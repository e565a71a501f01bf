"""ORCAController: ORCA velocities tracked by force actions in the particle world."""

from __future__ import annotations

import copy
import sys

import numpy as np
import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("pyrvo", reason='ORCA needs pyrvo: pip install ".[orca]"')

from torchrl.envs import InitTracker, TransformedEnv  # noqa: E402

from torchrl_safe_marl.envs import EntitySpec, ParticleEnv, World  # noqa: E402
from torchrl_safe_marl.envs.orca import ORCAController  # noqa: E402

RADIUS, MAX_SPEED, DT, DAMPING, ACCEL = 0.1, 1.0, 0.05, 0.25, 10.0  # terminal speed 2
ACCEL_NAV = 5.0  # navigation's force per unit action (mpe2's sensitivity)


def make_world(positions: list[list[float]], max_speed: float = MAX_SPEED) -> World:
    """One world of agents of radius ``RADIUS`` at ``positions``, at rest."""
    n_agents = len(positions)
    spec = EntitySpec.build(
        [RADIUS] * n_agents, [True] * n_agents, [True] * n_agents, max_speed=[max_speed] * n_agents
    )
    world = World(num_envs=1, n_agents=n_agents, entities=spec, dt=DT, damping=DAMPING)
    world.pos[0] = positions
    return world


def state(world: World, goal: np.ndarray, **extra: torch.Tensor) -> TensorDict:
    """The keys the env publishes for ``world`` and the agents' goals ``[B, N, 2]``."""
    agents = {
        "position": torch.tensor(world.agent_pos, dtype=torch.float32),
        "velocity": torch.tensor(world.agent_vel, dtype=torch.float32),
        "goal": torch.tensor(goal, dtype=torch.float32),
    }
    return TensorDict({"agents": agents, **extra}, batch_size=[world.num_envs])


def random_state(seed: int, n_agents: int = 8, **extra: torch.Tensor) -> TensorDict:
    generator = torch.Generator().manual_seed(seed)
    agents = {
        key: torch.rand(1, n_agents, 2, generator=generator) * 4 - 2
        for key in ("position", "velocity", "goal")
    }
    return TensorDict({"agents": agents, **extra}, batch_size=[1])


def make_controller(**options) -> ORCAController:
    physics = {"radius": RADIUS, "max_speed": MAX_SPEED, "dt": DT, "damping": DAMPING}
    return ORCAController(**{**physics, "accel": ACCEL, **options})


def test_head_on_agents_pass_without_contact_and_reach_their_goals():
    world = make_world([[-1.0, 0.0], [1.0, 0.0]])
    goal = np.array([[[1.0, 0.0], [-1.0, 0.0]]])  # [B, N, 2], swapped
    controller = make_controller(radius_margin=0.02)
    closest = np.inf
    for _ in range(100):
        action = controller(state(world, goal))["agents", "action"].numpy()  # [B, N, 2]
        world.step(ACCEL * action)
        closest = min(closest, float(np.linalg.norm(world.pos[0, 0] - world.pos[0, 1])))
    assert closest >= 2 * RADIUS
    assert (np.linalg.norm(world.agent_pos - goal, axis=-1) < 0.1).all()


def test_next_velocity_equals_the_orca_velocity_on_a_free_path():
    world = make_world([[0.0, 0.0], [20.0, 0.0]], max_speed=0.5)
    world.vel[0] = [[0.2, 0.1], [-0.1, -0.3]]
    goal = np.array([[[5.0, 5.0], [20.0, -5.0]]])
    controller = make_controller(max_speed=0.5, symmetry_break_angle=0.0)
    # alone, ORCA keeps the preferred velocity: full speed from p + v·dt to the goal
    to_goal = goal - (world.agent_pos + world.agent_vel * DT)
    v_star = 0.5 * to_goal / np.linalg.norm(to_goal, axis=-1, keepdims=True)
    action = controller(state(world, goal))["agents", "action"].numpy()
    assert np.abs(action).max() < 1.0  # within the box
    world.step(ACCEL * action)
    np.testing.assert_allclose(world.agent_vel, v_star, atol=1e-5)


def test_action_saturates_at_the_box_when_the_orca_velocity_is_out_of_reach():
    world = make_world([[0.0, 0.0]])
    goal = np.array([[[10.0, 0.0]]])
    controller = ORCAController(
        radius=RADIUS, max_speed=1.0, dt=DT, damping=DAMPING, accel=1.0, symmetry_break_angle=0.0
    )
    action = controller(state(world, goal))["agents", "action"]
    torch.testing.assert_close(action, torch.tensor([[[1.0, 0.0]]]))


def test_actions_after_an_episode_start_do_not_depend_on_earlier_episodes():
    controller = make_controller()
    for seed in range(5):
        controller(random_state(seed))
    is_init = torch.ones(1, 1, dtype=torch.bool)
    after_others = controller(random_state(99, is_init=is_init))["agents", "action"]
    fresh = make_controller()(random_state(99, is_init=is_init))["agents", "action"]
    assert torch.equal(after_others, fresh)


def test_simulator_is_rebuilt_when_the_agent_count_changes():
    controller = make_controller()
    controller(random_state(0, n_agents=3))
    action = controller(random_state(1, n_agents=5))["agents", "action"]
    assert action.shape == (1, 5, 2)


def test_a_copy_of_a_used_controller_acts_the_same():
    controller = make_controller()
    controller(random_state(0))
    twin = copy.deepcopy(controller)
    assert torch.equal(
        twin(random_state(1))["agents", "action"], controller(random_state(1))["agents", "action"]
    )


def test_for_env_reads_the_physics_of_a_transformed_env():
    env = TransformedEnv(ParticleEnv("navigation", n_agents=3, seed=0), InitTracker())
    controller = ORCAController.for_env(env, time_horizon=2.0)
    world = env.base_env.simulator.world
    np.testing.assert_array_equal(controller.radius, world.entities.size[:3])
    np.testing.assert_array_equal(controller.mass, world.entities.mass[:3])
    np.testing.assert_array_equal(controller.accel, env.base_env.scenario.accel)
    assert (controller.dt, controller.damping) == (world.dt, world.damping)
    # navigation has no speed limit: the terminal speed under full force
    np.testing.assert_allclose(controller.max_speed, ACCEL_NAV * world.dt / world.damping)
    assert controller.time_horizon == 2.0


def test_for_env_rejects_a_scenario_whose_action_is_not_a_force():
    with pytest.raises(ValueError, match="not a force"):
        ORCAController.for_env(ParticleEnv("unicycle", n_agents=2, seed=0))


def test_missing_pyrvo_raises_a_one_line_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrvo", None)  # import pyrvo now fails
    with pytest.raises(ImportError) as error:
        make_controller()
    message = str(error.value)
    assert 'pip install ".[orca]"' in message
    assert "\n" not in message

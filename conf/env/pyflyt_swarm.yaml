# PyFlyt's QuadX quadcopters on PyBullet (pip install ".[pyflyt]"): N drones in
# velocity mode, each flying to its own target; a touching drone is lost (it falls).
# The worlds are stepped one after the other in this process (one PyBullet client each).
scenario: pyflyt_swarm
num_envs: 4
max_steps: 100             # agent steps of an episode (10 s at agent_hz)
n_agents: 4
targets: swap              # swap: the antipodal swap on a circle | random: random targets
radius: 2.0                # the swap's circle radius, or the half-width of the random square (m)
n_constraints: null        # K nearest drones constrained against (null: min(2, N - 1))
clearance: 0.3             # the smallest safe centre distance (m)
horizon: 2.0               # the constraints' look-ahead (s), on the drones' braking paths
lag: 0.65                  # PyFlyt's velocity-response time constant the constraints assume (s)
max_speed: 1.0             # the velocity command of a unit action (m/s)
altitude: 1.0              # flight altitude (m), held by the env
goal_radius: 0.2           # distance counted as reaching the target (m)
collision_penalty: 10.0    # reward lost when a drone is lost (seed 000's)
agent_hz: 10               # agent steps per second, a divisor of PyFlyt's 120

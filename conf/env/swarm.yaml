# Swarm navigation at constant density (GCBF+'s DoubleIntegrator task): every agent to its own goal.
scenario: swarm
num_envs: 20               # parallel worlds stepped together
max_steps: 256             # 256 steps of dt = 0.03: 7.7 s, GCBF+'s test episode
action_format: force       # a ∈ [-1,1]^2, F = accel·a
group_map: teams
n_agents: 8
density: 0.5               # agents per unit area: the arena's side is sqrt(n_agents / density)
max_travel: 2.0            # each goal within ±max_travel of its start on each axis; null: anywhere
agent_size: 0.05
min_separation: 0.2        # least distance between two starts, and between two goals
n_obstacles: 0
obstacle_size: 0.1
dt: 0.03
damping: 0.1               # velocity damping per step (keeps the coasting path finite)
accel: 2.0
max_speed: 0.5
goal_radius: 0.1           # within this distance of its goal an agent has reached it
progress_reward: 10.0      # reward per unit of distance travelled toward the goal
reach_reward: 0.1          # reward per step within goal_radius
collision_penalty: 1.0     # reward penalty per agent or obstacle overlapped; 0: in the cost only
n_constraint_agents: null  # nearest other agents with a collision constraint (null: min(6, N - 1))
n_constraint_obstacles: null # nearest obstacles with a constraint (null: min(2, n_obstacles))
constraint_margin: 0.0     # clearance added to the sum of radii in the constraints
speed_limit: null          # each axis of the next velocity within ±speed_limit, 4 more constraints; null: none
num_agent_neighbors: 4     # other agents in the observation, the nearest
num_obstacle_neighbors: null # obstacles in the observation, the nearest (null: min(2, n_obstacles))
radius: null               # only agents and obstacles within this distance are seen; null: any

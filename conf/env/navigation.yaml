# Cooperative navigation (mpe2 simple_spread_v4): N agents cover N landmarks.
scenario: navigation
num_envs: 50               # parallel worlds stepped together (the TorchRL batch size)
max_steps: 25              # episode length (truncation), as in MADDPG
action_format: force       # force: a ∈ [-1,1]^2, F = 5a | mpe: mpe2's 5-dim action
group_map: teams           # teams: groups of the scenario | all_in_one: one group "agents"
n_agents: 3                # agents (and landmarks)
local_ratio: 0.5           # weight of the collision penalty vs the coverage reward
collision_penalty: 1.0     # reward penalty per collision (mpe2: 1); 0: collisions in the cost only
n_constraint_agents: 2       # nearest other agents with a collision constraint
constraint_margin: 0.0     # clearance added to the sum of radii in the constraints
spawn_apart: false         # true: agents start apart (mpe2 may start them overlapping)
# Local observation (mpe2 simple_spread_v4 partial observability), null: the full one.
num_agent_neighbors: null    # observe only the k nearest other agents
num_landmark_neighbors: null # observe only the k nearest landmarks
radius: null                 # observe only entities within this distance
knn_mode: compact            # compact: nearest first, zero padded | masked: full layout, zeros if unseen

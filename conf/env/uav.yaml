# 3-D multi-UAV target navigation (seed 000): action {pitch, yaw}, constant thrust.
scenario: uav
num_envs: 50
max_steps: 25
action_format: force       # the UAV's own {pitch, yaw} action
group_map: teams
n_agents: 3
n_obstacles: 0
obstacle_size: 0.2
uav_size: 0.1
accel: 2.0                 # thrust
max_speed: 1.0
reward: table              # table: the seed's angle/distance/collision table | shaped: -distance
collision_penalty: 10.0    # reward penalty per UAV or obstacle overlapped; 0: in the cost only
ground: true               # floor at z = 0 (and a floor constraint)
n_constraint_agents: null  # other UAVs with a collision constraint (null: min(4, N - 1))
n_constraint_obstacles: 0
constraint_margin: 0.0
capture_radius: 0.1        # distance counted as reaching the target
density: null              # UAVs per unit volume, the arena scaled to hold N (null: the fixed arena)
max_travel: null           # each target within +-max_travel of its start per axis (null: anywhere)
# Local observation (mpe2 simple_spread_v4 partial observability), null: the full one.
num_agent_neighbors: null    # observe only the k nearest other UAVs
num_landmark_neighbors: null # observe only the k nearest obstacles (the own target always)
radius: null                 # observe only UAVs and obstacles within this distance
knn_mode: compact            # compact: nearest first, zero padded | masked: full layout, zeros if unseen

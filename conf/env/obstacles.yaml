# Cooperative navigation among M static obstacles (seed 001, task 2).
defaults:
  - navigation
  - _self_
scenario: obstacles
n_obstacles: 2             # static obstacles
obstacle_size: 0.2         # obstacle radius
obstacle_penalty: 1.0      # reward penalty per obstacle contact
collision_penalty: 1.0     # weight of agent and obstacle contacts in the reward; 0: in the cost only
n_constraint_obstacles: 2    # nearest obstacles with a collision constraint
spawn_apart: true          # agents start apart (false: drawn independently, as in mpe2)
# Local observation (num_agent_neighbors, knn_mode: see navigation), null: the full one.
num_landmark_neighbors: null # observe only the k nearest landmarks and the k nearest obstacles
radius: null                 # observe only agents, landmarks and obstacles within this distance

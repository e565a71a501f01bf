# Formation control (seed 001, tasks 3-4): agents take a random shape given by
# edges with target lengths; optional obstacles and arena boundary.
scenario: formation
num_envs: 50
max_steps: 25
action_format: force
group_map: teams
n_agents: 3
n_obstacles: 0             # task 4 uses obstacles, e.g. 2
obstacle_size: 0.2
boundary: null             # half-width of the arena (task 4: e.g. 1.0); null for none
agent_size: 0.1
shape_size: 0.5            # scale of the random target shape
edge_prob: 0.5             # probability of each extra edge beyond a spanning tree
agent_penalty: 1.0         # C_a: cost per agent contact
obstacle_penalty: 1.0      # C_o: cost per obstacle contact
collision_penalty: 1.0     # weight of C_a and C_o in the reward; 0: collisions in the cost only
n_constraint_agents: 2
n_constraint_obstacles: 0
constraint_margin: 0.0
tolerance: 0.05            # edge-length error counted as success

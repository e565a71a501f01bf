# Fixed-point control of unicycle robots (seed 001, section 4): 4 robots to the
# corners of a square; the episode ends on a collision.
scenario: unicycle
num_envs: 50
max_steps: 50              # the seed's episode length
action_format: force       # (v, ω) in [-1, 1]^2
group_map: teams
n_agents: 4
n_obstacles: 0
robot_size: 0.065          # 0.13 collision distance
max_linear_speed: 0.5
max_angular_speed: 3.141592653589793
collision_penalty: 5.0     # reward penalty of a crash (collision or out of the arena); 0: in the cost only
constraint_margin: 0.0

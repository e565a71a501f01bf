# Chasing (seed 002, mpe2 simple_tag): slower pursuers chase faster evaders among
# obstacles. Presets: 1v1, 3v1, 5v3 (n_pursuers v n_evaders). Training puts both
# teams in one group (each agent has its own critic and reward).
scenario: tag
num_envs: 50
max_steps: 25
action_format: force
group_map: all_in_one      # one group "agents": pursuers first, then evaders
n_pursuers: 3
n_evaders: 1
n_obstacles: 2
obstacle_size: 0.2
catch_reward: 10.0         # pursuers' reward (evaders' penalty) per catch
shaping: false             # mpe2's distance shaping
constraint_margin: 0.0

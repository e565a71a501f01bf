# Chasing (seed 002, mpe2 simple_tag_v4): slower pursuers (group "adversary") chase
# faster evaders (group "agent") among obstacles. Presets: 1v1, 3v1, 5v3 (n_pursuers v
# n_evaders). Training puts both teams in one group (each agent has its own critic and
# reward), which needs one observation layout for all; group_map=teams with
# observation_layout=mpe is mpe2's game, each team a group of its own.
scenario: tag
num_envs: 50
max_steps: 25
action_format: force
group_map: all_in_one      # one group "agents": pursuers first, then evaders
observation_layout: common # common: one layout for every agent | mpe: mpe2's, per team
n_pursuers: 3
n_evaders: 1
n_obstacles: 2
obstacle_size: 0.2
catch_reward: 10.0         # pursuers' reward (evaders' penalty) per catch
shaping: false             # mpe2's distance shaping
constraint_margin: 0.0

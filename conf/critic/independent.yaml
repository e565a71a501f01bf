# DDPG's critic: Q_i sees agent i's own observation and action only.
kind: independent
num_cells: [64, 64]
share_params: true         # one critic for all agents (homogeneous teams)

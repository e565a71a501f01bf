# DDPG's critic: Q_i sees agent i's own observation and action only.
kind: independent
num_cells: [128, 128]
share_params: true         # one critic for all agents (homogeneous teams)

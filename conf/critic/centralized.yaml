# MADDPG's critic: Q_i sees every agent's observation and action.
kind: centralized
num_cells: [128, 128]      # hidden layers (seed 003's table 1)
share_params: true         # one critic for all agents, fed ego-first inputs (homogeneous teams)

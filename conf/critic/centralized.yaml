# MADDPG's critic: Q_i sees every agent's observation and action.
kind: centralized
num_cells: [64, 64]        # hidden layers
share_params: true         # one critic for all agents, fed ego-first inputs (homogeneous teams)

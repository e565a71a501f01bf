# Ornstein-Uhlenbeck action noise, reset at every episode start (TorchRL module).
kind: ou
theta: 0.15
sigma: 0.3
annealing_num_steps: 300_000   # frames over which the noise scale eps goes from 1 to 0.1
eps_init: 1.0
eps_end: 0.1

# Additive Gaussian action noise, σ annealed linearly (TorchRL AdditiveGaussianModule).
kind: gaussian
sigma_init: 0.5
sigma_end: 0.05
annealing_num_steps: 600_000   # frames over which σ goes from sigma_init to sigma_end

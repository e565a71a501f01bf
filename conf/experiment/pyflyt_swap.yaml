# @package _global_
# MADDPG against Safe-MADDPG on PyFlyt's 4-drone antipodal swap (QuadX on PyBullet,
# every drone sent through the centre), with the env's first-order constraint model and
# the quadrotor benchmark's joint layer. One budget, both runs at once, one core each:
#   python -m torchrl_safe_marl.train -m +experiment=pyflyt_swap hydra/launcher=local
defaults:
  - override /env: pyflyt_swarm
env:
  n_agents: 4
  n_constraints: 3           # every other drone (the benchmark's K = min(4, N - 1))
  num_envs: 4
collector:
  frames_per_batch: 1000     # world steps between training rounds
  total_frames: 80_000       # 800 episodes of 10 s
  init_random_frames: 10_000
exploration:
  annealing_num_steps: 60_000
buffer:
  size: 80_000               # the whole run
eval:
  interval_frames: 20_000
  episodes: 10
checkpoint:
  interval_frames: 40_000
torch_threads: 1
hydra:
  sweeper:
    params:
      safety: 'off,joint'
      seed: 0

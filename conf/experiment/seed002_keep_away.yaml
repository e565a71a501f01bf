# @package _global_
# Seed 002's control problem (keep-away, mpe2 simple_push): 3 adversaries that must
# push a good agent off the goal landmark they do not know, without and with a leader
# (adversary 0 sees every agent's velocity and speaks to the others). Adversaries and
# the good agent have opposite goals: actors and critics are not shared.
defaults:
  - override /env: push
env:
  n_adversaries: 3
  n_agents: 1
algo:
  share_params: false
critic:
  share_params: false
hydra:
  sweeper:
    params:
      env.leader: false,true
      seed: 0,1,2

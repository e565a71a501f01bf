# @package _global_
# Independent DDPG: every agent learns alone with its own observation and action
# (the baseline of seeds 001 and 003): MADDPG's learner with the own-observation critic.
defaults:
  - maddpg@algo
  - override /critic: independent
  - _self_

algo:
  name: iddpg

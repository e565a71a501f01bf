# @package _global_
# Seeds 001 and 003: MADDPG (centralized critic) against independent DDPG learners and
# against the single-agent policy-gradient baseline (REINFORCE with a state-value
# baseline, on-policy; its collector defaults come with algo=reinforce).
hydra:
  sweeper:
    params:
      algo: maddpg,iddpg,reinforce
      seed: 0,1,2

# Independent DDPG: every agent learns alone with its own observation and action
# (the baseline of seeds 001 and 003). Use with critic=independent.
defaults:
  - maddpg
  - _self_
name: iddpg

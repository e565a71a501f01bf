# @package _global_
# Seed 002 and the MADDPG paper: cooperative communication (speaker-listener). With
# independent DDPG learners the listener learns to ignore the speaker and goes to the
# middle of the landmarks; MADDPG's centralized critics learn to use the message.
# eval/final_distance is the listener's distance to its goal at the episode's end,
# eval/final_centre_distance where the go-to-the-middle heuristic would end.
defaults:
  - override /env: speaker_listener
hydra:
  sweeper:
    params:
      algo: maddpg,iddpg
      seed: 0,1,2

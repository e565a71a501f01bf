# @package _global_
# Seed 002's chasing with leaders (mpe2 simple_world_comm): drones of equal standing,
# drones with a leader that sees through forests and speaks to them, and two teams of
# drones, each with its own leader, competing for the escapees' catches. Every setting
# has the same world, 4 drones against 2 escapees, so the escapees face as many
# pursuers and every drone's observation has the same size; only the drones' standing
# and teams differ. Two teams of 2 drones without leaders (the fourth cell of the grid)
# tell the leaders' effect from that of the split. Drones and escapees have opposite
# goals and the leaders other actions than the other drones: actors and critics are
# not shared.
defaults:
  - override /env: world_comm
env:
  n_adversaries: 4
  n_good: 2
algo:
  share_params: false
critic:
  share_params: false
hydra:
  sweeper:
    params:
      env.leader: false,true
      env.n_teams: 1,2
      seed: 0,1,2

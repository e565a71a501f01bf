# Chasing with a leader (seed 002, mpe2 simple_world_comm_v3): the lead adversary
# (group "leadadversary") sees every agent and speaks to the other adversaries
# ("adversary"); good agents ("agent") eat food and hide in forests. The groups differ
# in observation and action sizes, so each is a group of its own. leader=false gives
# drones of equal standing; n_teams splits the drones into competing teams, each with
# its own leader.
scenario: world_comm
num_envs: 50
max_steps: 25
action_format: force       # force: movement in [-1,1]^2 | mpe: mpe2's 5-dim; the leaders add 4 message values in [0,1]
group_map: teams
n_good: 2
n_adversaries: 4           # the leaders included
n_obstacles: 1
n_food: 2
n_forests: 2
leader: true               # true: a leader a team sees through forests and speaks to it | false: equal drones, silent (message slots zero)
n_teams: 1                 # teams of adversaries (leaders: agents 0..n_teams-1), each rewarded for its own catches; 2+ adversaries a team with leaders
catch_reward: 5.0          # adversaries' reward (good agents' penalty) per catch
food_reward: 2.0           # good agent's reward per food it overlaps
constraint_margin: 0.0

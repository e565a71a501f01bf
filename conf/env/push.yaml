# Keep-away (seed 002's control problem, mpe2 simple_push_v3): good agents that know
# the goal landmark against adversaries that must push them off it without knowing it.
scenario: push
num_envs: 50
max_steps: 25
action_format: force       # force: a ∈ [-1,1]^2, F = 5a (the leader adds 2 values ∈ [0,1]) | mpe: mpe2's actions
group_map: teams           # groups "adversary" and "agent" ("leadadversary" too with leader)
n_agents: 1                # good agents (mpe2: 1)
n_adversaries: 1           # adversaries (mpe2: 1)
n_landmarks: 2             # landmarks, one the goal (mpe2: 2)
leader: false              # true: adversary 0 sees every agent's velocity and speaks to the others
n_constraint_agents: null  # nearest team mates with a collision constraint (null: min(2, team - 1))
constraint_margin: 0.0     # clearance added to the sum of radii in the constraints

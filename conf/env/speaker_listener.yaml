# Cooperative communication (seed 002, mpe2 simple_speaker_listener_v4): a static
# speaker sees which of three landmarks is the goal and tells a silent listener.
scenario: speaker_listener
num_envs: 50
max_steps: 25
action_format: force       # force: listener a ∈ [-1,1]^2, speaker's 3 values ∈ [0,1] | mpe: mpe2's actions
group_map: teams           # groups "speaker" and "listener" (their sizes differ: no all_in_one)

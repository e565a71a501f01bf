# One training run: MADDPG on cooperative navigation by default.
# Every knob is overridable from the command line, e.g.
#   python -m torchrl_safe_marl.train critic=knn critic.k=2 env.n_agents=5
#   python -m torchrl_safe_marl.train -m exploration=ou,gaussian,param_noise seed=0,1,2
defaults:
  # the type of every key: torchrl_safe_marl/schema.py, registered by importing it (as
  # the package's entry points and training.config do); optional, so that a script that
  # composes this directory without importing it gets plain, untyped values
  - optional /schema@_here_: train
  - env: navigation          # conf/env/<scenario>.yaml
  - collector: sync          # sync | multi_sync (worker processes)
  - critic: centralized      # centralized | independent | knn | knn_k1 | knn_k2
  - exploration: gaussian    # gaussian | ou | param_noise | none
  - safety: "off"            # off (the safety layer is configured in conf/safety/)
  - logger: tensorboard      # tensorboard | csv | none
  - algo: maddpg             # maddpg | iddpg | reinforce (after the groups iddpg and reinforce override)
  - _self_

seed: 0                      # seeds torch, the envs and the replay buffer sampling
device: cpu                  # where the networks and the update run
torch_threads: 2             # intra-op threads of the update; 1 per run when a sweep runs a run per core

buffer:
  size: 1_000_000            # replay capacity in frames (MADDPG: 1e6); checked before the run
                             # against the memory (or disk) its frames would take
  batch_size: 1024           # transitions per gradient step (MADDPG: 1024)
  storage: memory            # memory: tensors on `device` | memmap: memory-mapped files in scratch_dir
  scratch_dir: ${run_dir}/buffer  # memmap's files: a new or empty directory, removed after the run

train:
  updates_per_batch: 20      # gradient steps per collected batch: the update-to-data ratio
                             # is updates_per_batch · batch_size / frames_per_batch

eval:
  interval_frames: 50_000    # evaluate the deterministic policy every this many frames
  episodes: 100              # evaluation episodes (run as that many parallel worlds)

checkpoint:
  interval_frames: 250_000   # save networks, optimisers, exploration state, RNG states, counters
  buffer: false              # also save the replay buffer: a resumed run then goes on exactly
                             # as the uninterrupted one (the file holds all buffer.size frames)

resume: null                 # a checkpoint to continue from, or auto: the newest in
                             # <run_dir>/checkpoints (a fresh start when there is none)
progress_bar: true           # tqdm bar with the current reward
run_dir: ${hydra:runtime.output_dir}  # logs, checkpoints and plots of this run

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}          # .hydra/overrides.yaml in each run names its setting
  job:
    config:
      override_dirname:
        exclude_keys: [resume]

# SLURM through Hydra's submitit launcher: the same sweep, one job per run.
#   python -m torchrl_safe_marl.train -m hydra/launcher=slurm hydra.launcher.partition=cpu +experiment=seed003_exploration
#
# Time limits and preemption: add resume=auto and a fixed sweep directory, e.g.
#   python -m torchrl_safe_marl.train -m hydra/launcher=slurm resume=auto hydra.sweep.dir=multirun/exploration +experiment=seed003_exploration
# - Time limit: submitit has SLURM send SIGUSR2 signal_delay_s seconds before it
#   (sbatch --signal=USR2@signal_delay_s). The run finishes its round, writes a checkpoint
#   and calls submitit's handler, which requeues the job with the same overrides (at most
#   max_num_timeout times) and exits. The requeued job has the same run directory, where
#   resume=auto continues from the newest checkpoint.
# - Preemption: SLURM sends SIGTERM, and SIGKILL after the partition's GraceTime. The run
#   finishes its round and writes a checkpoint; on a partition with PreemptMode=REQUEUE
#   SLURM requeues the job, which continues with resume=auto as above. Elsewhere (or after
#   scancel) resubmit the same sweep with resume=auto: each run continues from its newest
#   checkpoint, a run without one starts afresh.
# The round and the checkpoint must fit in signal_delay_s (and in the GraceTime): a round is
# one collection, its updates and, when due, an evaluation; checkpoint.buffer=true makes the
# resumed run exact, but the file as large as the replay buffer (docs/design.md, "Runs and
# checkpoints"). A fixed hydra.sweep.dir (the default's holds the date and time) is the
# directory a resubmitted sweep finds its runs in.
defaults:
  - submitit_slurm

timeout_min: 120          # wall-clock limit of one run
cpus_per_task: 2          # the two intra-op threads of the update (torch_threads=2, the default)
tasks_per_node: 1
mem_gb: 8
nodes: 1
gpus_per_node: 0
partition: null           # your cluster's partition
signal_delay_s: 120       # SIGUSR2 this long before the time limit: finish the round, checkpoint
max_num_timeout: 10       # requeues after a time limit (the submitit default, 0, never requeues)

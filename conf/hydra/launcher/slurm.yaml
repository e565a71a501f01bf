# SLURM through Hydra's submitit launcher: the same sweep, one job per run.
#   python -m torchrl_safe_marl.train -m hydra/launcher=slurm hydra.launcher.partition=cpu +experiment=seed003_exploration
defaults:
  - submitit_slurm

timeout_min: 120          # wall-clock limit of one run
cpus_per_task: 2          # the two intra-op threads of the update (torch_threads=2, the default)
tasks_per_node: 1
mem_gb: 8
nodes: 1
gpus_per_node: 0
partition: null           # your cluster's partition

# TorchRL MultiSyncCollector: num_workers processes, each stepping its own batched env
# (env.num_envs worlds, seeded seed + 1000·(worker + 1)); every round waits for all
# of them, so a batch holds frames_per_batch frames, frames_per_batch / num_workers
# from each worker, and the policy weights are sent to the workers after each update.
defaults:
  - optional /schema@_here_: collector_multi_sync
  - sync
  - _self_
kind: multi_sync
num_workers: 2             # worker processes (each takes about one core)

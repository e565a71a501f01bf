# Local parallel runs through Hydra's joblib launcher (one process per run).
#   python -m torchrl_safe_marl.train -m hydra/launcher=local hydra.launcher.n_jobs=4 torch_threads=1 +experiment=...
defaults:
  - joblib

n_jobs: 2                 # runs at once; each uses about one core with torch_threads=1

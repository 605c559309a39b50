# Hydra's submitit launcher (pip install 'ikml[cluster]') running each job as a local process,
# exactly as it would submit it to Slurm:  python -m ikml.eval -m solver=lm,nr hydra/launcher=submitit_local_cpu
# On Slurm:  hydra/launcher=submitit_slurm hydra.launcher.partition=<p> hydra.launcher.timeout_min=60
defaults:
  - submitit_local
  - _self_

cpus_per_task: 1
timeout_min: 30

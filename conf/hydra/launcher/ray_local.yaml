# Hydra's Ray launcher (pip install 'ikml[cluster]') on a Ray it starts on this machine, one job
# per CPU:  python -m ikml.eval -m solver=lm,nr hydra/launcher=ray_local
# On a Ray cluster (`ray start --head` there):  hydra/launcher=ray hydra.launcher.ray.init.address=auto
defaults:
  - ray
  - _self_

ray:
  init:
    address: null
    num_cpus: 2
    include_dashboard: false
  remote:
    num_cpus: 1

# Data-parallel on every visible GPU (trainer.devices=N, trainer.num_nodes=M for several nodes).
defaults:
  - default
accelerator: gpu
devices: -1
strategy: ddp
sync_batchnorm: false

# Data-parallel on CPU: 2 processes joined over gloo (no GPU needed). Each process sees half of
# every epoch's batches and gradients are averaged, as with `trainer=ddp` on GPUs; on a cluster
# raise trainer.devices (processes per node) and trainer.num_nodes.
defaults:
  - default
accelerator: cpu
devices: 2
num_nodes: 1
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  start_method: popen

# Only the resumable checkpoints, no learning-rate monitor.
defaults:
  - default
  - _self_

lr_monitor: null

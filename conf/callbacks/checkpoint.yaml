# Only the resumable checkpoints (for logger=none runs: the lr monitor needs a logger).
defaults:
  - default
  - _self_

lr_monitor: null

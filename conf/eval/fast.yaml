# A quick look: 20 targets.
defaults:
  - default
  - _self_
n_targets: 20

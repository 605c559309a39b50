# The paper's schedule: 100 epochs (hours on a 2-core CPU; minutes on a GPU).
defaults:
  - ffnn
  - _self_

name: ffnn_paper
max_epochs: 100

# The FFNN trained on the FK position error (differentiable FK), not the joint-space MSE.
defaults:
  - ffnn
  - _self_

name: ffnn_fk
loss: fk

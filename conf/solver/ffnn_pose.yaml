# One-shot full-pose prediction by the trained "ffnn_pose" model (python -m ikml.train model=ffnn_pose);
# takes pose targets (B, 4, 4) only.
defaults:
  - _base/predictor@_here_
  - _self_

name: ffnn_pose

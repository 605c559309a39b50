# One-shot full-pose prediction by the trained "ffnn_pose" model (python -m ikml.train model=ffnn_pose):
# the best (by FK pose error) of the net's hypotheses (its 8 heads). Pose targets (B, 4, 4) only.
# A net trained with model.hypotheses=1 needs n_samples=1.
defaults:
  - _base/predictor@_here_
  - _self_

name: ffnn_pose
n_samples: 8            # jitter_rad = 0: the model's own hypotheses, model.hypotheses heads

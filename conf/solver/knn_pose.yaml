# One-shot full-pose prediction by the trained "knn_pose" model (python -m ikml.train model=knn_pose):
# the best (by FK pose error) of the n_samples nearest dataset rows. Pose targets (B, 4, 4) only.
defaults:
  - _base/predictor@_here_
  - _self_

name: knn_pose
n_samples: 8            # jitter_rad = 0: the model's own hypotheses, the 8 nearest rows

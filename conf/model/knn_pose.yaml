# Full-pose seeds: the nearest dataset rows in pose space. Inputs are flange poses (B, 4, 4), learnt
# as position [m] + the continuous 6-D rotation representation (the first two columns of R) x
# rot_scale_m; the rows' poses are FK of their joints. The solver (conf/solver/knn_pose.yaml) hands
# the k nearest rows on as seeds.
defaults:
  - knn
  - _self_

name: knn_pose
inputs: pose
rot_scale_m: 0.2            # metres per unit of the rotation columns (~0.3-0.5 m per radian)
search_eps: 1.0             # approximate search (rows within 2x the exact distance): ~5x faster, seeds as good

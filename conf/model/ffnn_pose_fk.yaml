# The pose net before refinement-aware training: the paper-size FFNN trained on the FK pose error
# of its one prediction (model.loss=fk), the rotation weight growing from 0 over rot_warmup_epochs.
# Solve with it by its label: method=ffnn_pose name=ffnn_pose_fk n_samples=1.
defaults:
  - ffnn_fk
  - _self_

name: ffnn_pose_fk
inputs: pose
rot_weight: 0.5             # loss metres per radian (as the refiners' residual weight)
rot_warmup_epochs: 5        # the weight grows from 0 over these epochs: positions first

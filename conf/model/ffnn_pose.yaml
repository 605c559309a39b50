# Full-pose seeds from the FFNN trained on the FK pose error: position error [m] + rot_weight x the
# geodesic rotation error [rad] of FK(predicted q) against the target pose. Inputs are flange poses
# (B, 4, 4), fed to the net as position + the continuous 6-D rotation representation.
defaults:
  - ffnn_fk
  - _self_

name: ffnn_pose
inputs: pose
rot_weight: 0.5             # loss metres per radian (as the refiners' residual weight)
rot_warmup_epochs: 5        # the weight grows from 0 over these epochs: positions first

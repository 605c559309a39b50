# Full-pose seeds from a small FFNN trained through the refinement (model.loss=refined): the loss
# is the pose error after refine_steps unrolled LM steps from each of its `hypotheses` heads,
# position [m] + rot_weight x geodesic rotation error [rad], the minimum over the heads (winner
# takes all: the heads spread over the arm's branches). Inputs are flange poses (B, 4, 4), fed to
# the net as position + the continuous 6-D rotation representation. model.loss=fk
# model.hypotheses=1 model.rot_warmup_epochs=5 model.hidden=... is the net trained on its own FK
# pose error (before refinement-aware training).
defaults:
  - ffnn_fk
  - _self_

name: ffnn_pose
inputs: pose
loss: refined
hypotheses: 8               # seeds per target; hybrid=ffnn_pose_lm refines all of them
refine_steps: 2
hidden: [128, 128, 128]     # small: one target's 8 seeds in a few µs on the compiled forward pass
rot_weight: 0.5             # loss (and unrolled LM residual) metres per radian, as the refiners'
rot_warmup_epochs: 0        # fk loss: the weight grows from 0 over these epochs (positions first)
self_collision_weight: 0.0  # > 0: + weight x mean over heads of relu(margin - d_self) [m]
self_collision_margin_m: 0.01  # the self-collision clearance asked of every head [m]
rank_weight: 0.02           # a ranking head: hybrid=ffnn_pose_lm ranks the heads by it, no FK (0: none, FK ranking)
batch_size: 512
max_epochs: 5               # data=small: ~1 min on a 2-core CPU; data=paper: ~30 min
optimizer:
  lr: 0.003

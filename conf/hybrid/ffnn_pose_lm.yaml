# ffnn_pose's hypotheses of a full pose (its 8 heads), ranked by the net's ranking head where it
# has one (model.rank_weight > 0; stages.0.rank=fk: by FK pose error), else by FK pose error, refined by LM in
# full-pose mode (position + orientation residual) one at a time, best first: each head gets
# seed_round_iters steps, more while each step at least halves its error (lm's
# seed_round_contraction; a learned seed converges in one to three or sits in another basin),
# the next head only where it did not converge, random restarts only where no head did. One
# target's prediction, ranking and refinement run in one compiled call (Pipeline fuses a compiled
# predictor with the refiner it seeds). Pose targets (B, 4, 4) only.
# hybrid.stages.1.seeds_per_round=8 refines every head in lockstep (8x the cost per step);
# hybrid.stages.0.hand_on=1 hands on the best head only.
defaults:
  - /solver@stages.0: ffnn_pose
  - /solver@stages.1: lm
  - _self_

_target_: ikml.solvers.Pipeline
name: ffnn_pose_lm
stages:
  "0":
    hand_on: 8            # every ranked head may seed LM ...
  "1":
    seeds_per_round: 1    # ... one at a time, best first
    seed_round_iters: 4   # steps per head before the next one gets its turn

# Table 4 "Feed Forward NN": 13 linear layers (3 -> 12 hidden -> 7), trained with Lightning.
# CPU default: 10 epochs, not the paper's 100 (model=ffnn_paper). model.loss=fk trains on the
# FK position error instead of the joint MSE; model.loss=refined on that error after
# model.refine_steps unrolled LM steps (refinement-aware seeds).
_target_: ikml.models.ffnn.FFNNPredictor
name: ffnn
hidden: [64, 128, 128, 128, 128, 128, 128, 128, 128, 128, 128, 64]
activation: torch.nn.SiLU
loss: mse                   # mse (paper) | fk | refined
limit_weight: 1.0           # fk, refined: weight of the squared joint-limit excursion
hypotheses: 1               # M joint vectors per target (M > 1: loss=refined, winner takes all)
refine_steps: 2             # refined: K unrolled LM steps
seed_weight: 0.1            # refined: weight of the winning seed's own error
mean_weight: 0.05           # refined, M > 1: weight of the mean error over all heads
refine_k: 0.1               # refined: the unrolled LM's damping, as conf/solver/lm.yaml
refine_lambda_min: 1.0e-9
self_collision_weight: 0.0  # refined: weight of mean relu(margin - d_self(head)) [m]; 0: off
self_collision_margin_m: 0.01  # refined: the clearance it asks of every head [m]
rank_weight: 0.0        # refined, hypotheses > 1: > 0 adds a ranking head (each head's predicted log refined error; solver rank: learned)
batch_size: 1024
max_epochs: 10              # ~15 min on a 2-core CPU (the paper: 100, model=ffnn_paper)
normalize_inputs: true
normalize_outputs: true
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 0.001
  weight_decay: 0.0
scheduler:
  _target_: torch.optim.lr_scheduler.CosineAnnealingLR
  _partial_: true
  T_max: ${..max_epochs}
  eta_min: 1.0e-5

# Table 4 "Feed Forward NN": 13 linear layers (3 -> 12 hidden -> 7), trained with Lightning.
# CPU default: 10 epochs, not the paper's 100 (model=ffnn_paper). model.loss=fk trains on the
# FK position error instead of the joint MSE.
_target_: ikml.models.ffnn.FFNNPredictor
name: ffnn
hidden: [64, 128, 128, 128, 128, 128, 128, 128, 128, 128, 128, 64]
activation: torch.nn.SiLU
loss: mse                   # mse (paper) | fk
limit_weight: 1.0           # fk loss: weight of the squared joint-limit excursion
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

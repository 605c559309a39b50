# Resumable training: the last and best Lightning checkpoints next to the saved model.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${save_dir}/lightning
  filename: "epoch{epoch:03d}"
  monitor: val/loss
  mode: min
  save_last: true
  save_top_k: 1
  auto_insert_metric_name: false
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  _needs_logger_: true      # left out of logger=none runs (it refuses a Trainer without one)
  logging_interval: epoch

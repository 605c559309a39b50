# Lightning Trainer (used by the FFNN; the scikit-learn models only use its loggers).
_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
accelerator: auto
devices: auto
strategy: auto
num_nodes: 1
precision: 32-true
max_epochs: ${oc.select:model.max_epochs,1}
log_every_n_steps: 50
check_val_every_n_epoch: 1
enable_progress_bar: true
enable_model_summary: true
deterministic: false
fast_dev_run: false        # true: one train + one val batch (smoke test)

# `python -m ikml.train model=<name>`: fit a learned predictor, evaluate it (Table 4), save it.
defaults:
  - _self_
  - robot: iiwa7
  - data: paper
  - model: tree
  - trainer: default
  - logger: tensorboard
  - callbacks: default
  - paths: default
  - hydra: default

task_name: train
seed: 0                     # the one global seed (L.seed_everything in main)
label: ${model.name}        # row of table4.csv and checkpoint folder name
save_dir: ${paths.ckpt_dir}/${robot.name}/${label}
ckpt_path: null             # resume Lightning training: "last" or a .ckpt path
n_fitness_targets: 100000   # Table 4's random targets, the same for every model
fitness_seed: 2024
torch_threads: null          # e.g. 1 on a busy small CPU (set by main, never at import)

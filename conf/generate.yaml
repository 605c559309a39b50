# `python -m ikml.generate`: build (or reuse) the dataset and draw the workspace figures.
# e.g. python -m ikml.generate data=tiny   |   python -m ikml.generate robot=iiwa7_std force=true
defaults:
  - _self_
  - robot: iiwa7
  - data: paper
  - paths: default
  - hydra: default

task_name: generate
force: false            # regenerate even if a matching dataset exists
figures: true           # Fig. 2 (task space) and Fig. 3 (sampling) into ${paths.output_dir}/figures
n_figure_points: 5000   # points per scatter / histogram
seed: 0                 # figure subsampling and samplers (the dataset has its own data.seed)
sampler:                # the reachable targets overlaid on Fig. 2
  _target_: ikml.targets.ReachableSampler

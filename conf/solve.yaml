# Composed by ikml.solve(): a robot, the paths (checkpoints) and one method from solver/ or hybrid/.
defaults:
  - _self_
  - robot: iiwa7
  - paths: default

paths:
  output_dir: ${paths.log_dir}

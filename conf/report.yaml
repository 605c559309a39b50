# `python -m ikml.report`: collect outputs/ into outputs/report/report.html (+ report.md).
defaults:
  - _self_
  - robot: iiwa7
  - paths: default
  - hydra: default

task_name: report
out_dir: ${paths.log_dir}/report

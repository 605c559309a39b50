# `python -m ikml.eval hybrid=<name>` or `python -m ikml.eval solver=<name>`: the paper's Table 5 protocol.
# All methods: python -m ikml.eval -m hybrid='glob(*)'   |   batched: eval.batch=true
defaults:
  - _self_
  - robot: iiwa7
  - paths: default
  - hydra: default
  - eval: default
  - world: null          # world=table_shelf: obstacles of conf/world/ (collision-aware success)
  - optional hybrid: null
  - optional solver: null

task_name: eval
hybrid: null
solver: null

# One-shot prediction by the trained "tree" model (train it: python -m ikml.train model=tree).
defaults:
  - _base/predictor@_here_
  - _self_

name: tree

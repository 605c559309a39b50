# One-shot prediction by the trained "linear" model (train it: python -m ikml.train model=linear).
defaults:
  - _base/predictor@_here_
  - _self_

name: linear

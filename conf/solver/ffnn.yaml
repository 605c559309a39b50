# One-shot prediction by the trained "ffnn" model (train it: python -m ikml.train model=ffnn).
defaults:
  - _base/predictor@_here_
  - _self_

name: ffnn

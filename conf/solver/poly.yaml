# One-shot prediction by the trained "poly" model (train it: python -m ikml.train model=poly).
defaults:
  - _base/predictor@_here_
  - _self_

name: poly

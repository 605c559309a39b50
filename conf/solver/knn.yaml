# One-shot prediction by the trained "knn" model (train it: python -m ikml.train model=knn).
defaults:
  - _base/predictor@_here_
  - _self_

name: knn

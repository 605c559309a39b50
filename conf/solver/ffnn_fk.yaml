# One-shot prediction by the trained "ffnn_fk" model (train it: python -m ikml.train model=ffnn_fk).
defaults:
  - _base/predictor@_here_
  - _self_

name: ffnn_fk

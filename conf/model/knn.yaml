# Beyond the paper: the nearest dataset row's joints. A regression averages a redundant arm's
# many solutions; one neighbour is always a real solution of a nearby position.
_target_: ikml.models.sklearn.SklearnPredictor
name: knn
estimator:
  _target_: sklearn.neighbors.KNeighborsRegressor
  n_neighbors: 1
  algorithm: kd_tree
  leaf_size: 40
  n_jobs: null
normalize_inputs: false     # keep the Euclidean metric in metres
normalize_outputs: false

# Table 4 "Decision Tree": depth unbounded (the paper reports 74-84 levels); depth goes to meta.json.
_target_: ikml.models.sklearn.SklearnPredictor
name: tree
estimator:
  _target_: sklearn.tree.DecisionTreeRegressor
  max_depth: null
  min_samples_leaf: 1
  random_state: ${seed}
normalize_inputs: true
normalize_outputs: true

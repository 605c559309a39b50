# Table 4 "Linear Regression": least squares from the standardised position to the joint vector.
_target_: ikml.models.sklearn.SklearnPredictor
name: linear
estimator:
  _target_: sklearn.linear_model.LinearRegression
normalize_inputs: true
normalize_outputs: true

# Table 4 "Polynomial Regression (8 degrees)"; Appendix 1 sweeps the degree:
#   python -m ikml.train -m model=poly 'model.degree=range(4,11)' 'label=poly_d${model.degree}'
_target_: ikml.models.sklearn.PolynomialPredictor
name: poly
degree: 8
normalize_inputs: true
normalize_outputs: true

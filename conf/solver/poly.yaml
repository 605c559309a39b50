# One-shot prediction by the trained "poly" model (train it: python -m ikml.train model=poly).
_target_: ikml.solvers.predictor.PredictorSolver
name: poly
predictor: ${paths.ckpt_dir}/${robot.name}/poly
n_samples: 1
jitter_rad: 0.0

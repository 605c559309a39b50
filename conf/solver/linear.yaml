# One-shot prediction by the trained "linear" model (train it: python -m ikml.train model=linear).
_target_: ikml.solvers.predictor.PredictorSolver
name: linear
predictor: ${paths.ckpt_dir}/${robot.name}/linear
n_samples: 1
jitter_rad: 0.0

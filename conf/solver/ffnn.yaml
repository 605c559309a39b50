# One-shot prediction by the trained "ffnn" model (train it: python -m ikml.train model=ffnn).
_target_: ikml.solvers.predictor.PredictorSolver
name: ffnn
predictor: ${paths.ckpt_dir}/${robot.name}/ffnn
n_samples: 1
jitter_rad: 0.0

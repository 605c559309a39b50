# One-shot prediction by the trained "ffnn_fk" model (train it: python -m ikml.train model=ffnn_fk).
_target_: ikml.solvers.predictor.PredictorSolver
name: ffnn_fk
predictor: ${paths.ckpt_dir}/${robot.name}/ffnn_fk
n_samples: 1
jitter_rad: 0.0

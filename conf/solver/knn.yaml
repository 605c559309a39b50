# One-shot prediction by the trained "knn" model (train it: python -m ikml.train model=knn).
_target_: ikml.solvers.predictor.PredictorSolver
name: knn
predictor: ${paths.ckpt_dir}/${robot.name}/knn
n_samples: 1
jitter_rad: 0.0

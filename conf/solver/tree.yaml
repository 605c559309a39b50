# One-shot prediction by the trained "tree" model (train it: python -m ikml.train model=tree).
_target_: ikml.solvers.predictor.PredictorSolver
name: tree
predictor: ${paths.ckpt_dir}/${robot.name}/tree
n_samples: 1
jitter_rad: 0.0

# What every one-shot predictor solver (linear, poly, tree, knn, ffnn, ffnn_fk, knn_pose, ffnn_pose)
# shares. `name` is the model label: it picks the checkpoint folder that `python -m ikml.train
# model=<name>` (or `label=<name>`) writes, so method=poly name=poly_d6 solves with that model.
_target_: ikml.solvers.predictor.PredictorSolver
name: ???
predictor: ${paths.ckpt_dir}/${robot.name}/${.name}
n_samples: 1            # candidates per target, the best returned: with jitter_rad > 0 the prediction
jitter_rad: 0.0         #   and n_samples - 1 jittered copies; with 0 the model's own (k-NN: nearest rows)
hand_on: 1              # how many ranked candidates seed the next stage of a hybrid
rank: auto              # how a model's own hypotheses are ranked: auto (learned where it ranks them, else fk) | fk (their FK pose error) | learned (a net's ranking head, model.rank_weight > 0)

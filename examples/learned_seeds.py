"""Learned seeds: fit a k-NN model or a decision tree (target xyz -> joints) on a few thousand
FK rows, then refine its guess with Newton steps (a hybrid, as the paper's DTNR), against Newton
from random starts.

    python examples/learned_seeds.py [--rows 5000] [--n 500] [--model knn|tree]

On so few rows the nearest row is a far better seed than the tree's: a tree's leaf averages the
joints of rows from different branches of a redundant arm, which is no solution.
"""

import argparse

import torch
from sklearn.neighbors import KNeighborsRegressor
from sklearn.tree import DecisionTreeRegressor

import ikml
from ikml.models.base import TrainData
from ikml.models.sklearn import SklearnPredictor
from ikml.solvers import NewtonRaphson, Pipeline, PredictorSolver

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--rows", type=int, default=5000, help="FK rows to learn from")
parser.add_argument("--n", type=int, default=500, help="test targets")
parser.add_argument("--model", choices=["knn", "tree"], default="knn")
args = parser.parse_args()

robot = ikml.load_robot("iiwa7")
gen = torch.Generator().manual_seed(0)
q = robot.sample_q(args.rows, gen)  # (rows, 7) [rad]
pos = robot.fk(q)  # (rows, 3) [m]
cut = int(0.9 * args.rows)
if args.model == "tree":
    estimator = DecisionTreeRegressor(random_state=0, min_samples_leaf=2)
else:  # neighbours in metres: no standardisation of the inputs
    estimator = KNeighborsRegressor(n_neighbors=1)
model = SklearnPredictor(estimator, name=args.model, normalize_inputs=args.model == "tree")
model.fit(TrainData(pos[:cut], q[:cut], pos[cut:], q[cut:]), robot=robot)

problem = ikml.IKProblem(robot, robot.fk(robot.sample_q(args.n, gen)))
hybrid = Pipeline([PredictorSolver(model, name=args.model), NewtonRaphson()], name="hybrid")
solvers = {
    f"{args.model} alone": PredictorSolver(model, name=args.model),
    "nr from random starts": NewtonRaphson(),
    f"{args.model} + nr": hybrid,
}
for name, solver in solvers.items():
    res = solver.solve(problem, generator=torch.Generator().manual_seed(1))
    its = float(res.iterations.double().mean())
    err = float(res.err_mm.median())
    print(f"{name:22s} success {res.success_rate:.3f}  median error {err:9.3g} mm  "
          f"mean iterations {its:5.2f}")  # fmt: skip

"""Solvers: everything that maps targets (+ optional seeds) to joint configurations.

- `protocol`: the `Solver` protocol: a method is ``run(call) -> Outcome``, once; ``solve``
  (tensors) and `ikml.IK` (arrays) adapt it. `pipeline`: `Pipeline` (hybrids). `timing`.
- `search`: `IterativeSolver`, the one batched-search core (working set, ranking, restarts,
  history) that `newton`, `ccd` and `population` supply init/step to.
- `predictor`: `PredictorSolver`, a learned predictor as a one-shot solver.
- `ranked`: `ObjectiveSolver`, several refined hypotheses per target ranked by an objective
  (`ikml.objectives`), and ``n_solutions`` distinct solutions.
- `scipy_opt`: Nelder-Mead and COBYLA through scipy, one target at a time.

"Candidates per target" (S in ``(B, S, n)``) has one meaning and four config names, each the
name its family uses: ``n_seeds`` (Newton: random seeds per target, and the core's own name),
``n_starts`` (CCD, Nelder-Mead, COBYLA: random starts), ``pop_size`` (population methods:
individuals, P) and ``n_samples`` (predictors: the prediction and its jittered copies). All four
apply only when no seeds are given; given seeds (B, S, n) set S themselves.
"""

from ikml.inputs import check_seeds
from ikml.solvers.ccd import CCD
from ikml.solvers.newton import LeastSquaresRefiner, LevenbergMarquardt, NewtonRaphson
from ikml.solvers.pipeline import Pipeline
from ikml.solvers.population import AFSA, DE, GA, PSO, QPSO, SA, PopulationSolver
from ikml.solvers.predictor import PredictorSolver
from ikml.solvers.protocol import Call, Solver, SolverBase
from ikml.solvers.scipy_opt import COBYLA, NelderMead
from ikml.solvers.timing import Stopwatch

__all__ = [
    "AFSA",
    "CCD",
    "COBYLA",
    "DE",
    "GA",
    "PSO",
    "QPSO",
    "SA",
    "Call",
    "LeastSquaresRefiner",
    "LevenbergMarquardt",
    "NelderMead",
    "NewtonRaphson",
    "Pipeline",
    "PopulationSolver",
    "PredictorSolver",
    "Solver",
    "SolverBase",
    "Stopwatch",
    "check_seeds",
]

"""The population methods' common part: ask/tell steps on the shared search core.

Every method is a pair of pure steps on a NamedTuple state (evotorch's functional ask/tell):
``ask(state, bounds, it, gen) -> (candidates (B, P, ..., n), state)`` proposes joint vectors and
``tell(state, candidates, fitness_m (B, P, ...)) -> state`` takes their errors back. The core
(`ikml.solvers.search.IterativeSolver`) owns everything else: one batched FK call per ask for all
targets and candidates, the best so far, early stopping and compaction, iterations, history.

Fitness is the paper's: the flange-position error, here in metres. All candidates stay inside
the joint limits (clamped or reflected, per method). Randomness comes only from the generator
given to `solve`, so a seeded run is repeatable; each target's random numbers are its own slice
of tensors drawn for the working batch, so with ``compact=False`` a target's trajectory is the
same as if it were solved alone with the same draws (the tests replay it against a plain loop).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from ikml.options import option_float, option_int
from ikml.problem import IKProblem
from ikml.solvers.search import Candidates, IterativeSolver

__all__ = ["Bounds", "PopulationSolver", "reflect", "take"]


class Bounds(NamedTuple):
    """Joint limits in the solve's dtype and device: lo, hi (n,) [rad]."""

    lo: Tensor
    hi: Tensor

    @property
    def span(self) -> Tensor:
        return self.hi - self.lo

    def clamp(self, x: Tensor) -> Tensor:
        return torch.maximum(torch.minimum(x, self.hi), self.lo)

    def uniform(self, shape: tuple[int, ...], gen: torch.Generator | None) -> Tensor:
        """Uniform joint vectors (*shape, n) within the limits."""
        u = torch.rand(
            *shape, self.lo.shape[0], generator=gen, dtype=self.lo.dtype, device=self.lo.device
        )
        return self.lo + u * self.span


def reflect(x: Tensor, bounds: Bounds) -> Tensor:
    """Fold x (..., n) [rad] back into the limits like a light ray between two mirrors."""
    span = bounds.span
    y = torch.remainder(x - bounds.lo, 2 * span)
    y = torch.where(y > span, 2 * span - y, y)
    return bounds.clamp(bounds.lo + y)


def take(x: Tensor, idx: Tensor) -> Tensor:
    """Gather along the population dim: x (B, P, n), idx (B, ...) -> (B, ..., n)."""
    b, n = x.shape[0], x.shape[-1]
    flat = idx.reshape(b, -1, 1).expand(-1, -1, n)
    return torch.gather(x, 1, flat).reshape(*idx.shape, n)


def check_positive(**values: float) -> None:
    for key, value in values.items():
        option_float(key, value, 0.0, low_open=True)


def check_prob(**values: float) -> None:
    for key, value in values.items():
        option_float(key, value, 0.0, 1.0)


class PopulationSolver(IterativeSolver):
    """The population methods on the search core. Subclasses implement the steps.

    Args:
        name: shown in tables.
        pop_size: individuals per target (P).
        max_iters: generations (iterations) at most.
        dtype: ``"float64"`` (default) or ``"float32"``: the precision of the search.
        compact: drop finished targets from the working tensors whenever half of them are done.
            Off, every target's random numbers are its slice of the full-batch draws (what the
            per-target reference tests replay); on, the draws of a target depend on which others
            are still running, and stragglers no longer cost B-sized work.
        callback: ``callback(iteration, best_err_mm (B,))`` per iteration (after the solve).
    """

    tracks_seeds = False  # a population roams the whole space: no branch is kept

    kinds = ("position",)
    # seeds beyond pop_size do not enter the population
    keeps_seeds = False
    #: ask/tell rounds (FK calls) per iteration; SA runs a Markov chain per temperature level,
    #: AFSA a probe and a move for each of its two behaviours.
    steps_per_iter = 1

    def __init__(
        self,
        name: str,
        pop_size: int,
        max_iters: int,
        dtype: str = "float64",
        compact: bool = True,
        callback: Callable[[int, Tensor], None] | None = None,
    ) -> None:
        self.pop_size = option_int("pop_size", pop_size, 1)
        super().__init__(name, max_iters, self.pop_size, (), dtype=dtype, compact=compact,
                         callback=callback)  # fmt: skip

    # ------------------------------------------------------------------ the steps (subclasses)
    def setup(self, pop: Tensor, fit: Tensor, bounds: Bounds, gen) -> NamedTuple:
        """State from the initial population pop (B, P, n) and its fitness (B, P) [m]."""
        raise NotImplementedError

    def ask(self, state: NamedTuple, bounds: Bounds, it: int, gen) -> tuple[Tensor, NamedTuple]:
        """Candidates (B, P, ..., n) for iteration ``it`` (0-based), and the updated state."""
        raise NotImplementedError

    def tell(self, state: NamedTuple, cand: Tensor, fit: Tensor) -> NamedTuple:
        """Take the candidates' fitness (B, P, ...) [m] back."""
        raise NotImplementedError

    def end_iter(self, state: NamedTuple, it: int) -> NamedTuple:
        """Bookkeeping after the last ask/tell of an iteration (cooling, decay)."""
        return state

    # ------------------------------------------------------------------ the core's hooks
    def _bounds(self, problem: IKProblem) -> Bounds:
        lim = problem.robot.limits.to(device=problem.targets.device, dtype=self.dtype)
        return Bounds(lim[:, 0].contiguous(), lim[:, 1].contiguous())

    def start(self, problem: IKProblem, seeds, gen) -> Tensor:
        """(B, P, n): uniform within the limits, the first min(S, P) replaced by the seeds."""
        pop = self._bounds(problem).uniform((problem.batch_size, self.pop_size), gen)
        if seeds is not None:
            k = min(seeds.shape[1], self.pop_size)
            pop = torch.cat([seeds[:, :k], pop[:, k:]], dim=1)
        return pop

    def _fitness(self, problem: IKProblem, targets: Tensor, cand: Tensor) -> Candidates:
        """Candidates (B, P, ..., n) scored in one FK call, flattened to (B, K)."""
        b, n = cand.shape[0], cand.shape[-1]
        return self.evaluate(problem, targets, cand.reshape(b, -1, n))

    def init(self, problem: IKProblem, targets: Tensor, x0: Tensor, gen):
        scored = self._fitness(problem, targets, x0)
        return self.setup(x0, scored.err_m, self._bounds(problem), gen), scored

    def step(self, problem: IKProblem, targets: Tensor, state: NamedTuple, it: int, gen):
        bounds = self._bounds(problem)
        seen = []
        for _ in range(self.steps_per_iter):
            cand, state = self.ask(state, bounds, it, gen)
            scored = self._fitness(problem, targets, cand)
            state = self.tell(state, cand, scored.err_m.reshape(cand.shape[:-1]))
            seen.append(scored)
        if len(seen) > 1:
            seen = [Candidates(torch.cat([c.q for c in seen], dim=1),
                               torch.cat([c.err_m for c in seen], dim=1), None)]  # fmt: skip
        return self.end_iter(state, it), seen[0]

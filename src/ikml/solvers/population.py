"""Population metaheuristics batched over targets: SA, GA, DE, PSO, QPSO and AFSA.

Every method is a pair of pure steps on a NamedTuple state (evotorch's functional ask/tell):
``ask(state, bounds, it, gen) -> (candidates (B, P, ..., n), state)`` proposes joint vectors and
``tell(state, candidates, fitness_mm (B, P, ...)) -> state`` takes their scores back. One driver
(`PopulationSolver.solve`) owns everything else: the initial population (seeds first, then uniform
within the limits), one batched FK call per ask for all B targets and all candidates, the best so
far per target, per-target early stopping (finished targets freeze through masks and, with
``compact``, leave the working tensors once half of them are done), the iteration count and the
best-so-far history. No Python loop runs over targets or individuals.

Fitness is the paper's: the Euclidean flange-position error in millimetres. All candidates stay
inside the joint limits (clamped or reflected, per method). Randomness comes only from the
generator given to `solve` (the global torch RNG when it is None), so a seeded run is repeatable.

Each target's random numbers are its own slice of tensors drawn for the working batch, so a
target's trajectory does not depend on the other targets *given the same draws*; the tests replay
those draws target by target against a plain reference loop (``compact=False``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from ikml.robot import Robot
from ikml.solvers.base import (
    Stopwatch,
    check_inputs,
    option_float,
    option_int,
    parse_dtype,
    require_positions,
)
from ikml.types import IKProblem, IKResult

__all__ = [
    "AFSA",
    "DE",
    "GA",
    "PSO",
    "QPSO",
    "SA",
    "Bounds",
    "PopulationSolver",
    "fitness_mm",
    "reflect",
]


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


def fitness_mm(robot: Robot, targets: Tensor, cand: Tensor) -> Tensor:
    """Position error of candidates against their target, in one FK call.

    Args:
        robot: the arm.
        targets: (B, 3) [m].
        cand: (B, ..., n) [rad] joint vectors, any number of middle dims.

    Returns:
        (B, ...) flange-position error [mm].
    """
    pos = robot.fk_unchecked(cand.reshape(-1, cand.shape[-1])).reshape(*cand.shape[:-1], 3)
    t = targets.reshape(targets.shape[0], *([1] * (cand.ndim - 2)), 3)
    # sqrt of a sum, not linalg.norm: FK rows come out strided and norm is slow on them
    return ((pos - t) ** 2).sum(dim=-1).sqrt() * 1000.0


def _freeze(active: Tensor, new: NamedTuple, old: NamedTuple) -> NamedTuple:
    """Per target, keep ``new`` where active and ``old`` elsewhere (fields with a leading B)."""
    b = active.shape[0]
    fields = []
    for n, o in zip(new, old):
        if isinstance(n, Tensor) and n.ndim >= 1 and n.shape[0] == b:
            fields.append(torch.where(active.reshape(b, *([1] * (n.ndim - 1))), n, o))
        else:
            fields.append(n)
    return type(new)(*fields)


def _select(state: NamedTuple, keep: Tensor, b: int) -> NamedTuple:
    """The working rows ``keep`` of every field with a leading dim of size b."""
    return type(state)(
        *(
            f.index_select(0, keep)
            if isinstance(f, Tensor) and f.ndim >= 1 and f.shape[0] == b
            else f
            for f in state
        )
    )


def _take(x: Tensor, idx: Tensor) -> Tensor:
    """Gather along the population dim: x (B, P, n), idx (B, ...) -> (B, ..., n)."""
    b, n = x.shape[0], x.shape[-1]
    flat = idx.reshape(b, -1, 1).expand(-1, -1, n)
    return torch.gather(x, 1, flat).reshape(*idx.shape, n)


def _check_positive(**values: float) -> None:
    for key, value in values.items():
        option_float(key, value, 0.0, low_open=True)


def _check_prob(**values: float) -> None:
    for key, value in values.items():
        option_float(key, value, 0.0, 1.0)


class PopulationSolver:
    """The shared driver of the population methods. Subclasses implement the steps.

    Args:
        name: shown in tables.
        pop_size: individuals per target (P).
        max_iters: generations (iterations) at most.
        dtype: ``"float64"`` (default) or ``"float32"``: the precision of the search.
        compact: drop finished targets from the working tensors whenever half of them are done
            (one ``index_select`` per halving, so at most log2 B of them). Off, finished targets
            only freeze under masks and every target's random numbers are its slice of the
            full-batch draws (what the per-target reference tests replay); on, the draws of a
            target depend on which others are still running, and stragglers no longer cost
            B-sized work.
        callback: ``callback(iteration, best_err_mm (B,))`` after every iteration.
    """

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
        self.name = name
        self.pop_size = option_int("pop_size", pop_size, 1)
        self.max_iters = option_int("max_iters", max_iters, 1)
        self.dtype = parse_dtype(dtype)
        self.compact = bool(compact)
        self.callback = callback

    # ------------------------------------------------------------------ the steps (subclasses)
    def init(self, pop: Tensor, fit: Tensor, bounds: Bounds, gen) -> NamedTuple:
        """State from the initial population pop (B, P, n) and its fitness (B, P) [mm]."""
        raise NotImplementedError

    def ask(self, state: NamedTuple, bounds: Bounds, it: int, gen) -> tuple[Tensor, NamedTuple]:
        """Candidates (B, P, ..., n) for iteration ``it`` (0-based), and the updated state."""
        raise NotImplementedError

    def tell(self, state: NamedTuple, cand: Tensor, fit: Tensor) -> NamedTuple:
        """Take the candidates' fitness (B, P, ...) [mm] back."""
        raise NotImplementedError

    def end_iter(self, state: NamedTuple, it: int) -> NamedTuple:
        """Bookkeeping after the last ask/tell of an iteration (cooling, decay)."""
        return state

    def stopped(self, state: NamedTuple) -> Tensor | None:
        """(B,) bool: targets whose own stopping rule fired (None: only tol and max_iters)."""
        return None

    # ------------------------------------------------------------------ the driver
    def initial_population(
        self, problem: IKProblem, seeds: Tensor | None, bounds: Bounds, gen: torch.Generator | None
    ) -> Tensor:
        """(B, P, n): uniform within the limits, the first min(S, P) replaced by the seeds."""
        pop = bounds.uniform((problem.batch_size, self.pop_size), gen)
        if seeds is not None:
            k = min(seeds.shape[1], self.pop_size)
            pop = torch.cat([seeds[:, :k], pop[:, k:]], dim=1)
        return pop

    def solve(
        self,
        problem: IKProblem,
        seeds: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> IKResult:
        """Search from seeds (B, S, n) (the start of the population) or uniform random joints.

        Returns the best q per target, the iterations each target was active, and the best error
        so far after every iteration, ``history_mm (T + 1, B)`` (row 0 = initial population).
        """
        require_positions(problem, self.name)
        seeds = check_inputs(problem, seeds, generator, self.dtype)
        with torch.no_grad():
            return self._solve(problem, seeds, generator)

    def _solve(self, problem: IKProblem, seeds, gen) -> IKResult:
        robot, b, dev = problem.robot, problem.batch_size, problem.targets.device
        watch = Stopwatch(dev)
        with watch(self.name):
            targets = problem.targets.to(self.dtype)
            lim = robot.limits.to(device=dev, dtype=self.dtype)
            bounds = Bounds(lim[:, 0].contiguous(), lim[:, 1].contiguous())
            pop = self.initial_population(problem, seeds, bounds, gen)
            fit = fitness_mm(robot, targets, pop)
            state = self.init(pop, fit, bounds, gen)
            best_f = torch.full((b,), torch.inf, dtype=self.dtype, device=dev)
            best_q = pop[:, 0]
            best_f, best_q = _update_best(best_f, best_q, pop, fit, best_f.isinf())
            active = best_f >= problem.tol_mm
            iters = torch.zeros(b, dtype=torch.long, device=dev)
            # the working set: rows[i] is the target of working row i (all targets until the
            # first compaction); out_* hold every target's latest values
            rows = torch.arange(b, device=dev)
            out_f, out_q, out_iters = best_f, best_q, iters
            history = [best_f]
            for it in range(self.max_iters):
                n_active = int(active.sum())
                if n_active == 0:
                    break
                if self.compact and 2 * n_active <= active.shape[0]:
                    out_f, out_q, out_iters = (
                        o.index_copy(0, rows, w)
                        for o, w in ((out_f, best_f), (out_q, best_q), (out_iters, iters))
                    )
                    keep = active.nonzero()[:, 0]
                    state = _select(state, keep, active.shape[0])
                    rows, targets, best_f, best_q, iters, active = (
                        t[keep] for t in (rows, targets, best_f, best_q, iters, active)
                    )
                old = state
                for _ in range(self.steps_per_iter):
                    cand, state = self.ask(state, bounds, it, gen)
                    fit = fitness_mm(robot, targets, cand)
                    state = self.tell(state, cand, fit)
                    best_f, best_q = _update_best(best_f, best_q, cand, fit, active)
                state = _freeze(active, self.end_iter(state, it), old)
                iters = iters + active.long()
                history.append(out_f.index_copy(0, rows, best_f))
                if self.callback is not None:
                    self.callback(it, history[-1])
                active = active & (best_f >= problem.tol_mm)
                stop = self.stopped(state)
                if stop is not None:
                    active = active & ~stop
            out_f, out_q, out_iters = (
                o.index_copy(0, rows, w)
                for o, w in ((out_f, best_f), (out_q, best_q), (out_iters, iters))
            )
        return problem.result(out_q, out_iters, watch.total_s, watch.times_s, torch.stack(history))


def _update_best(
    best_f: Tensor, best_q: Tensor, cand: Tensor, fit: Tensor, active: Tensor
) -> tuple[Tensor, Tensor]:
    """Fold candidates (B, ..., n) with fitness (B, ...) into the best so far of active targets."""
    b, n = cand.shape[0], cand.shape[-1]
    f_min, idx = fit.reshape(b, -1).min(dim=1)
    q_min = cand.reshape(b, -1, n)[torch.arange(b, device=cand.device), idx]
    better = active & (f_min < best_f)
    return torch.where(better, f_min, best_f), torch.where(better[:, None], q_min, best_q)


# ---------------------------------------------------------------------- swarms: PSO and QPSO
class SwarmState(NamedTuple):
    x: Tensor  # (B, P, n) positions [rad]
    v: Tensor  # (B, P, n) velocities [rad / iteration] (zeros for QPSO)
    pbest_x: Tensor  # (B, P, n) personal bests
    pbest_f: Tensor  # (B, P) [mm]
    gbest_x: Tensor  # (B, n) swarm best
    gbest_f: Tensor  # (B,) [mm]


def _swarm_tell(state: SwarmState, cand: Tensor, fit: Tensor) -> SwarmState:
    better = fit < state.pbest_f
    pbest_f = torch.where(better, fit, state.pbest_f)
    pbest_x = torch.where(better[..., None], cand, state.pbest_x)
    g_f, g_idx = pbest_f.min(dim=1)
    g_x = _take(pbest_x, g_idx)
    take = g_f < state.gbest_f
    return SwarmState(
        cand,
        state.v,
        pbest_x,
        pbest_f,
        torch.where(take[:, None], g_x, state.gbest_x),
        torch.where(take, g_f, state.gbest_f),
    )


def _swarm_init(pop: Tensor, fit: Tensor, v: Tensor) -> SwarmState:
    g_f, g_idx = fit.min(dim=1)
    return SwarmState(pop, v, pop, fit, _take(pop, g_idx), g_f)


class PSO(PopulationSolver):
    """Particle swarm optimisation, the paper's Algorithm 3 (eq. 10-11).

    ``v ← w v + c1 r1 (pbest - x) + c2 r2 (gbest - x)``, ``x ← clamp(x + v)`` with r1, r2
    uniform per particle and joint; velocities start uniform in ±(hi - lo) (scikit-opt's rule).

    Random draws per iteration: r1, r2 ~ U(0, 1) of shape (B, P, n), in that order.

    Args:
        pop_size: particles per target (the paper's tuned 20).
        max_iters: iterations.
        w: inertia weight; c1, c2: cognitive and social coefficients (scikit-opt's defaults).
        **kwargs: see `PopulationSolver`.
    """

    def __init__(
        self,
        name: str = "pso",
        pop_size: int = 20,
        max_iters: int = 150,
        w: float = 0.8,
        c1: float = 0.5,
        c2: float = 0.5,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        self.w = option_float("w", w)
        self.c1, self.c2 = option_float("c1", c1, 0.0), option_float("c2", c2, 0.0)

    def init(self, pop, fit, bounds, gen):
        v = 2 * torch.rand(pop.shape, generator=gen, dtype=pop.dtype, device=pop.device) - 1
        return _swarm_init(pop, fit, v * bounds.span)

    def ask(self, state, bounds, it, gen):
        r1 = torch.rand(state.x.shape, generator=gen, dtype=state.x.dtype, device=state.x.device)
        r2 = torch.rand(state.x.shape, generator=gen, dtype=state.x.dtype, device=state.x.device)
        v = (
            self.w * state.v
            + self.c1 * r1 * (state.pbest_x - state.x)
            + self.c2 * r2 * (state.gbest_x[:, None] - state.x)
        )
        return bounds.clamp(state.x + v), state._replace(v=v)

    def tell(self, state, cand, fit):
        return _swarm_tell(state, cand, fit)


class QPSO(PopulationSolver):
    """Quantum-behaved PSO (Sun, Feng & Xu 2004): particles sample a delta potential well.

    ``p = φ pbest + (1 - φ) gbest``, ``x ← p ± β |mbest - x| ln(1/u)`` with mbest the mean of the
    personal bests and the contraction-expansion coefficient β falling linearly from
    ``beta_start`` to ``beta_end`` over ``max_iters``.

    Random draws per iteration: φ, u, s ~ U(0, 1) of shape (B, P, n), in that order
    (s < 1/2 takes the minus sign).

    Args:
        pop_size: particles per target.
        max_iters: iterations.
        beta_start, beta_end: the β schedule (Sun et al.'s 1.0 -> 0.5).
        **kwargs: see `PopulationSolver`.
    """

    def __init__(
        self,
        name: str = "qpso",
        pop_size: int = 20,
        max_iters: int = 300,
        beta_start: float = 1.0,
        beta_end: float = 0.5,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        _check_positive(beta_start=beta_start, beta_end=beta_end)
        self.beta_start, self.beta_end = float(beta_start), float(beta_end)

    def init(self, pop, fit, bounds, gen):
        return _swarm_init(pop, fit, torch.zeros_like(pop))

    def ask(self, state, bounds, it, gen):
        x = state.x
        beta = self.beta_start - (self.beta_start - self.beta_end) * it / self.max_iters
        phi = torch.rand(x.shape, generator=gen, dtype=x.dtype, device=x.device)
        u = torch.rand(x.shape, generator=gen, dtype=x.dtype, device=x.device)
        s = torch.rand(x.shape, generator=gen, dtype=x.dtype, device=x.device)
        mbest = state.pbest_x.mean(dim=1, keepdim=True)
        p = phi * state.pbest_x + (1 - phi) * state.gbest_x[:, None]
        jump = beta * (mbest - x).abs() * torch.log(1.0 / u.clamp_min(1e-300))
        return bounds.clamp(torch.where(s < 0.5, p - jump, p + jump)), state

    def tell(self, state, cand, fit):
        return _swarm_tell(state, cand, fit)


# ---------------------------------------------------------------------- evolution: GA and DE
class PopState(NamedTuple):
    x: Tensor  # (B, P, n) [rad]
    f: Tensor  # (B, P) [mm]


class GA(PopulationSolver):
    """Real-coded genetic algorithm, the paper's Algorithm 2.

    Each generation makes P children: two parents by tournament on the fitness, blend crossover
    (BLX-α: each gene uniform in the parents' interval widened by α on both sides) with
    probability ``crossover_rate``, then mutation as in a binary GA of ``bits`` bits per gene
    with per-bit rate ``mutation_rate`` (a gene flips one random bit k with probability
    1 - (1 - rate)^bits, a kick of ±(hi - lo) 2^-k); genes are reflected into the limits.
    "Replace worst old with best new": the next population is the best P of parents and
    children (elitist, μ + λ). A plain uniform-reset mutation at 1 % leaves the population
    collapsed and stuck at a few mm; the bit-scale kicks are what let the paper's binary GA reach
    1e-4 mm.

    Random draws per iteration, in order: tournament indices randint(P) (B, P, 2, k); blend
    u ~ U(0, 1) (B, P, n); crossover coin (B, P, 1); flip coin (B, P, n); bit randint (B, P, n);
    direction coin (B, P, n).

    Args:
        pop_size: individuals per target (the paper's tuned 30).
        max_iters: generations.
        mutation_rate: per-bit mutation probability (the paper's tuned 1 %).
        crossover_rate: probability that a child is a blend rather than a copy of parent 1.
        tournament_size: k.
        blend_alpha: α of BLX-α.
        bits: bits per gene of the emulated binary code (25 ≈ scikit-opt's 1e-7 precision).
        **kwargs: see `PopulationSolver`.
    """

    def __init__(
        self,
        name: str = "ga",
        pop_size: int = 30,
        max_iters: int = 200,
        mutation_rate: float = 0.01,
        crossover_rate: float = 0.9,
        tournament_size: int = 3,
        blend_alpha: float = 0.5,
        bits: int = 25,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        _check_prob(mutation_rate=mutation_rate, crossover_rate=crossover_rate)
        self.mutation_rate, self.crossover_rate = float(mutation_rate), float(crossover_rate)
        self.tournament_size = option_int("tournament_size", tournament_size, 1)
        self.blend_alpha = option_float("blend_alpha", blend_alpha, 0.0)
        self.bits = option_int("bits", bits, 1)

    def init(self, pop, fit, bounds, gen):
        return PopState(pop, fit)

    def ask(self, state, bounds, it, gen):
        x, f = state
        (b, p, n), dev, dt = x.shape, x.device, x.dtype
        entrants = torch.randint(0, p, (b, p, 2, self.tournament_size), generator=gen, device=dev)
        f_ent = torch.gather(f, 1, entrants.reshape(b, -1)).reshape(entrants.shape)
        winners = torch.gather(entrants, 3, f_ent.argmin(dim=3, keepdim=True))[..., 0]  # (B, P, 2)
        parents = _take(x, winners)  # (B, P, 2, n)
        p1, p2 = parents[:, :, 0], parents[:, :, 1]
        a = self.blend_alpha
        u = torch.rand(b, p, n, generator=gen, dtype=dt, device=dev) * (1 + 2 * a) - a
        cross = torch.rand(b, p, 1, generator=gen, dtype=dt, device=dev) < self.crossover_rate
        child = torch.where(cross, p1 + u * (p2 - p1), p1)
        # a binary GA's bit flip, as scikit-opt's GA (which the paper used) mutates: a gene of
        # `bits` bits flips some bit with probability 1 - (1 - rate)^bits, and flipping bit k
        # moves it by ±span 2^-k, so the kicks span every scale from coarse to fine
        p_gene = 1.0 - (1.0 - self.mutation_rate) ** self.bits
        flip = torch.rand(b, p, n, generator=gen, dtype=dt, device=dev) < p_gene
        k = torch.randint(1, self.bits + 1, (b, p, n), generator=gen, device=dev).to(dt)
        down = torch.rand(b, p, n, generator=gen, dtype=dt, device=dev) < 0.5
        kick = torch.where(down, -1.0, 1.0) * torch.exp2(-k) * bounds.span
        return reflect(torch.where(flip, child + kick, child), bounds), state

    def tell(self, state, cand, fit):
        x = torch.cat([state.x, cand], dim=1)
        f = torch.cat([state.f, fit], dim=1)
        keep = torch.argsort(f, dim=1, stable=True)[:, : state.x.shape[1]]
        return PopState(_take(x, keep), torch.gather(f, 1, keep))


class DE(PopulationSolver):
    """Differential evolution, ``best1bin`` or ``rand1bin`` with synchronous (deferred) updates.

    Mutant ``v = base + F (x_r1 - x_r2)`` (base = the population's best for best1, x_r0 for
    rand1; r0, r1, r2 distinct and not the target individual), binomial crossover with
    ``recombination`` (one gene always from the mutant), reflected into the limits, then greedy
    one-to-one selection (a trial replaces its parent when not worse). The defaults are scipy's
    ``differential_evolution`` ones with ``updating="deferred"``; F dithers uniformly in
    ``mutation = (lo, hi)`` once per generation and target.

    Random draws per iteration, in order: F coin (B, 1, 1) (when dithering); index keys
    (B, P, P); crossover coin (B, P, n); forced gene randint(n) (B, P).

    Args:
        pop_size: individuals per target (the paper's tuned 20).
        max_iters: generations.
        strategy: ``"best1bin"`` or ``"rand1bin"``.
        mutation: F, a number or a (lo, hi) dither range.
        recombination: CR.
        **kwargs: see `PopulationSolver`.
    """

    _STRATEGIES = ("best1bin", "rand1bin")

    def __init__(
        self,
        name: str = "de",
        pop_size: int = 20,
        max_iters: int = 200,
        strategy: str = "best1bin",
        mutation: float | tuple[float, float] = (0.5, 1.0),
        recombination: float = 0.7,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        if strategy not in self._STRATEGIES:
            raise ValueError(f"strategy must be one of {self._STRATEGIES}, got {strategy!r}")
        if self.pop_size < 4:
            raise ValueError(f"DE needs pop_size >= 4, got {self.pop_size}")
        if isinstance(mutation, int | float):
            mutation = (mutation, mutation)
        mutation = tuple(option_float("mutation", m, 0.0, 2.0) for m in mutation)
        if len(mutation) != 2 or not 0 <= mutation[0] <= mutation[1] <= 2:
            raise ValueError(
                f"mutation must be F or (lo, hi) with 0 <= lo <= hi <= 2, got {mutation}"
            )
        _check_prob(recombination=recombination)
        self.strategy, self.mutation = strategy, mutation
        self.recombination = float(recombination)

    def init(self, pop, fit, bounds, gen):
        return PopState(pop, fit)

    def ask(self, state, bounds, it, gen):
        x, f = state
        (b, p, n), dev, dt = x.shape, x.device, x.dtype
        lo_f, hi_f = self.mutation
        if hi_f > lo_f:
            big_f = lo_f + (hi_f - lo_f) * torch.rand(b, 1, 1, generator=gen, dtype=dt, device=dev)
        else:
            big_f = torch.full((b, 1, 1), lo_f, dtype=dt, device=dev)
        keys = torch.rand(b, p, p, generator=gen, dtype=dt, device=dev)
        keys = keys + 2.0 * torch.eye(p, dtype=dt, device=dev)  # never pick yourself
        r = keys.argsort(dim=2)[:, :, :3]  # (B, P, 3) distinct donors
        donors = _take(x, r)  # (B, P, 3, n)
        if self.strategy == "best1bin":
            base = _take(x, f.argmin(dim=1, keepdim=True))  # (B, 1, n)
            mutant = base + big_f * (donors[:, :, 0] - donors[:, :, 1])
        else:
            mutant = donors[:, :, 0] + big_f * (donors[:, :, 1] - donors[:, :, 2])
        cross = torch.rand(b, p, n, generator=gen, dtype=dt, device=dev) < self.recombination
        forced = torch.randint(0, n, (b, p), generator=gen, device=dev)
        cross = cross | torch.nn.functional.one_hot(forced, n).bool()
        return reflect(torch.where(cross, mutant, x), bounds), state

    def tell(self, state, cand, fit):
        take = fit <= state.f
        return PopState(
            torch.where(take[..., None], cand, state.x), torch.where(take, fit, state.f)
        )


# ---------------------------------------------------------------------- simulated annealing
class SAState(NamedTuple):
    x: Tensor  # (B, P, n) chain states [rad]
    f: Tensor  # (B, P) [mm]
    log_u: Tensor  # (B, P) the pending Metropolis coins, log U(0, 1)
    log_t: Tensor  # (B,) log temperature
    k: Tensor  # (B,) temperature levels done
    best_f: Tensor  # (B,) best so far [mm]
    prev_best_f: Tensor  # (B,) best at the end of the previous level
    stay: Tensor  # (B,) levels without improvement


class SA(PopulationSolver):
    """Simulated annealing, the paper's Algorithm 1 with scikit-opt's fast schedule (SAFast).

    P independent Metropolis chains per target. At temperature T a move adds
    ``sign(r) T ((1 + 1/T)^|r| - 1) (hi - lo)`` with r ~ U(-1, 1) per joint (clamped to the
    limits: heavy-tailed, so it keeps exploring while narrowing) and is accepted when it is not
    worse or with probability ``exp(-ΔE / T)``. One iteration = one temperature level of
    ``chain_length`` moves per chain, then ``T = T_max exp(-c k^quench)`` with
    ``c = m e^(-n quench)``.
    A target stops when T < T_min or its best stayed the same (``isclose``) for more than
    ``max_stay_counter`` levels. Temperatures are kept as logarithms so T_min = 1e-50 works in
    float32 too.

    Budget: P x chain_length evaluations per level; the default 20 x 15 = 300 equals
    scikit-opt's single chain of L = 300, with 15 sequential steps instead of 300.

    Random draws per move, in order: r (B, P, n), u (B, P).

    Args:
        pop_size: chains per target.
        max_iters: temperature levels at most (T_min stops at 326 with the defaults).
        chain_length: moves per chain per level.
        t_max, t_min: the temperature range (the paper's tuned 100 and 1e-50).
        max_stay_counter: the paper's tuned 20.
        m, n, quench: the schedule constants.
        **kwargs: see `PopulationSolver`.
    """

    def __init__(
        self,
        name: str = "sa",
        pop_size: int = 20,
        max_iters: int = 400,
        chain_length: int = 15,
        t_max: float = 100.0,
        t_min: float = 1e-50,
        max_stay_counter: int = 20,
        m: float = 1.0,
        n: float = 1.0,
        quench: float = 1.0,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        _check_positive(t_max=t_max, t_min=t_min, m=m, quench=quench)
        option_float("n", n)
        if not t_min < t_max:
            raise ValueError(f"need t_min < t_max, got t_min={t_min}, t_max={t_max}")
        self.chain_length = option_int("chain_length", chain_length, 1)
        self.max_stay_counter = option_int("max_stay_counter", max_stay_counter, 0)
        self.steps_per_iter = self.chain_length
        self.t_max, self.t_min = float(t_max), float(t_min)
        self.quench = float(quench)
        self.c = float(m) * math.exp(-float(n) * self.quench)

    def init(self, pop, fit, bounds, gen):
        b, dev, dt = pop.shape[0], pop.device, pop.dtype
        best = fit.min(dim=1).values
        return SAState(
            pop,
            fit,
            torch.zeros_like(fit),
            torch.full((b,), math.log(self.t_max), dtype=dt, device=dev),
            torch.zeros(b, dtype=torch.long, device=dev),
            best,
            best,
            torch.zeros(b, dtype=torch.long, device=dev),
        )

    def ask(self, state, bounds, it, gen):
        x = state.x
        r = 2 * torch.rand(x.shape, generator=gen, dtype=x.dtype, device=x.device) - 1
        u = torch.rand(x.shape[:2], generator=gen, dtype=x.dtype, device=x.device)
        a = r.abs()
        log_t = state.log_t[:, None, None]
        # T ((1 + 1/T)^a - 1) = exp((1 - a) log T + a log(1 + T)) - T, finite for tiny T
        step = torch.exp((1 - a) * log_t + a * torch.log1p(log_t.exp())) - log_t.exp()
        cand = bounds.clamp(x + torch.sign(r) * step * bounds.span)
        return cand, state._replace(log_u=torch.log(u))

    def tell(self, state, cand, fit):
        d_e = fit - state.f
        inv_t = torch.exp(-state.log_t)[:, None]
        accept = (d_e < 0) | (state.log_u < -d_e * inv_t)
        return state._replace(
            x=torch.where(accept[..., None], cand, state.x),
            f=torch.where(accept, fit, state.f),
            best_f=torch.minimum(state.best_f, fit.min(dim=1).values),
        )

    def end_iter(self, state, it):
        k = state.k + 1
        log_t = math.log(self.t_max) - self.c * k.to(state.log_t.dtype) ** self.quench
        # numpy.isclose(new, old): scikit-opt's stay test
        same = (state.best_f - state.prev_best_f).abs() <= 1e-8 + 1e-5 * state.prev_best_f.abs()
        stay = torch.where(same, state.stay + 1, torch.zeros_like(state.stay))
        return state._replace(log_t=log_t, k=k, prev_best_f=state.best_f, stay=stay)

    def stopped(self, state):
        return (state.log_t < math.log(self.t_min)) | (state.stay > self.max_stay_counter)


# ---------------------------------------------------------------------- artificial fish swarm
class AFSAState(NamedTuple):
    x: Tensor  # (B, P, n) fish [rad]
    f: Tensor  # (B, P) [mm]
    visual: Tensor  # (B,) visual range [rad], decays by q per iteration
    target: Tensor  # (B, P, n) pending move target of the current behaviour
    move: Tensor  # (B, P) bool: the pending move goes towards target
    n_vis: Tensor  # (B, P) fish in sight in the current behaviour
    leader_f: Tensor  # (B, P) fitness of the best fish in sight (follow) [mm]
    phase: int  # 0 swarm probe, 1 swarm move, 2 follow probe, 3 follow move


class AFSA(PopulationSolver):
    """Artificial fish swarm (Li 2002), scikit-opt's variant, all fish moving synchronously.

    Each iteration every fish *swarms* (moves towards the centre of the fish within ``visual``
    when that centre is better and not crowded: ``f_centre · n < δ f``), then *follows* (towards
    the best fish in sight, same test); a fish that cannot do either *preys*: up to
    ``max_try_num`` random points within ``visual``, moving towards the first better one, or a
    random step within ``visual`` if none is better. Moves go ``x + step · U(0, 1) · (target - x)``.
    After each iteration the visual range shrinks by the factor q. scikit-opt moves the fish one
    at a time (each sees the others' new positions); here all fish of a behaviour move at once,
    which is what makes one batched FK call per phase possible (4 per iteration).

    Budget: P (2 · max_try_num + 5) evaluations per iteration.

    Random draws per iteration, in order: swarm phase: prey tries (B, P, M, n), random step
    (B, P, n); swarm move U(0, 1) (B, P, 1); follow phase: the same.

    Args:
        pop_size: fish per target (Table 3 tunes it to 1, where only preying is left).
        max_iters: iterations.
        max_try_num: prey attempts (the paper's MAS, 4).
        step: step fraction of a move towards a target (scikit-opt's 0.5).
        visual: initial visual range [rad] (the paper's 0.6).
        q: per-iteration decay of the visual range (the paper's 0.971).
        delta: crowding factor (scikit-opt's 0.5).
        **kwargs: see `PopulationSolver`.
    """

    steps_per_iter = 4

    def __init__(
        self,
        name: str = "afsa",
        pop_size: int = 1,
        max_iters: int = 300,
        max_try_num: int = 4,
        step: float = 0.5,
        visual: float = 0.6,
        q: float = 0.971,
        delta: float = 0.5,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        self.max_try_num = option_int("max_try_num", max_try_num, 1)
        _check_positive(step=step, visual=visual, q=q, delta=delta)
        self.step, self.visual, self.q, self.delta = (
            float(step),
            float(visual),
            float(q),
            float(delta),
        )

    def init(self, pop, fit, bounds, gen):
        b = fit.shape[0]
        full = lambda v: torch.full((b,), v, dtype=pop.dtype, device=pop.device)  # noqa: E731
        return AFSAState(
            pop,
            fit,
            full(self.visual),
            torch.zeros_like(pop),
            torch.zeros_like(fit, dtype=torch.bool),
            torch.zeros_like(fit),
            torch.zeros_like(fit),
            0,
        )

    def _in_sight(self, state: AFSAState) -> Tensor:
        """(B, P, P) bool: fish j is within fish i's visual range (and is not i)."""
        dist = torch.cdist(state.x, state.x)
        return (dist > 0) & (dist < state.visual[:, None, None])

    def ask(self, state, bounds, it, gen):
        x = state.x
        (b, p, n), dev, dt = x.shape, x.device, x.dtype
        if state.phase in (1, 3):
            r = torch.rand(b, p, 1, generator=gen, dtype=dt, device=dev)
            cand = x + self.step * r * (state.target - x)
            return bounds.clamp(torch.where(state.move[..., None], cand, x)), state
        sight = self._in_sight(state)
        n_vis = sight.sum(dim=2)  # (B, P)
        vis = state.visual[:, None, None, None]
        tries = x[:, :, None] + vis * (
            2 * torch.rand(b, p, self.max_try_num, n, generator=gen, dtype=dt, device=dev) - 1
        )
        wander = x + vis[:, :, 0] * (
            2 * torch.rand(b, p, n, generator=gen, dtype=dt, device=dev) - 1
        )
        probes = [tries, wander[:, :, None]]
        if state.phase == 0:
            centre = (sight.to(dt) @ x) / n_vis.clamp_min(1)[..., None].to(dt)
            probes.insert(0, centre[:, :, None])
            leader_x, leader_f = state.target, state.leader_f
        else:
            masked = torch.where(sight, state.f[:, None, :], torch.inf)
            leader_f, leader = masked.min(dim=2)
            leader_x = _take(x, leader)
        cand = bounds.clamp(torch.cat(probes, dim=2))  # (B, P, K, n)
        return cand, state._replace(n_vis=n_vis, target=leader_x, leader_f=leader_f)

    def tell(self, state, cand, fit):
        phase = state.phase
        if phase in (1, 3):
            x = torch.where(state.move[..., None], cand, state.x)
            f = torch.where(state.move, fit, state.f)
            return state._replace(x=x, f=f, phase=(phase + 1) % 4)
        m = self.max_try_num
        if phase == 0:
            leader_x, leader_f = cand[:, :, 0], fit[:, :, 0]
            cand, fit = cand[:, :, 1:], fit[:, :, 1:]
        else:
            leader_x, leader_f = state.target, state.leader_f
        f_now = state.f
        social = (state.n_vis > 0) & (leader_f * state.n_vis < self.delta * f_now)
        found = fit[:, :, :m] < f_now[..., None]  # (B, P, M)
        first = found.to(torch.int8).argmax(dim=2)  # first better try (0 when none)
        prey_x = torch.gather(
            cand[:, :, :m], 2, first[:, :, None, None].expand(-1, -1, 1, cand.shape[-1])
        )[:, :, 0]
        preyed = found.any(dim=2)
        target = torch.where(social[..., None], leader_x, prey_x)
        move = social | preyed
        # a fish with neither a leader nor a better try wanders, and its wander is already scored
        x = torch.where(move[..., None], state.x, cand[:, :, m])
        f = torch.where(move, f_now, fit[:, :, m])
        return state._replace(x=x, f=f, target=target, move=move, phase=phase + 1)

    def end_iter(self, state, it):
        return state._replace(visual=state.visual * self.q)

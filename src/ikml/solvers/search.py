"""One core for every batched iterative solver: Newton, CCD and the population methods.

The shape is theseus' ``optimize -> _optimize_impl`` with evotorch's ask/tell state: a method
supplies how a search starts (`IterativeSolver.init`) and one iteration (`IterativeSolver.step`),
each returning the candidates it evaluated; this class owns everything else, once:

- inputs: validation, seeds -> start points (B, S, n), the generator, grad mode, threads;
- the working set: targets still searching; when at most half of them are, the finished ones
  leave the working tensors (one ``index_select`` per halving) and are written back at the end;
- the ranking: per target the best candidate so far, converged first, then the lower
  `IKProblem.score`; a target stops when its best is converged (or its method says so);
- restart rounds (``retries``) on the targets still unsolved, from fresh seeds;
- the history: the best position error per target after the start and after every iteration,
  iterations counted across rounds; the callback replays it; iterations (B,) count steps;
- timing, chunking of very large batches, and the final `IKResult`.

A method's state is a NamedTuple whose tensor fields all lead with the working batch B (that is
how the core selects rows); everything else lives on the solver. Candidates are evaluated with
`IterativeSolver.evaluate`, the one error function (`ikml.scoring.pose_errors`), unless a method
gets the errors from its own residual (Newton).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from ikml import kernels
from ikml.inputs import check_kind
from ikml.options import option_float, option_int, parse_dtype
from ikml.problem import DEFAULT_ROT_WEIGHT, IKProblem
from ikml.result import Outcome
from ikml.scoring import pose_errors
from ikml.solvers.protocol import Call, SolverBase
from ikml.solvers.timing import Stopwatch

__all__ = ["Candidates", "IterativeSolver", "uniform_seeds"]

CHUNK_TARGETS = 1 << 16  # targets per pass of the torch loop: bounds its memory, not its speed


class Candidates(NamedTuple):
    """What one iteration evaluated: q (B, K, n) [rad], err_m (B, K), rot_rad (B, K) or None."""

    q: Tensor
    err_m: Tensor
    rot_rad: Tensor | None


class _Best(NamedTuple):
    q: Tensor  # (B, n)
    err_m: Tensor  # (B,)
    rot_rad: Tensor | None  # (B,)
    converged: Tensor  # (B,)


def uniform_seeds(
    problem: IKProblem, b: int, s: int, dtype: torch.dtype, generator: torch.Generator | None
) -> Tensor:
    """(b, s, n) joint vectors uniform within the limits, on the targets' device."""
    robot = problem.robot
    q = robot.sample_q(b * s, generator, dtype=dtype, device=problem.targets.device)
    return q.reshape(b, s, robot.dof)


class IterativeSolver(SolverBase):
    """The shared loop. Subclasses implement `init` and `step` (and may override `start`,
    `restart`, `stopped`, or `run` for a compiled solve of the same method).

    Args:
        name: shown in tables.
        max_iters: iterations per round.
        n_seeds: start points per target when no seeds are given.
        retries: start points per target of each restart round on the targets still unsolved
            (``[]``: single shot).
        rot_weight: metres of score per radian of orientation error (pose and axis targets).
        dtype: ``"float64"`` or ``"float32"``: the precision of the search.
        compact: drop finished targets from the working tensors whenever half of them are done.
        callback: ``callback(iteration, best_err_mm (B,))`` once per iteration (counted across
            rounds), replayed from the history after the solve.
        differentiable: keep the iterations on the autograd graph.
        threads: torch intra-op threads for the solve; None = the policy of `ikml.kernels`.
        seeds_per_round: given seeds (B, S, n) are searched this many at a time, in their order,
            a round each on the targets still unsolved, before the restart rounds: a predictor's
            ranked hypotheses are then tried best first, and the later ones cost nothing where
            the first converges. None: all S together in the first round.
        seed_round_iters: iterations of each round of given seeds (None: max_iters).
        seed_round_contraction: ρ in [0, 1]: past ``seed_round_iters`` iterations a round of
            given seeds goes on, up to ``max_iters``, while each iteration multiplies its best
            pose score (err + rot_weight · rot over the round's seeds) by less than ρ; 0: off.
    """

    #: the target kinds this method solves (`IKProblem.kind`)
    kinds: tuple[str, ...] = ("position", "pose", "axis")
    #: whether it starts from given seeds (a `Pipeline` hands seeds on to the first that does)
    uses_seeds = True
    #: whether its result is never worse than its best seed (every start point is scored as a
    #: candidate): a `Pipeline` then needs no merge with the stage before
    keeps_seeds = True
    #: the torch loop's time bound per call [ms] (None: none), checked between iterations and
    #: restart rounds; a method that takes the option sets it (`LeastSquaresRefiner`)
    max_time_ms: float | None = None

    def __init__(
        self,
        name: str,
        max_iters: int,
        n_seeds: int | None = 1,
        retries: tuple[int, ...] | list[int] = (),
        rot_weight: float = DEFAULT_ROT_WEIGHT,
        dtype: str = "float64",
        compact: bool = True,
        callback: Callable[[int, Tensor], None] | None = None,
        differentiable: bool = False,
        threads: int | None = None,
        seeds_per_round: int | None = None,
        seed_round_iters: int | None = None,
        seed_round_contraction: float = 0.0,
    ) -> None:
        self.name = name
        self.seeds_per_round = (
            None if seeds_per_round is None else option_int("seeds_per_round", seeds_per_round, 1)
        )
        self.seed_round_iters = (
            None
            if seed_round_iters is None
            else option_int("seed_round_iters", seed_round_iters, 1)
        )
        self.seed_round_contraction = option_float(
            "seed_round_contraction", seed_round_contraction, 0.0, 1.0
        )
        self.max_iters = option_int("max_iters", max_iters, 1)
        self.n_seeds = None if n_seeds is None else option_int("n_seeds", n_seeds, 1)
        self.retries = [option_int("retries", r, 1) for r in retries]
        self.rot_weight = option_float("rot_weight", rot_weight, 0.0, low_open=True)
        self.dtype = parse_dtype(dtype)
        self.compact = bool(compact)
        self.callback = callback
        self.differentiable = bool(differentiable)
        self.threads = None if threads is None else option_int("threads", threads, 1)

    # ------------------------------------------------------------------ the method (hooks)
    def init(
        self, problem: IKProblem, targets: Tensor, x0: Tensor, gen: torch.Generator | None
    ) -> tuple[NamedTuple, Candidates]:
        """The state of a search from x0 (B, S, n) towards targets (B, ...), and the candidates
        it evaluated (at least the start points)."""
        raise NotImplementedError

    def step(
        self,
        problem: IKProblem,
        targets: Tensor,
        state: NamedTuple,
        it: int,
        gen: torch.Generator | None,
    ) -> tuple[NamedTuple, Candidates]:
        """One iteration (``it`` 0-based within the round) on the working set."""
        raise NotImplementedError

    def stopped(self, state: NamedTuple) -> Tensor | None:
        """(B,) bool: targets whose own stopping rule fired (None: only tolerance/max_iters)."""
        return None

    def start(
        self, problem: IKProblem, seeds: Tensor | None, gen: torch.Generator | None
    ) -> Tensor:
        """The start points (B, S, n): the validated seeds, else uniform within the limits."""
        if seeds is not None:
            return seeds
        return self.uniform(problem, problem.batch_size, self.n_seeds or 1, gen)

    def restart(
        self, problem: IKProblem, first: Tensor, k: int, gen: torch.Generator | None
    ) -> Tensor:
        """Start points (b, k, n) of a restart round for targets whose first start was first."""
        return self.uniform(problem, first.shape[0], k, gen)

    # ------------------------------------------------------------------ helpers for methods
    def uniform(self, problem: IKProblem, b: int, s: int, gen: torch.Generator | None) -> Tensor:
        """(b, s, n) joint vectors uniform within the limits, in the solve's dtype."""
        return uniform_seeds(problem, b, s, self.dtype, gen)

    def evaluate(self, problem: IKProblem, targets: Tensor, q: Tensor) -> Candidates:
        """The errors of candidates q (B, K, n) against their targets (B, ...)."""
        b, k, n = q.shape
        rep = targets.repeat_interleave(k, dim=0) if k > 1 else targets
        err, rot = pose_errors(problem.robot, q.reshape(b * k, n), rep, problem.tool_axis)
        return Candidates(q, err.reshape(b, k), None if rot is None else rot.reshape(b, k))

    # ------------------------------------------------------------------ the loop
    def run(self, call: Call) -> Outcome:
        """Search from the call's seeds (B, S, n), or from `start` points; restart the unsolved.
        The torch loop, in tensors (a host call's arrays become CPU tensors, zero-copy)."""
        problem = call.torch_problem()
        check_kind(problem.kind, self.kinds, self.name)
        seeds = call.torch_seeds(self.dtype)
        gen = call.torch_generator()
        rows = problem.batch_size * (seeds.shape[1] if seeds is not None else self.n_seeds or 1)
        grad = torch.enable_grad() if self.differentiable else torch.no_grad()
        ms = self.max_time_ms
        deadline_s = None if ms is None else time.monotonic() + ms * 1e-3  # the whole call's
        with grad, kernels.torch_threads(kernels.threads_for(rows, self.threads)):
            b = problem.batch_size
            if b <= CHUNK_TARGETS:
                out = self._solve_torch(problem, seeds, gen, deadline_s)
            else:
                out = _concat([
                    self._solve_torch(problem.rows(slice(lo, lo + CHUNK_TARGETS)),
                                      None if seeds is None else seeds[lo : lo + CHUNK_TARGETS],
                                      gen, deadline_s)
                    for lo in range(0, b, CHUNK_TARGETS)
                ])  # fmt: skip
        self.replay(out)
        return out

    def replay(self, out: Outcome) -> None:
        """The callback, once per iteration, from the outcome's history."""
        if self.callback is not None and out.history_m is not None:
            hist = out.history_m
            hist = torch.from_numpy(hist) if not isinstance(hist, Tensor) else hist
            for it, row in enumerate(hist * 1000.0):
                self.callback(it, row)

    def _solve_torch(self, problem: IKProblem, seeds, gen, deadline_s=None) -> Outcome:
        watch = Stopwatch(problem.targets.device)
        record = problem.history or self.callback is not None
        with watch(self.name):
            targets = problem.targets.to(self.dtype)
            x0 = self.start(problem, seeds, gen)
            group, cap, soft = x0.shape[1], self.max_iters, None
            if seeds is not None:
                group = min(group, self.seeds_per_round or group)
                cap = self.seed_round_iters or cap
                if self.seed_round_contraction > 0 and self.max_iters > cap:
                    cap, soft = self.max_iters, cap  # on while contracting (`_round`)
            best, iters, trace = self._round(problem, targets, x0[:, :group], gen, record,
                                             deadline_s, cap, soft)  # fmt: skip
            history = [torch.stack(trace)] if record else []
            # the later groups of the given seeds, then the restart rounds (-k: k fresh seeds)
            rounds = [*range(group, x0.shape[1], group), *(-k for k in self.retries)]
            for r in rounds:
                todo = (~best.converged).nonzero()[:, 0]
                if todo.numel() == 0 or _past(deadline_s):
                    break
                if r >= 0:
                    fresh, cap_r, soft_r = x0[todo, r : r + group], cap, soft
                else:
                    fresh = self.restart(problem, x0[todo, 0], -r, gen)
                    cap_r, soft_r = self.max_iters, None
                sub, it_r, trace_r = self._round(problem, targets[todo], fresh, gen, record,
                                                 deadline_s, cap_r, soft_r)  # fmt: skip
                old = _Best(*(None if t is None else t[todo] for t in best))
                take = problem.better(sub.err_m, sub.rot_rad, old.err_m, old.rot_rad,
                                      self.rot_weight)  # fmt: skip
                best = _Best(*(None if t is None else t.index_copy(0, todo[take], s[take])
                               for t, s in zip(best, sub)))  # fmt: skip
                iters = iters.index_add(0, todo, it_r)
                if record:
                    # every target of this round used all of the last round's iterations, so
                    # rounds stack along the iteration axis; the others hold their last value
                    last = history[-1][-1]  # (3, B)
                    block = last.expand(len(trace_r), -1, -1).clone()
                    block[:, :, todo] = _ranked_min(last[:, todo], torch.stack(trace_r))
                    history.append(block)
        hist_m = torch.cat(history)[:, 2].double() if record else None
        q = best.q
        q64 = q.detach().double()
        if self.dtype == torch.float64 and problem.scene is None:
            err = best.err_m.detach()
            rot = None if best.rot_rad is None else best.rot_rad.detach()
        else:  # float32 searches, and the penalised errors of a scene: scored in float64
            err, rot = problem.errors(q64)
        success = problem.converged(err, rot) & problem.robot.within_limits(q64)
        dist = problem.distances(q64)
        if dist is not None:
            dist = dist.to(success.device)
            success = success & (dist >= problem.scene.margin_m)
        return Outcome(q, err, rot, success, iters, watch.times_s, None, hist_m, dist)

    def _round(
        self, problem: IKProblem, targets: Tensor, x0: Tensor, gen, record: bool,
        deadline_s: float | None = None, max_iters: int | None = None, soft: int | None = None,
    ) -> tuple[_Best, Tensor, list[Tensor]]:  # fmt: skip
        """One search of targets (B, ...) from x0 (B, S, n): the best per target, the steps each
        took, and after the start and after every iteration the best's (3, B) [converged, score,
        err_m]. Past ``deadline_s`` (`time.monotonic`) no further iteration starts; at most
        ``max_iters`` iterations (None: the solver's); from iteration ``soft`` on (None: never)
        a target takes the next only where its seeds' best pose score of the last iteration
        is below ``seed_round_contraction`` times the one before."""
        b, dev = x0.shape[0], x0.device
        state, cand = self.init(problem, targets, x0, gen)
        first = _Best(x0[:, 0], *(torch.full((b,), math.inf, dtype=x0.dtype, device=dev),) * 2,
                      torch.zeros(b, dtype=torch.bool, device=dev))  # fmt: skip
        if cand.rot_rad is None:
            first = first._replace(rot_rad=None)
        ones = torch.ones(b, dtype=torch.bool, device=dev)
        best = self._fold(problem, first, cand, ones)
        active = ~best.converged
        iters = torch.zeros(b, dtype=torch.long, device=dev)
        # the working set: rows[i] is the target of working row i; `out` holds every target
        rows, out, out_iters = torch.arange(b, device=dev), best, iters
        trace = [_trace_row(best, problem, self.rot_weight)] if record else []
        # the round's best pose score now and one iteration before, where the rule needs it
        track = soft is not None
        m_now = self._pose_score(cand) if track else None
        m_prev = torch.full_like(m_now, math.inf) if track else None
        for it in range(self.max_iters if max_iters is None else max_iters):
            if track and it >= soft:
                active = active & (m_now < self.seed_round_contraction * m_prev)
            n_active = int(active.sum())
            if n_active == 0 or _past(deadline_s):
                break
            if self.compact and 2 * n_active <= active.shape[0]:
                out, out_iters = _write_back(out, best, rows), out_iters.index_copy(0, rows, iters)
                keep = active.nonzero()[:, 0]
                state = _select(state, keep, active.shape[0])
                rows, targets, iters, active = (t[keep] for t in (rows, targets, iters, active))
                if track:
                    m_now, m_prev = m_now[keep], m_prev[keep]
                best = _Best(*(None if t is None else t[keep] for t in best))
            state, cand = self.step(problem, targets, state, it, gen)
            if track:
                m_prev, m_now = m_now, self._pose_score(cand)
            best = self._fold(problem, best, cand, active)
            iters = iters + active.long()
            active = active & ~best.converged
            stop = self.stopped(state)
            if stop is not None:
                active = active & ~stop
            if record:
                trace.append(_trace_row(_write_back(out, best, rows), problem, self.rot_weight))
        return _write_back(out, best, rows), out_iters.index_copy(0, rows, iters), trace

    def _pose_score(self, cand: Candidates) -> Tensor:
        """(B,) the best err + rot_weight · rot of each target's candidates (no collision
        term: the compiled loop's round rule)."""
        score = cand.err_m if cand.rot_rad is None else cand.err_m + self.rot_weight * cand.rot_rad
        return score.detach().amin(dim=1)

    def _fold(self, problem: IKProblem, best: _Best, cand: Candidates, active: Tensor) -> _Best:
        """Each active target's best candidate of this iteration, if it beats the best so far."""
        # colliding candidates rank after free ones and never converge: their targets restart
        # (the torch loop's collision awareness; the compiled loop steps away from contacts)
        errs = cand.err_m
        if problem.scene is not None:
            errs = errs + problem.collision_penalty(cand.q.detach(), 1.0).to(errs)
        pick = problem.best_of(errs, cand.rot_rad, self.rot_weight)
        ar = torch.arange(pick.shape[0], device=pick.device)
        q, err = cand.q[ar, pick], errs[ar, pick]
        rot = None if cand.rot_rad is None else cand.rot_rad[ar, pick]
        take = active & problem.better(err, rot, best.err_m, best.rot_rad, self.rot_weight)
        return _Best(
            torch.where(take[:, None], q, best.q),
            torch.where(take, err, best.err_m),
            None if rot is None else torch.where(take, rot, best.rot_rad),
            best.converged | (take & problem.converged(err, rot)),
        )


def _past(deadline_s: float | None) -> bool:
    return deadline_s is not None and time.monotonic() > deadline_s


def _select(state: NamedTuple, keep: Tensor, b: int) -> NamedTuple:
    """The working rows ``keep`` of a state (every tensor field leads with the batch b)."""
    fields = [
        f.index_select(0, keep) if isinstance(f, Tensor) and f.shape[:1] == (b,) else f
        for f in state
    ]
    return type(state)(*fields)


def _write_back(out: _Best, best: _Best, rows: Tensor) -> _Best:
    return _Best(*(None if o is None else o.index_copy(0, rows, w) for o, w in zip(out, best)))


def _trace_row(best: _Best, problem: IKProblem, w: float) -> Tensor:
    """(3, B) [converged, score, err_m]: what a history row needs to combine rounds by rank."""
    score = problem.score(best.err_m, best.rot_rad, w)
    return torch.stack([best.converged.to(score.dtype), score, best.err_m])


def _ranked_min(prev: Tensor, rows: Tensor) -> Tensor:
    """Per iteration, the better of a target's previous best prev (3, b) and its row of this
    round rows (T, 3, b): converged first, then the lower score."""
    p, r = prev[None], rows
    take = ((r[:, 0] > p[:, 0]) | ((r[:, 0] == p[:, 0]) & (r[:, 1] < p[:, 1])))[:, None]
    return torch.where(take, r, p)


def _concat(parts: list[Outcome]) -> Outcome:
    """Outcomes of consecutive chunks of one batch as one (histories padded by each target's
    last value; times added)."""
    hist = None
    if all(p.history_m is not None for p in parts):
        t_max = max(p.history_m.shape[0] for p in parts)
        hist = torch.cat(
            [torch.cat([h, h[-1:].expand(t_max - h.shape[0], -1)])
             for h in (p.history_m for p in parts)], dim=1)  # fmt: skip
    times: dict[str, float] = {}
    for p in parts:
        for k, v in p.times_s.items():
            times[k] = times.get(k, 0.0) + v

    def cat(i: int):
        return None if parts[0][i] is None else torch.cat([p[i] for p in parts])

    return Outcome(cat(0), cat(1), cat(2), cat(3), cat(4), times, None, hist)

"""`Pipeline`: solvers in sequence (hybrids such as DTNR), itself a solver."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from ikml.result import Outcome
from ikml.solvers.protocol import Call, Solver, SolverBase, as_method

__all__ = ["Pipeline"]


class Pipeline(SolverBase):
    """Solvers in sequence: stage i's best q per target seeds stage i+1. Itself a `Solver`.

    A one-shot stage that proposes several ranked candidates per target
    (`IKResult.candidates`: a predictor's k nearest rows, a net's hypotheses) seeds the next
    stage with all of them (a refiner runs them in lockstep and stops at the first that
    converges).

    Per target, the pipeline keeps the best candidate seen at any stage (`IKProblem.better`,
    with the later stage's own ``rot_weight``), so adding a stage never makes a target worse.
    Iterations add up; histories concatenate along T.

    Given seeds (B, S, n) are shown to the first stage, and, when that stage cannot start from
    seeds (a predictor, ``uses_seeds = False``), handed on with its best q to the first stage
    that can: a predictor-plus-refiner hybrid refines the prediction and the given seeds
    together, and a seed that already solves its target comes back with 0 iterations.

    Args:
        stages: the solvers, first to last; or a mapping ``{"0": first, "1": second, ...}``,
            ordered by its integer keys (how Hydra composes stages from ``solver/`` configs).
        name: shown in tables (``"dtnr"``).
    """

    def __init__(self, stages: Sequence[Solver] | Mapping[str, Solver], name: str = "pipeline"):
        if isinstance(stages, Mapping):
            try:
                order = sorted(stages, key=int)
            except ValueError as exc:
                raise ValueError(f"stage keys must be integers, got {list(stages)}") from exc
            stages = [stages[k] for k in order]
        if not stages:
            raise ValueError("a Pipeline needs at least one stage")
        for i, stage in enumerate(stages):
            if not isinstance(stage, Solver):
                raise TypeError(f"stage {i} ({type(stage).__name__}) is not a Solver")
        self.stages = [as_method(stage) for stage in stages]
        self.name = name
        self.tracks_seeds = self.stages[-1].tracks_seeds and self.stages[-1].uses_seeds
        self._keys = [f"{i}:{stage.name}" for i, stage in enumerate(self.stages)]
        # a predictor and the refiner it seeds, as one compiled call where both can (the
        # hooks `SolverBase.compiled_seeds` and `run_from_compiled`, overridden by
        # `PredictorSolver` and `LeastSquaresRefiner`)
        self._fused = (
            len(self.stages) == 2
            and type(self.stages[0]).compiled_seeds is not SolverBase.compiled_seeds
            and type(self.stages[1]).run_from_compiled is not SolverBase.run_from_compiled
        )
        self._fused_key = "+".join(self._keys)
        # a stage's result needs scoring only where the merge after it compares it: not when
        # the next stage starts from it and is never worse than its seeds
        self._merges = [True] + [s.uses_seeds and s.keeps_seeds for s in self.stages[1:]]
        # whether each stage's outcome is scored, by whether the caller asks for scores: where a
        # merge compares it, and the last stage where the caller asks
        last = len(self.stages) - 1
        self._scored = {
            asked: [
                (asked if i == last else not self._merges[i + 1]) or not self._merges[i]
                for i in range(last + 1)
            ]
            for asked in (False, True)
        }

    def run(self, call: Call) -> Outcome:
        if self._fused:
            # one compiled call where both stages can: the result of the loop below, without
            # the Python between the stages (most of a one-target hybrid's time)
            seeds = self.stages[0].compiled_seeds(call)
            out = None if seeds is None else self.stages[1].run_from_compiled(
                call, seeds, self._fused_key)  # fmt: skip
            if out is not None:
                return out
        pending = call.seeds  # given seeds, until a stage that uses seeds has taken them
        best: Outcome | None = None
        handoff = None  # (B, S, n) what the previous stage hands on
        iterations = None
        zero_so_far = True  # only one-shot stages so far: no iterations to add
        histories = []
        times: dict[str, float] = {}
        scored = self._scored[call.scored]
        # one call for every stage, its seeds and scoring set per stage (a stage keeps no
        # reference to its call once it returns)
        stage_call = call.with_seeds(pending, scored[0])
        for i, (key, stage) in enumerate(zip(self._keys, self.stages)):
            if best is not None:
                stage_call.seeds = handoff if pending is None else _cat(handoff, pending)
                stage_call.scored = scored[i]
            start = time.perf_counter()
            out = stage.run(stage_call)
            times[key] = time.perf_counter() - start
            if call.host != isinstance(out.q, np.ndarray):
                out = out.host() if call.host else out.torch(_device(call))
            if stage.uses_seeds:
                pending = None
            if iterations is None or zero_so_far:
                iterations = out.iterations
            elif not stage.one_shot:
                iterations = iterations + out.iterations
            zero_so_far = zero_so_far and stage.one_shot
            if out.history_m is not None:
                histories.append(out.history_m)
            # a stage that starts from the best so far and keeps its best seed holds the merge
            merged = best is None or (i > 0 and self._merges[i])
            best = out if merged else _better(call, best, out, stage.rot_weight)
            # its ranked candidates when this stage's result is the best so far (they hold it)
            handoff = (
                out.candidates if out.candidates is not None and best is out else best.q[:, None]
            )
            if handoff.dtype != _F64[call.host]:
                handoff = _as_float64(handoff)
        assert best is not None
        history = None
        if histories:
            history = np.concatenate(histories) if call.host else torch.cat(histories)
        return Outcome(best.q, best.err_m, best.rot_rad, best.success, iterations, times,
                       best.candidates, history)  # fmt: skip


_F64 = {True: np.float64, False: torch.float64}


def _device(call: Call) -> torch.device:
    return call.problem.targets.device


def _cat(a, b):
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        return np.concatenate([a, b], axis=1)
    dev = b.device if isinstance(b, torch.Tensor) else a.device
    a, b = (torch.as_tensor(x, device=dev) for x in (a, b))
    return torch.cat([a, b.to(a.dtype)], dim=1)


def _as_float64(x):
    if isinstance(x, np.ndarray):
        return x if x.dtype == np.float64 else x.astype(np.float64)
    x = x.detach()
    return x if x.dtype == torch.float64 else x.to(torch.float64)


def _better(call: Call, old: Outcome, new: Outcome, rot_weight: float) -> Outcome:
    """Per target, the outcome that succeeds, else the one with the lower `IKProblem.score`
    (ties go to the later stage)."""
    problem = call.problem
    take = (new.success & ~old.success) | (
        (new.success == old.success)
        & (
            problem.score(new.err_m, new.rot_rad, rot_weight)
            <= problem.score(old.err_m, old.rot_rad, rot_weight)
        )
    )
    if bool(take.all()):  # the usual case: a refiner is never worse than its seeds
        return new
    where = np.where if isinstance(take, np.ndarray) else torch.where
    q_old = old.q if old.q.dtype == new.q.dtype else _as_float64(old.q)
    rot = None
    if new.rot_rad is not None and old.rot_rad is not None:
        rot = where(take, new.rot_rad, old.rot_rad)
    return Outcome(
        where(take[:, None], new.q, q_old),
        where(take, new.err_m, old.err_m),
        rot,
        where(take, new.success, old.success),
        new.iterations,
        new.times_s,
    )

"""One protocol for everything that maps targets (+ optional seeds) to joint vectors."""

from __future__ import annotations

import math
import numbers
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.problem import DEFAULT_ROT_WEIGHT, IKProblem
from ikml.result import IKResult

__all__ = [
    "HostOut",
    "HostPath",
    "Pipeline",
    "Solver",
    "Stopwatch",
    "check_generator",
    "check_inputs",
    "check_kind",
    "check_seeds",
    "draw_seed",
    "host_path_of",
    "option_float",
    "option_int",
    "parse_dtype",
    "uniform_seeds",
]


@runtime_checkable
class Solver(Protocol):
    """Predictors, refiners, metaheuristics and hybrids all look like this.

    ``solve`` must not mutate its inputs and returns tensors on ``problem.targets``' device.
    ``seeds`` (B, S, n) or (B, n) [rad] are initial configurations (an initial population for
    population methods). Every solver validates seeds and generator through `check_inputs`.
    A solver that cannot start from seeds sets ``uses_seeds = False`` (a `Pipeline` then hands
    them on to its next stage as well).
    """

    name: str

    def solve(
        self,
        problem: IKProblem,
        seeds: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> IKResult: ...


class HostOut(NamedTuple):
    """What a solver's host path (`host_path_of`) returns for B targets, as numpy arrays.

    ``err_m``, ``rot_rad`` and ``success`` are those of this very q (float64 FK; success =
    converged and within the limits), or None where the path was asked not to score.
    """

    q: np.ndarray  # (B, n) [rad] float64
    err_m: np.ndarray | None  # (B,) [m]
    rot_rad: np.ndarray | None  # (B,) [rad]; None for position targets
    success: np.ndarray | None  # (B,) bool
    iterations: np.ndarray  # (B,) int64
    times_s: dict[str, float]


#: ``path(targets, seeds, draw) -> HostOut``: targets (B, 3) / (B, 12) (pose rows [R | p]
#: flattened) / (B, 6) float64, validated; seeds (B, S, n) float64 validated and clamped, or
#: None; ``draw()`` the next 63-bit integer of the call's generator (`draw_seed`).
HostPath = Callable[[np.ndarray, "np.ndarray | None", Callable[[], int]], HostOut]


def host_path_of(
    solver: Any, problem: IKProblem, seeded: bool = False, scored: bool = True
) -> HostPath | None:
    """A solver's solve on host numpy arrays for problems like ``problem`` (its robot, target
    kind, tolerances and tool axis), or None where it has none.

    The tensor API costs ~1 µs per op and a dozen ops per call around a one-target solve of a
    few microseconds; a host path runs the same algorithm, with the same random draws, on
    arrays (`ikml.IK`, and the stages of a `Pipeline`). Solvers offer one by a method
    ``host_path(problem, seeded, scored)``: ``seeded`` whether calls will give seeds,
    ``scored`` whether the caller needs the errors of the result (a predictor followed by a
    refiner does not). It returns None, never raises, for what it cannot take: the caller then
    uses ``solve``, which raises what there is to raise.
    """
    make = getattr(solver, "host_path", None)
    if make is None or problem.targets.device.type != "cpu" or not kernels.available():
        return None
    return make(problem, seeded, scored)


def draw_seed(generator: torch.Generator | None) -> int:
    """One 63-bit integer from the generator (torch's default one when None): a compiled
    solver's random seed, so the same generator state gives the same random start points."""
    return int(torch.randint(0, 2**63 - 1, (1,), generator=generator, dtype=torch.int64))


def check_seeds(problem: IKProblem, seeds: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    """Validate seeds and bring them to (B, S, n) in ``dtype`` on the targets' device.

    Raises ValueError naming the problem: wrong shape, non-finite values, outside the limits.
    """
    if seeds is None:
        return None
    robot, b = problem.robot, problem.batch_size
    if not isinstance(seeds, Tensor):
        raise TypeError(f"seeds must be a torch.Tensor, got {type(seeds).__name__}")
    if seeds.ndim == 2:
        seeds = seeds[:, None, :]
    if seeds.ndim != 3 or seeds.shape[0] != b or seeds.shape[2] != robot.dof or seeds.shape[1] < 1:
        raise ValueError(
            f"seeds must be (B, {robot.dof}) or (B, S, {robot.dof}) with B = {b}, "
            f"got {tuple(seeds.shape)}"
        )
    if not seeds.is_floating_point():
        raise ValueError(f"seeds must be a float tensor, got dtype {seeds.dtype}")
    dev = problem.targets.device
    if (
        seeds.device.type == "cpu" == dev.type
        and seeds.dtype in _HOST
        and not seeds.requires_grad
        and kernels.available()
    ):
        # one compiled pass: a one-target solve costs microseconds, a numpy or torch op one
        arr = np.ascontiguousarray(seeds.numpy().reshape(-1, robot.dof))
        clamped, bad = _clamp_checked()(arr, *robot.limit_bounds(arr.dtype, 1e-6),
                                        *robot.limit_bounds(arr.dtype))  # fmt: skip
        if bad >= 0:
            if not np.isfinite(arr).all():
                raise ValueError("seeds has non-finite values")
            inside = robot.within_limits(seeds, tol_rad=1e-6)
            _outside(robot, seeds, inside)
        out = torch.from_numpy(clamped.reshape(seeds.shape))
        return out if out.dtype == dtype else out.to(dtype)
    if not bool(torch.isfinite(seeds).all()):
        raise ValueError("seeds has non-finite values")
    inside = robot.within_limits(seeds, tol_rad=1e-6)
    if not bool(inside.all()):
        _outside(robot, seeds, inside)
    return robot.clamp(seeds.to(device=dev, dtype=dtype))


_HOST = (torch.float32, torch.float64)
_CLAMP = None


def _clamp_checked():
    """`ikml.kernels.chain.clamp_checked`, imported once (numba loads on first use)."""
    global _CLAMP
    if _CLAMP is None:
        from ikml.kernels.chain import clamp_checked

        _CLAMP = clamp_checked
    return _CLAMP


def _outside(robot, seeds: Tensor, inside: Tensor) -> None:
    bt, st = (~inside).nonzero()[0].tolist()
    raise ValueError(
        f"seeds[{bt}, {st}] = {seeds[bt, st].tolist()} is outside the joint limits "
        f"{robot.limits.tolist()}"
    )


_DTYPES = {"float64": torch.float64, "float32": torch.float32}


def parse_dtype(name: str) -> torch.dtype:
    """A solver's working precision from its config name (``"float64"`` or ``"float32"``)."""
    if name not in _DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {name!r}")
    return _DTYPES[name]


def check_generator(problem: IKProblem, generator: torch.Generator | None) -> None:
    """Refuse anything but a ``torch.Generator`` (or None) on the targets' device (torch would
    fail deep inside)."""
    if generator is None:
        return
    if not isinstance(generator, torch.Generator):
        raise TypeError(
            f"generator must be a torch.Generator or None, got {type(generator).__name__}; "
            "e.g. torch.Generator().manual_seed(0)"
        )
    dev = problem.targets.device
    if generator.device != dev:
        raise ValueError(f"generator is on {generator.device}, targets on {dev}")


def check_inputs(
    problem: IKProblem,
    seeds: Tensor | None,
    generator: torch.Generator | None,
    dtype: torch.dtype,
) -> Tensor | None:
    """The one input check every solver runs first: the generator (`check_generator`) and the
    seeds (`check_seeds`); returns the seeds as (B, S, n) in ``dtype``, or None."""
    check_generator(problem, generator)
    return check_seeds(problem, seeds, dtype)


def option_int(name: str, value: Any, low: int | None = None) -> int:
    """A constructor option that must be an integer (>= ``low``); ValueError naming it.

    Integral floats (``30.0``, as sweeps produce) pass; ``0.5``, bools and NaN do not."""
    ok = isinstance(value, numbers.Integral) or (
        isinstance(value, float) and math.isfinite(value) and value.is_integer()
    )
    if isinstance(value, bool) or not ok or (low is not None and value < low):
        bound = "" if low is None else f" >= {low}"
        raise ValueError(f"{name} must be an integer{bound}, got {value!r}")
    return int(value)


def option_float(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
) -> float:
    """A constructor option that must be a finite number in [low, high] (``low_open``: > low);
    ValueError naming it. NaN, infinities and bools never pass."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if ok:
        value = float(value)
        ok = math.isfinite(value)
        if ok and low is not None:
            ok = value > low if low_open else value >= low
        if ok and high is not None:
            ok = value <= high
    if not ok:
        lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
        hi = "" if high is None else f"<= {high:g}"
        bounds = " and ".join(b for b in (lo, hi) if b)
        raise ValueError(
            f"{name} must be a finite number{' ' + bounds if bounds else ''}, got {value!r}"
        )
    return value


_SHAPES = {"position": "(B, 3)", "pose": "(B, 4, 4)", "axis": "(B, 6)"}


def check_kind(problem: IKProblem, kinds: Sequence[str], who: str) -> None:
    """ValueError unless the problem's target kind (`IKProblem.kind`) is one of ``kinds``."""
    if problem.kind not in kinds:
        allowed = " or ".join(f"{k} targets {_SHAPES[k]}" for k in kinds)
        raise ValueError(f"{who} solves {allowed} only, got {problem.kind} targets")


def uniform_seeds(
    problem: IKProblem, b: int, s: int, dtype: torch.dtype, generator: torch.Generator | None
) -> Tensor:
    """(b, s, n) joint vectors uniform within the limits, on the targets' device."""
    robot = problem.robot
    q = robot.sample_q(b * s, generator, dtype=dtype, device=problem.targets.device)
    return q.reshape(b, s, robot.dof)


class Stopwatch:
    """Wall-clock timing that waits for queued CUDA work, so GPU times are real.

    ``with watch("key"): ...`` adds the block's time to ``times_s["key"]``.
    """

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.device = device
        self.times_s: dict[str, float] = {}
        self._open: list[list] = []  # [key, start] of the blocks being timed (they may nest)

    def __call__(self, key: str) -> Stopwatch:
        self._open.append([key, 0.0])
        return self

    def __enter__(self) -> Stopwatch:
        if self.cuda:
            torch.cuda.synchronize(self.device)
        self._open[-1][1] = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        if self.cuda:
            torch.cuda.synchronize(self.device)
        key, start = self._open.pop()
        self.times_s[key] = self.times_s.get(key, 0.0) + time.perf_counter() - start

    @property
    def total_s(self) -> float:
        return sum(self.times_s.values())


class Pipeline:
    """Solvers in sequence: stage i's best q per target seeds stage i+1. Itself a `Solver`.

    A one-shot stage that proposes several ranked candidates per target
    (`IKResult.candidates`: a predictor's k nearest rows) seeds the next stage with all of them
    (a refiner runs them in lockstep and stops at the first that converges).

    Per target, the pipeline keeps the best candidate seen at any stage, so adding a stage never
    makes a target worse. Iterations add up; histories concatenate along T.

    Solvers declare two optional attributes: ``uses_seeds`` (it starts from given seeds) and
    ``keeps_seeds`` (its result is never worse than its best seed).
    Given seeds (B, S, n) are validated once, shown to the first stage, and, when that stage
    cannot start from seeds (a predictor, ``uses_seeds = False``), handed on with its best q to
    the first stage that can: a predictor-plus-refiner hybrid refines the prediction and the
    given seeds together, and a seed that already solves its target comes back with 0 iterations.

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
        self.stages = list(stages)
        self.name = name
        self._keys = [f"{i}:{stage.name}" for i, stage in enumerate(self.stages)]
        self._host_cache: dict[tuple, HostPath] = {}

    def host_path(self, problem: IKProblem, seeded: bool = False, scored: bool = True):
        """The stages' host paths chained (`host_path_of`), where every stage has one and each
        later stage starts from the one before and keeps its best seed (then the last stage's
        result is the merge, as in `solve`); None otherwise, and for given seeds."""
        if seeded:
            return None
        robot = problem.robot
        key = (id(robot), robot.hash, problem.tol_mm, problem.rot_tol_deg, problem.tool_axis,
               problem.kind, scored)  # fmt: skip
        path = self._host_cache.get(key)
        if path is None:
            path = self._chain(problem, scored)
            if path is not None:  # None may pass (a checkpoint not trained yet): ask again
                if len(self._host_cache) > 64:
                    self._host_cache.clear()
                self._host_cache[key] = path
        return path

    def _chain(self, problem: IKProblem, scored: bool) -> HostPath | None:
        def merges(stage) -> bool:  # starts from the seeds and is never worse than them
            return getattr(stage, "uses_seeds", True) and getattr(stage, "keeps_seeds", False)

        if not all(merges(stage) for stage in self.stages[1:]):
            return None
        last = len(self.stages) - 1
        paths = [
            host_path_of(stage, problem, seeded=i > 0, scored=scored if i == last else False)
            for i, stage in enumerate(self.stages)
        ]
        if any(p is None for p in paths):
            return None
        keys = self._keys

        def run(targets: np.ndarray, seeds, draw) -> HostOut:
            out = paths[0](targets, None, draw)
            iterations = out.iterations
            times = {keys[0]: sum(out.times_s.values())}
            for key, path in zip(keys[1:], paths[1:]):
                out = path(targets, out.q[:, None, :], draw)
                iterations = iterations + out.iterations
                times[key] = sum(out.times_s.values())
            return HostOut(out.q, out.err_m, out.rot_rad, out.success, iterations, times)

        return run

    def solve(
        self,
        problem: IKProblem,
        seeds: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> IKResult:
        pending = check_inputs(problem, seeds, generator, torch.float64)
        if pending is None and not problem.history:
            path = self.host_path(problem) if kernels.available() else None
            if path is not None and problem.targets.device.type == "cpu":
                # the same stages on host arrays: no tensor bookkeeping between them
                t = problem.targets.detach()
                b = problem.batch_size
                tgt = (t[:, :3, :].reshape(b, 12) if problem.kind == "pose" else t).numpy()
                out = path(np.ascontiguousarray(tgt, dtype=np.float64), None,
                           lambda: draw_seed(generator))  # fmt: skip
                return problem.result_from_host(out.q, out.err_m, out.rot_rad, out.success,
                                                out.iterations, sum(out.times_s.values()),
                                                out.times_s)  # fmt: skip
        watch = Stopwatch(problem.targets.device)
        best: IKResult | None = None
        handoff: Tensor | None = None  # (B, S, n) what the previous stage hands on
        histories: list[Tensor] = []
        iterations = None
        for key, stage in zip(self._keys, self.stages):
            if best is None:
                stage_seeds = pending
            else:
                stage_seeds = handoff
                if pending is not None:
                    stage_seeds = torch.cat([stage_seeds, pending], dim=1)
            with watch(key):
                res = stage.solve(problem, stage_seeds, generator=generator)
            uses = getattr(stage, "uses_seeds", True)
            if uses:
                pending = None
            iterations = res.iterations if iterations is None else iterations + res.iterations
            if res.history_mm is not None:
                histories.append(res.history_mm)
            # a stage that scored the best so far among its seeds already holds the merge
            merged = best is None or (uses and getattr(stage, "keeps_seeds", False))
            best = res if merged else _better(problem, best, res)
            # its ranked candidates when this stage's result is the best so far (they hold it)
            handoff = (
                res.candidates if res.candidates is not None and best is res else best.q[:, None]
            )
            handoff = handoff.detach()
            if handoff.dtype != torch.float64:
                handoff = handoff.to(torch.float64)
        assert best is not None
        history = torch.cat(histories) if histories else None
        # the merged candidates were already scored by their stages: no FK again
        # built directly: dataclasses.replace costs as much as a stage's bookkeeping
        return IKResult(
            q=best.q,
            err_mm=best.err_mm,
            success=best.success,
            iterations=iterations,
            time_s=watch.total_s,
            stage_times_s=watch.times_s,
            history_mm=history,
            rot_err_deg=best.rot_err_deg,
            candidates=best.candidates,
        )


def _better(problem: IKProblem, old: IKResult, new: IKResult) -> IKResult:
    """Per target, the result that succeeds, else the one with the lower `IKProblem.score`
    (ties go to the later stage)."""

    def score(r: IKResult) -> Tensor:
        rot = None if r.rot_err_deg is None else torch.deg2rad(r.rot_err_deg.double())
        return problem.score(r.err_mm.double() / 1000.0, rot, DEFAULT_ROT_WEIGHT)

    take_new = (new.success & ~old.success) | (
        (new.success == old.success) & (score(new) <= score(old))
    )
    if bool(take_new.all()):  # the usual case: a refiner is never worse than its seeds
        return new
    rot = None
    if new.rot_err_deg is not None and old.rot_err_deg is not None:
        rot = torch.where(take_new, new.rot_err_deg, old.rot_err_deg)
    return IKResult(
        q=torch.where(take_new[:, None], new.q, old.q.to(new.q.dtype)),
        err_mm=torch.where(take_new, new.err_mm, old.err_mm),
        success=torch.where(take_new, new.success, old.success),
        iterations=new.iterations,
        time_s=new.time_s,
        rot_err_deg=rot,
    )

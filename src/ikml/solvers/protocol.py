"""The one solver protocol: a method is defined once, as ``run(call) -> Outcome``.

`Call` holds one solve's validated inputs; `ikml.result.Outcome` is its answer, in metres and
radians. Two thin adapters sit at the edge and build a `Call` for the same ``run``:

- `SolverBase.solve` (the `Solver` protocol): tensors in, `IKResult` out;
- `ikml.IK`: numpy arrays in, numpy arrays out (a control loop's one-target calls).

So the two give the same result for the same draws, through the same code.

Forms. A call is *host* when its targets are on the CPU and off the autograd graph. There its
arrays are numpy (zero-copy views of CPU tensors): what the compiled kernels take, at a few
microseconds per call where a torch op costs one. Otherwise (CUDA, gradients) they stay tensors on
the targets' device. A method reads its inputs in the form it computes in (`Call.np_targets`,
`Call.np_seeds`, or `Call.torch_problem`, `Call.torch_seeds`, `Call.torch_generator`) and returns
its outcome in that form; `Outcome.host` and `Outcome.torch` convert where forms meet (between a
`Pipeline`'s stages, at the adapters).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from ikml.inputs import check_generator, check_q_current, check_seeds
from ikml.problem import DEFAULT_ROT_WEIGHT, IKProblem
from ikml.result import IKResult, Outcome
from ikml.rows import host_targets, tensor_targets
from ikml.scoring import score_host

__all__ = [
    "Call",
    "SeedNet",
    "Solver",
    "SolverBase",
    "as_method",
    "draw_seed",
    "to_result",
]


@runtime_checkable
class Solver(Protocol):
    """Predictors, refiners, metaheuristics and hybrids all look like this.

    ``solve`` must not mutate its inputs and returns tensors on ``problem.targets``' device.
    ``seeds`` (B, S, n) or (B, n) [rad] are initial configurations (an initial population for
    population methods), validated by `ikml.inputs.check_seeds`. A solver that cannot start
    from seeds sets ``uses_seeds = False`` (a `Pipeline` then hands them on to its next stage).
    """

    name: str

    def solve(
        self,
        problem: IKProblem,
        seeds: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> IKResult: ...


def draw_seed(generator: torch.Generator | None) -> int:
    """One 63-bit integer from the generator (torch's default one when None): a compiled
    solver's random seed, so the same generator state gives the same random start points."""
    return int(torch.randint(0, 2**63 - 1, (1,), generator=generator, dtype=torch.int64))


class SeedNet(NamedTuple):
    """A predictor stage in compiled form (`SolverBase.compiled_seeds`): what a refiner needs to
    run the prediction and the ranking of its candidates inside its own compiled call."""

    # `ikml.kernels.mlp.MLP` (M heads of n joints reading the targets' host rows) or
    # `ikml.kernels.tree.TreeWalk`: its ``bind_seeded`` call predicts, ranks and refines
    net: Any
    n_use: int  # the first n_use heads are the candidates (ranked when > 1)
    hand_on: int  # the best hand_on of them seed the next stage
    q_bounds: np.ndarray  # (2, n) [lo, hi] [rad] the candidates' clamp
    rank_weight: float  # metres per radian of the ranking score
    # where the net's own ranking scores start in its outputs (a ranking head: the candidates
    # are sorted by those, no FK); -1: ranked by FK pose error
    score_offset: int = -1


_MASK63 = (1 << 63) - 1
_WEYL_MUL, _WEYL_INC = 0xD1342543DE82EF95, 0x9E3779B97F4A7C15


class Call:
    """The validated inputs of one solve, in the form the caller gave them.

    Attributes:
        problem: the robot, target kind, tolerances, tool axis and ``history`` flag. For a call
            from `ikml.IK` its targets are a stand-in of the right kind; the call's own targets
            are `np_targets` (and `torch_problem` builds the problem of those).
        host: whether the targets are on the CPU and off the autograd graph (see the module doc).
        seeds: (B, S, n) [rad] float64, validated and clamped into the limits, or None.
        scored: whether the caller needs the errors and success of the outcome (a predictor
            followed by a refiner that keeps its best seed does not).
        q_current: (B, n) [rad] the arm's current joints, validated, or None: what an objective
            such as ``closest`` measures against (`ikml.solvers.ranked`).
    """

    __slots__ = ("_np", "_seed", "_stream", "_torch", "batch_size", "host", "offset", "problem",
                 "q_current", "scored", "seeds")  # fmt: skip

    def __init__(
        self,
        problem: IKProblem,
        host: bool,
        batch_size: int,
        targets_np: np.ndarray | None,
        seeds: np.ndarray | Tensor | None,
        generator: torch.Generator | None,
        seed: int | None = None,
        scored: bool = True,
        torch_problem: IKProblem | None = None,
        stream: list | None = None,
    ) -> None:
        self.problem = problem
        self.host = host
        self.batch_size = batch_size
        self._np = targets_np
        self.seeds = seeds
        # the random stream, one cell shared by the calls of a pipeline's stages: [generator,
        # Weyl state of an integer seed]; a generator made on first use is every stage's
        if stream is None:
            stream = [generator, None if seed is None else (seed * _WEYL_MUL) & _MASK63]
        self._stream = stream
        self._seed = seed
        self.scored = scored
        self._torch = torch_problem
        self.q_current = None
        self.offset = 0  # the caller's row of this call's first target (`subset`)

    @classmethod
    def of_tensors(
        cls, problem: IKProblem, seeds: Tensor | None, generator: torch.Generator | None
    ) -> Call:
        """The call of ``solve(problem, seeds, generator=generator)``, seeds validated."""
        t = problem.targets
        host = (
            t.device.type == "cpu"
            and not t.requires_grad
            and (seeds is None or not seeds.requires_grad)
        )
        return cls(problem, host, t.shape[0], None, seeds, generator, None, True, problem)

    def with_seeds(self, seeds: np.ndarray | Tensor | None, scored: bool) -> Call:
        """The same targets and random stream, other seeds (a `Pipeline`'s next stage)."""
        if self.host and self._np is None:
            self._np = host_targets(self.problem.targets)  # every host stage reads them
        call = Call(self.problem, self.host, self.batch_size, self._np, seeds, None, self._seed,
                    scored, self._torch, self._stream)  # fmt: skip
        call.q_current = self.q_current
        call.offset = self.offset
        return call

    def repeated(self, k: int, seeds: np.ndarray | Tensor | None) -> Call:
        """Each target k times (row ``i * k + j`` is target i), with seeds (B k, S, n): several
        independent solves of every target in one call. Same random stream."""
        if self.host:
            rows = np.repeat(self.np_targets(), k, axis=0)
            return Call(self.problem, True, self.batch_size * k, rows, seeds, None, self._seed,
                        True, None, self._stream)  # fmt: skip
        p = self.torch_problem()
        rep = p.with_targets(p.targets.repeat_interleave(k, dim=0))
        return Call(rep, False, self.batch_size * k, None, seeds, None, self._seed, True, rep,
                    self._stream)  # fmt: skip

    def subset(self, start: int, stop: int) -> Call:
        """Targets ``start:stop`` of this call, with their seeds and q_current, on the same
        random stream: one chunk of a big call."""
        seeds = None if self.seeds is None else self.seeds[start:stop]
        if self.host:
            call = Call(self.problem, True, stop - start, self.np_targets()[start:stop], seeds,
                        None, self._seed, self.scored, None, self._stream)  # fmt: skip
        else:
            p = self.torch_problem()
            sub = p.with_targets(p.targets[start:stop])
            call = Call(sub, False, stop - start, None, seeds, None, self._seed, self.scored,
                        sub, self._stream)  # fmt: skip
        call.q_current = None if self.q_current is None else self.q_current[start:stop]
        call.offset = self.offset + start
        return call

    # ------------------------------------------------------------------ host form
    def np_targets(self) -> np.ndarray:
        """(B, 3), (B, 12) (pose rows [R | p] flattened) or (B, 6) float64, C-contiguous."""
        if self._np is None:
            self._np = host_targets(self.problem.targets)
        return self._np

    def np_seeds(self, dtype: type = np.float64) -> np.ndarray | None:
        """The seeds (B, S, n) as a C-contiguous numpy array, or None."""
        s = self.seeds
        if s is None:
            return None
        if isinstance(s, Tensor):
            s = s.detach().cpu().numpy()
        return np.ascontiguousarray(s, dtype=dtype)

    def draw(self) -> int:
        """The next 63-bit integer of this call's random stream (a compiled solver's seed): from
        its generator (advancing it, as every solve does), or for an integer seed a Weyl
        sequence from it (a torch generator per call costs as much as a one-target solve;
        the kernels mix every value through splitmix64 per target, so consecutive
        seeds give unrelated start points)."""
        stream = self._stream
        state = stream[1]
        if stream[0] is not None or state is None:
            return draw_seed(stream[0])
        stream[1] = (state + _WEYL_INC) & _MASK63
        return state

    # ------------------------------------------------------------------ tensor form
    def torch_problem(self) -> IKProblem:
        """The problem with this call's targets as tensors."""
        if self._torch is None:
            p = self.problem
            self._torch = p.with_targets(tensor_targets(self._np, p.kind))
        return self._torch

    def torch_seeds(self, dtype: torch.dtype = torch.float64) -> Tensor | None:
        """The seeds (B, S, n) as a tensor on the targets' device in ``dtype``, or None."""
        s = self.seeds
        if s is None:
            return None
        if isinstance(s, np.ndarray):
            s = torch.from_numpy(s)
        dev = self.torch_problem().targets.device
        return s if s.dtype == dtype and s.device == dev else s.to(device=dev, dtype=dtype)

    def torch_generator(self) -> torch.Generator | None:
        """The call's torch generator; for a call with an integer seed (`ikml.IK`), one made
        from that seed as `ikml.solve` makes it (so a torch-only method gives what solve gives
        for the same seed). Stages of a `Pipeline` share it."""
        stream = self._stream
        if stream[0] is None and self._seed is not None:
            stream[0] = torch.Generator().manual_seed(self._seed)
            stream[1] = None  # the compiled draws continue from the generator too
        return stream[0]

    @property
    def generator(self) -> torch.Generator | None:
        """The generator the caller gave (None: torch's default one, or an integer seed)."""
        return self._stream[0]

    # ------------------------------------------------------------------ scoring
    def errors(self, q: np.ndarray | Tensor) -> tuple[Any, Any]:
        """err_m (B, K) and rot_rad (B, K) or None of candidates q (B, K, n), in q's form."""
        b, k, n = q.shape
        if isinstance(q, np.ndarray):
            t = self.np_targets()
            rep = np.repeat(t, k, axis=0) if k > 1 else t
            p = self.problem
            err, rot, _ = score_host(p.robot, p.kind, q.reshape(b * k, n), rep, p.tool_axis,
                                     p.tol_m, p.rot_tol_rad)  # fmt: skip
        else:
            problem = self.torch_problem()
            t = problem.targets.to(q.dtype)
            rep = t.repeat_interleave(k, dim=0) if k > 1 else t
            err, rot = problem.errors_of(q.reshape(b * k, n), rep)
        return err.reshape(b, k), None if rot is None else rot.reshape(b, k)

    def outcome(
        self,
        q: np.ndarray | Tensor,
        iterations: np.ndarray | Tensor,
        times_s: dict[str, float],
        *,
        errors: tuple[Any, Any] | None = None,
        success: np.ndarray | Tensor | None = None,
        history_m: np.ndarray | Tensor | None = None,
        candidates: np.ndarray | Tensor | None = None,
    ) -> Outcome:
        """The `Outcome` of q (B, n), scored where the caller needs it.

        ``errors`` (err_m, rot_rad) must be the float64 FK errors of this very q if given, and
        ``success`` with them exactly converged AND within the limits; what is missing is
        computed when `scored`.
        """
        if errors is None:
            if not self.scored:
                return Outcome(q, None, None, None, iterations, times_s, candidates, history_m)
            err, rot, success = self.judge(q)
        else:
            err, rot = errors
            if success is None:
                success = self.torch_problem().converged(err, rot) & self._within(q)
                free = self.problem.collision_free(q)
                if free is not None:
                    success = success & (free if isinstance(q, np.ndarray) else free.to(q.device))
        return Outcome(q, err, rot, success, iterations, times_s, candidates, history_m)

    def judge(self, q: np.ndarray | Tensor) -> tuple[Any, Any, Any]:
        """err_m (B,), rot_rad (B,) or None, success (B,) of q (B, n), in float64, in q's form:
        success = converged and within the limits (judged in float64)."""
        if isinstance(q, np.ndarray):
            p = self.problem
            err, rot, ok = score_host(p.robot, p.kind, q, self.np_targets(), p.tool_axis,
                                      p.tol_m, p.rot_tol_rad)  # fmt: skip
            free = p.collision_free(q)
            return err, rot, ok if free is None else ok & free
        problem = self.torch_problem()
        q64 = q.detach()
        q64 = q64 if q64.dtype == torch.float64 else q64.to(torch.float64)
        err, rot = problem.errors(q64)
        ok = problem.converged(err, rot) & problem.robot.within_limits(q64)
        free = problem.collision_free(q64)
        return err, rot, ok if free is None else ok & free.to(ok.device)

    def _within(self, q: np.ndarray | Tensor):
        robot = self.problem.robot
        if isinstance(q, np.ndarray):
            lo, hi = robot.limit_bounds(np.float64)
            return ((q >= lo) & (q <= hi)).all(axis=1)
        return robot.within_limits(q.detach().to(torch.float64))


class SolverBase:
    """What every ikml solver inherits: ``solve`` as the tensor adapter around ``run``.

    A subclass defines ``name`` and ``run(call) -> Outcome`` and may set ``uses_seeds`` (it
    starts from given seeds), ``keeps_seeds`` (its result is never worse than its best seed: a
    `Pipeline` then needs no merge before it), ``one_shot`` (it reports zero iterations),
    ``rot_weight`` (the metres per radian its rankings use, `IKProblem.score`) and
    ``ranks_by_q_current`` (it reads the call's ``q_current`` itself, as an objective's
    reference; every other solver takes q_current as its first seed, a warm start) and
    ``tracks_seeds`` (a local method: from a seed near a solution it lands near that seed, on
    its branch, so `ikml.solve_path` can follow a path with it; CCD, which turns each joint to
    its own optimum, and the population methods do not).

    Two hooks fuse a two-stage `Pipeline` (a predictor and the refiner it seeds) into one
    compiled call: the first stage's `compiled_seeds` and the second's `run_from_compiled`.
    Both default to None ("not here"), and the pipeline then runs its stages one by one.
    """

    name: str = "solver"
    uses_seeds = True
    keeps_seeds = False
    one_shot = False  # every outcome reports zero iterations (a predictor)
    rot_weight: float = DEFAULT_ROT_WEIGHT
    ranks_by_q_current = False
    tracks_seeds = True

    def run(self, call: Call) -> Outcome:
        """The method: one solve of the call's targets (see the module doc for the forms)."""
        raise NotImplementedError

    def compiled_seeds(self, call: Call) -> SeedNet | None:
        """This stage as a compiled predictor for the next stage's `run_from_compiled`, or None
        where `run` must answer the call (the default)."""
        return None

    def run_from_compiled(self, call: Call, seeds: SeedNet, key: str) -> Outcome | None:
        """`run` from the candidates a compiled predictor stage proposes (``seeds``), the
        prediction and ranking inside this stage's own compiled call; the outcome's time is
        named ``key``. None where that cannot be done here (the default): then the stages run
        one by one."""
        return None

    def solve(
        self,
        problem: IKProblem,
        seeds: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
        q_current: Tensor | None = None,
        world: Any = None,
        self_collision: bool = False,
        collision_margin_m: float = 0.0,
    ) -> IKResult:
        """Solve every target of ``problem`` from seeds (B, S, n) or (B, n) [rad] or the
        method's own start points; returns the best q (B, n) per target. ``q_current``
        (B, n) [rad] is the arm's current configuration: the first seed (a warm start), and
        what an objective such as ``closest`` measures against (`ikml.solvers.ranked`).
        ``world``, ``self_collision``, ``collision_margin_m``: the collision scene, as in
        `ikml.solve` (or give the problem its ``scene``)."""
        if world is not None or self_collision:
            from ikml.collision.pack import collision_scene

            scene = collision_scene(problem.robot, problem.robot, world, self_collision,
                                    collision_margin_m)  # fmt: skip
            problem = replace(problem, scene=scene)
        dev, b = problem.targets.device, problem.batch_size
        check_generator(dev, generator)
        seeds = check_seeds(problem.robot, seeds, b, dev)
        call = Call.of_tensors(problem, seeds, generator)
        if q_current is not None:
            self.take_q_current(call, check_q_current(problem.robot, q_current, b, dev))
        return to_result(problem, self.run(call))

    def take_q_current(self, call: Call, q_current: np.ndarray | Tensor) -> None:
        """Give the call its checked q_current (B, n) [rad]: the reference of a solver that
        `ranks_by_q_current`, else the first seed (before any given ones)."""
        call.q_current = q_current
        if self.ranks_by_q_current:
            return
        first = q_current[:, None]
        given = call.seeds
        if given is None:
            call.seeds = first
        elif isinstance(given, np.ndarray) or isinstance(first, np.ndarray):
            call.seeds = np.concatenate([np.asarray(first), np.asarray(given)], axis=1)
        else:
            call.seeds = torch.cat([first.to(given), given], dim=1)


class _Foreign(SolverBase):
    """A solver from outside ikml that offers only the `Solver` protocol's ``solve``: its
    ``run`` calls that ``solve`` on the call's tensors."""

    uses_seeds = True
    keeps_seeds = False

    def __init__(self, solver: Solver) -> None:
        self.solver = solver
        self.name = solver.name
        self.uses_seeds = getattr(solver, "uses_seeds", True)
        self.keeps_seeds = getattr(solver, "keeps_seeds", False)

    def run(self, call: Call) -> Outcome:
        problem = call.torch_problem()
        res = self.solver.solve(problem, call.torch_seeds(), generator=call.torch_generator())
        rot = None if res.rot_err_deg is None else torch.deg2rad(res.rot_err_deg.double())
        out = Outcome(res.q, res.err_mm.double() / 1000.0, rot, res.success, res.iterations,
                      {self.name: res.time_s}, res.candidates)  # fmt: skip
        return out.host() if call.host else out


def as_method(solver: Solver) -> SolverBase:
    """An ikml solver as it is, or any other `Solver` (``solve`` only) wrapped to run as one
    (a `Pipeline` stage, an `ikml.IK` method)."""
    if isinstance(solver, SolverBase):
        return solver
    if not isinstance(solver, Solver):
        raise TypeError(f"{type(solver).__name__} is not a Solver (it needs name and solve)")
    return _Foreign(solver)


def to_result(problem: IKProblem, out: Outcome) -> IKResult:
    """The `IKResult` of an outcome of ``problem`` (mm and degrees, on the targets' device)."""
    t = problem.targets
    if out.err_m is None:
        call = Call.of_tensors(problem, None, None)
        err, rot, ok = call.judge(out.q)
        out = out._replace(err_m=err, rot_rad=rot, success=ok)
    # errors in the targets' precision, but never coarser than float32 (bf16 would round 1 mm)
    dt = t.dtype if t.dtype in (torch.float32, torch.float64) else torch.float64
    if problem.scene is not None:
        dist = out.min_distance_m
        if dist is None:
            dist = problem.distances(out.q if isinstance(out.q, np.ndarray) else out.q.detach())
        out = out._replace(min_distance_m=dist)
        res = to_result(replace(problem, scene=None), out)
        dist_t = torch.as_tensor(dist, device=res.q.device)
        return replace(res, min_distance_m=dist_t,
                       collision_free=dist_t >= problem.scene.margin_m)  # fmt: skip
    if isinstance(out.q, np.ndarray) and t.device.type == "cpu":
        # the host form: one conversion per field, no intermediate Outcome
        rot = out.rot_rad
        cands, hist = out.candidates, out.history_m
        err_mm = torch.from_numpy(out.err_m * 1000.0)
        rot_deg = None if rot is None else torch.from_numpy(np.degrees(rot))
        return IKResult(
            q=torch.from_numpy(out.q),
            err_mm=err_mm if err_mm.dtype == dt else err_mm.to(dt),
            success=torch.from_numpy(out.success),
            iterations=torch.from_numpy(out.iterations),
            time_s=float(sum(out.times_s.values())),
            stage_times_s=dict(out.times_s),
            history_mm=None if hist is None else torch.from_numpy(hist * 1000.0),
            rot_err_deg=rot_deg if rot_deg is None or rot_deg.dtype == dt else rot_deg.to(dt),
            candidates=None if cands is None else torch.from_numpy(cands),
            solutions=None if out.solutions is None else torch.from_numpy(out.solutions),
        )
    out = out.torch(t.device)
    err_mm = out.err_m * 1000.0
    rot_deg = None if out.rot_rad is None else torch.rad2deg(out.rot_rad)
    return IKResult(
        q=out.q,
        err_mm=err_mm if err_mm.dtype == dt else err_mm.to(dt),
        success=out.success,
        iterations=out.iterations,
        time_s=float(sum(out.times_s.values())),
        stage_times_s=dict(out.times_s),
        history_mm=None if out.history_m is None else out.history_m * 1000.0,
        rot_err_deg=rot_deg if rot_deg is None or rot_deg.dtype == dt else rot_deg.to(dt),
        candidates=out.candidates,
        solutions=out.solutions,
    )

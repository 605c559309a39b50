"""`ObjectiveSolver`: several refined hypotheses per target, ranked by an objective (TRAC-IK's
solve types), and every distinct solution found.

For a redundant arm a target has a whole self-motion manifold of solutions. The objective picks
among them by ranking: each target is solved from ``n_hypotheses`` start points independently
(one batch of B x S rows through the refiner, no lockstep stop), and of the solutions (within
the tolerances and the limits) the one with the lowest objective value is returned. The start
points are the call's ``q_current`` (a warm start: Newton from the current joints lands on the
nearest branch), the given seeds, then fresh ones: for ``closest`` and ``posture`` drawn around
the reference (the branch the answer should be on), else uniform within the limits. Newton lands
somewhere on the reference's branch, not at its nearest point; ``pull_rounds`` solve again from
part way along the chord from the best solution to the reference and keep what lands nearer.
Ranking is what ikml does for every objective: a null-space term would bend every iteration of
the compiled loop for one objective, where a ranking of solves that cost microseconds each
serves all of them.

With ``n_solutions = K`` the K best distinct solutions per target (farther apart than
``min_distance_rad`` in joint space, by the max-norm) come back as ``solutions`` (B, K, n), NaN
rows where fewer were found.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from ikml.objectives import Objective, get_objective
from ikml.options import option_float, option_int
from ikml.result import Outcome
from ikml.solvers.protocol import Call, Solver, SolverBase, as_method
from ikml.solvers.search import uniform_seeds

__all__ = ["ObjectiveSolver", "with_objective"]

_ALPHAS = np.array([0.3, 0.6, 0.9])  # how far along the chord to the reference the pulls start
# the bounds of the count options: each costs time and memory in proportion (n_solutions
# about its square: every kept solution is compared with every later one), and past these no
# caller gains anything but a stalled process
MAX_HYPOTHESES = 4096
MAX_SOLUTIONS = 1024
MAX_PULL_ROUNDS = 64
# rows (targets x hypotheses) solved at a time: a big batch runs in chunks of targets, so its
# memory is that of one chunk's hypotheses plus the answers, as the plain solve's is
CHUNK_ROWS = 1 << 14


class ObjectiveSolver(SolverBase):
    """A refiner (or hybrid) run from several start points per target, ranked by an objective.

    Args:
        inner: the solver that refines each start point (``lm``, ``nr``, a hybrid).
        objective: a registered objective's name (``"speed"``, ``"closest"``: needs the call's
            ``q_current``, ``"posture"``: needs ``q_ref``, ``"manipulability"``) or an
            `ikml.objectives.Objective`.
        n_hypotheses: start points per target (S), q_current and given seeds included (at
            most `MAX_HYPOTHESES`).
        joint_weights: (n,) weights of the joint distances of ``closest`` and ``posture``.
        q_ref: (n,) or (B, n) [rad] the reference posture of ``posture``.
        n_solutions: return up to this many distinct solutions per target as ``solutions``
            (at most `MAX_SOLUTIONS`).
        min_distance_rad: solutions closer than this (max over joints) count as one.
        spread_rad: the standard deviation [rad] of the fresh start points around the reference
            (``closest``, ``posture``).
        pull_rounds: rounds that solve again from part way along the chord from the best
            solution to the reference, keeping what lands nearer (``closest``, ``posture``).
        name: shown in tables (default: the inner solver's name and the objective).
    """

    keeps_seeds = False
    ranks_by_q_current = True  # q_current is the reference of closest, and the first start

    def __init__(
        self,
        inner: Solver,
        objective: str | Objective = "closest",
        n_hypotheses: int = 8,
        joint_weights: Sequence[float] | None = None,
        q_ref: Sequence[float] | Tensor | np.ndarray | None = None,
        n_solutions: int | None = None,
        min_distance_rad: float = 0.1,
        spread_rad: float = 0.1,
        pull_rounds: int = 6,
        name: str | None = None,
    ) -> None:
        self._objective = get_objective(objective)
        self.inner = as_method(inner)
        self.objective = self._objective.name
        self.n_hypotheses = option_int("n_hypotheses", n_hypotheses, 1, MAX_HYPOTHESES)
        self.n_solutions = None
        if n_solutions is not None:
            self.n_solutions = option_int("n_solutions", n_solutions, 1, MAX_SOLUTIONS)
        self.min_distance_rad = option_float("min_distance_rad", min_distance_rad, 0.0)
        self.spread_rad = option_float("spread_rad", spread_rad, 0.0)
        self.pull_rounds = option_int("pull_rounds", pull_rounds, 0, MAX_PULL_ROUNDS)
        self.joint_weights = (
            None if joint_weights is None else _vector(joint_weights, "joint_weights")
        )
        if self.joint_weights is not None and (self.joint_weights < 0).any():
            raise ValueError(f"joint_weights must be >= 0, got {self.joint_weights.tolist()}")
        self.q_ref = None if q_ref is None else _vector(q_ref, "q_ref", ndim=(1, 2))
        if self._objective.reference_name == "q_ref" and self.q_ref is None:
            raise ValueError(
                f"objective={self.objective!r} needs q_ref, the reference joints (n,) [rad]"
            )
        self.rot_weight = self.inner.rot_weight
        self.tracks_seeds = self.inner.tracks_seeds
        self.name = name or f"{self.inner.name}:{self.objective}"

    def run(self, call: Call) -> Outcome:
        """Every target ranked over its hypotheses; a big batch in chunks of targets of at most
        `CHUNK_ROWS` hypotheses, one after another from the same random stream."""
        b = call.batch_size
        step = max(1, CHUNK_ROWS // self.n_hypotheses)
        if b <= step:
            return self._run(call)
        # the answers written into arrays of the whole batch as each chunk ends: only one
        # chunk's answers exist twice at a time (a list of chunks to concatenate would hold
        # the whole batch's twice)
        out = self._run(call.subset(0, step))
        whole = [None if x is None else _rows_like(x, b) for x in out]
        times: dict[str, float] = {}
        for start in range(0, b, step):
            if start:
                out = self._run(call.subset(start, min(start + step, b)))
            for field, x in enumerate(out):
                if whole[field] is not None and x is not None and field != _TIMES:
                    whole[field][start : start + x.shape[0]] = x
            for key, t in out.times_s.items():
                times[key] = times.get(key, 0.0) + t
        whole[_TIMES] = times
        return Outcome(*whole)

    def _run(self, call: Call) -> Outcome:
        problem = call.problem
        robot, b = problem.robot, call.batch_size
        reference = self._reference(call)
        hyps = self._hypotheses(call, reference)  # (B, S, n) float64 tensor
        if reference is not None and call.host:
            reference = reference.numpy()
        weights = self.joint_weights
        if weights is not None and not call.host:
            weights = torch.as_tensor(weights, device=hyps.device)
        q, ok, err, rot, iterations, time_s = self._solve_from(call, hyps)
        value = self._objective.value(robot, q, reference, weights)
        order = _order(ok, value, problem.score(err, rot, self.rot_weight))
        pick = order[:, 0]
        rows = np.arange(b) if call.host else torch.arange(b, device=hyps.device)
        best = [q[rows, pick], ok[rows, pick], err[rows, pick],
                None if rot is None else rot[rows, pick], value[rows, pick]]  # fmt: skip
        solutions = None
        if self.n_solutions is not None:
            solutions = _distinct(
                q, ok, order, self.n_solutions, self.min_distance_rad, robot
            )
        for _ in range(self.pull_rounds if reference is not None else 0):
            # the chord toward the reference: the ranking's best lies on the branch nearest
            # it, but where Newton landed on the self-motion manifold, not its nearest point.
            # Starts part way along the chord converge nearer, on the same branch.
            q_best = best[0]
            alphas = _ALPHAS if call.host else torch.as_tensor(_ALPHAS, device=hyps.device)
            chord = robot.joint_delta(reference, q_best)  # continuous joints: the short way
            starts = q_best[:, None] + alphas[None, :, None] * chord[:, None]
            starts_t = torch.from_numpy(starts) if call.host else starts
            if robot.is_continuous.any():  # the short way may cross ±π: back into the limits
                starts_t = robot.wrap(starts_t)
            q2, ok2, err2, rot2, it2, t2 = self._solve_from(call, starts_t)
            iterations, time_s = iterations + it2, time_s + t2
            v2 = self._objective.value(robot, q2, reference, weights)
            o2 = _order(ok2, v2, problem.score(err2, rot2, self.rot_weight))[:, 0]
            cand = [q2[rows, o2], ok2[rows, o2], err2[rows, o2],
                    None if rot2 is None else rot2[rows, o2], v2[rows, o2]]  # fmt: skip
            # never trade a solution for a non-solution: solved first, then the lower value
            take = (cand[1] & ~best[1]) | ((cand[1] == best[1]) & (cand[4] < best[4]))
            where = np.where if call.host else torch.where
            best = [
                None if x is None else where(take[:, None] if x.ndim == 2 else take, y, x)
                for x, y in zip(best, cand)
            ]
        return Outcome(best[0], best[2], best[3], best[1], iterations, {self.name: time_s},
                       None, None, None, solutions)  # fmt: skip

    def _solve_from(self, call: Call, starts: Tensor):
        """Every start point (B, S, n) refined on its own (one batch of B S rows): q (B, S, n),
        success, err_m, rot_rad (B, S), iterations (B,) summed, and the time [s]."""
        b, s, n = starts.shape
        seeds = starts.reshape(b * s, 1, n)
        sub = call.repeated(s, seeds.numpy() if call.host else seeds)
        out = self.inner.run(sub)
        out = out.host() if call.host else out.torch(starts.device)
        rot = None if out.rot_rad is None else out.rot_rad.reshape(b, s)
        return (out.q.reshape(b, s, n), out.success.reshape(b, s), out.err_m.reshape(b, s), rot,
                out.iterations.reshape(b, s).sum(1), sum(out.times_s.values()))  # fmt: skip

    def _reference(self, call: Call) -> Tensor | None:
        """(B, n) float64 what the objective measures against (`Objective.reference`)."""
        q_now = None if call.q_current is None else _as_tensor(call.q_current)
        q_ref = self.q_ref
        if q_ref is not None and q_ref.ndim == 2 and q_ref.shape[0] != call.batch_size:
            q_ref = q_ref[call.offset : call.offset + call.batch_size]  # this chunk's rows
        return self._objective.reference(q_now, q_ref, call.batch_size, call.problem.robot.dof)

    def _hypotheses(self, call: Call, reference: Tensor | None) -> Tensor:
        """(B, S, n): q_current, the given seeds, then fresh start points: for ``closest`` and
        ``posture`` within ``spread_rad`` (Gaussian) of the reference, whose branch the answer
        should be on; otherwise uniform within the limits."""
        parts = []
        if call.q_current is not None:
            parts.append(_as_tensor(call.q_current)[:, None])
        if call.seeds is not None:
            parts.append(_as_tensor(call.seeds))
        given = sum(p.shape[1] for p in parts)
        fresh = self.n_hypotheses - given
        if fresh > 0 or not parts:
            tp = call.torch_problem()
            gen = call.torch_generator()
            b, k = call.batch_size, max(fresh, 1)
            starts = self._objective.starts(tp.robot, reference, b, k, self.spread_rad, gen)
            if starts is None:
                starts = uniform_seeds(tp, b, k, torch.float64, gen).cpu()
            parts.append(starts)
        dev = call.problem.targets.device
        return torch.cat([p.to(dev) for p in parts], dim=1)


_TIMES = Outcome._fields.index("times_s")


def _rows_like(x, b: int):
    """An empty array (numpy or torch, as x) of b rows of x's row shape and dtype (an empty
    dict for the times, which are summed instead)."""
    if isinstance(x, dict):
        return {}
    if isinstance(x, np.ndarray):
        return np.empty((b, *x.shape[1:]), dtype=x.dtype)
    return torch.empty((b, *x.shape[1:]), dtype=x.dtype, device=x.device)


def _as_tensor(x) -> Tensor:
    t = torch.from_numpy(x) if isinstance(x, np.ndarray) else x.detach()
    return t.to(torch.float64)


def _vector(x, name: str, ndim: tuple[int, ...] = (1,)) -> np.ndarray:
    arr = np.asarray(x.detach().cpu() if isinstance(x, Tensor) else x, dtype=np.float64)
    if arr.ndim not in ndim or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite numbers of {ndim[-1]} dimension(s), got {x!r}")
    return arr


def _order(ok, value, score):
    """(B, S) each target's solutions sorted: within tolerance and limits first, by objective
    value; the rest after them by their error score."""
    big = math.inf
    if isinstance(value, np.ndarray):
        key = np.where(ok, value, big)
        fallback = np.argsort(score, axis=1, kind="stable")
        by_key = np.argsort(key, axis=1, kind="stable")
        none = ~ok.any(1)
        return np.where(none[:, None], fallback, by_key)
    key = torch.where(ok, value, big)
    fallback = score.argsort(dim=1, stable=True)
    by_key = key.argsort(dim=1, stable=True)
    return torch.where((~ok.any(1))[:, None], fallback, by_key)


def _distinct(q, ok, order, k: int, min_distance_rad: float, robot):
    """(B, k, n) up to k solutions per target in ``order``, each farther than min_distance_rad
    (max over joints; continuous joints the short way round) from those kept before it; NaN
    rows where fewer exist."""
    qn = q.detach().cpu().numpy() if isinstance(q, Tensor) else q
    okn = ok.cpu().numpy() if isinstance(ok, Tensor) else ok
    on = order.cpu().numpy() if isinstance(order, Tensor) else order
    b, s, n = qn.shape
    out = np.full((b, k, n), np.nan)
    count = np.zeros(b, dtype=np.int64)
    # S steps over all targets at once: each step offers every target its next-ranked solution
    for j in range(s):
        idx = on[:, j]
        cand = qn[np.arange(b), idx]  # (B, n)
        good = okn[np.arange(b), idx] & (count < k)
        # (B, k); NaN rows compare False
        dist = np.abs(robot.joint_delta(out, cand[:, None, :])).max(axis=2)
        far = ~(dist <= min_distance_rad).any(axis=1)
        take = good & far
        out[take, count[take]] = cand[take]
        count += take
    if isinstance(q, Tensor):
        return torch.from_numpy(out).to(q.device)
    return out


def with_objective(
    solver: Solver,
    objective: str | None = None,
    n_solutions: int | None = None,
    **options,
) -> Solver:
    """``solver`` as it is when neither an objective nor n_solutions is asked for (the first
    solution: TRAC-IK's Speed), else wrapped in an `ObjectiveSolver` with ``options``
    (``n_hypotheses``, ``joint_weights``, ``q_ref``, ``min_distance_rad``)."""
    options = {k: v for k, v in options.items() if v is not None}
    if objective is not None:
        objective = get_objective(objective)  # "" or an unknown name: refused, never speed
    if n_solutions is not None:
        n_solutions = option_int("n_solutions", n_solutions, 1, MAX_SOLUTIONS)
    if (objective is None or objective.name == "speed") and n_solutions is None:
        if options:
            raise ValueError(
                f"{sorted(options)} apply to an objective or n_solutions; none was given"
            )
        return solver
    if n_solutions is not None and "n_hypotheses" not in options:
        options["n_hypotheses"] = min(MAX_HYPOTHESES, max(8, 2 * n_solutions))
    return ObjectiveSolver(solver, objective or "speed", n_solutions=n_solutions, **options)

"""Batched Newton-family refiners: one loop, steps that differ only in the linear solve.

The loop (`LeastSquaresRefiner`) owns seeds, iterations, convergence, freezing, joint limits,
restarts and bookkeeping; subclasses implement only `step` (theseus' shape):

- `NewtonRaphson`: the paper's eq. 9, ``dq = J⁺ e`` with the right pseudo-inverse of the 3x7
  position Jacobian, ``J⁺ = Jᵀ (J Jᵀ)⁻¹`` (a 1e-12 floor keeps it finite at singularities).
- `LevenbergMarquardt`: damped least squares with Chan-style adaptive damping,
  ``dq = Jᵀ (J Jᵀ + λ I)⁻¹ e`` with ``λ = k · ½‖e‖²`` (Chan & Lawrence; the best of the damping
  schemes measured by Haviland & Corke). The push-through identity gives the 7x7 normal equations
  ``(JᵀJ + λI)⁻¹ Jᵀ e`` from an m x m solve, m = 3 (position) or 6 (pose).

Everything is batched over N = B targets x S seeds; converged rows freeze (masks, no per-target
loop); the loop exits when no row is active. Results never leave the joint limits.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from ikml.robot import Robot
from ikml.solvers.base import (
    Stopwatch,
    option_float,
    option_int,
    parse_dtype,
    start_points,
    uniform_seeds,
)
from ikml.types import IKProblem, IKResult

__all__ = [
    "LeastSquaresRefiner",
    "LevenbergMarquardt",
    "NewtonRaphson",
    "damped_step",
    "pose_residual",
    "spd_solve",
]

_SMALL_N = 512  # rows below which per-op overhead, not memory traffic, bounds an iteration


def spd_solve(a: Tensor, b: Tensor) -> Tensor:
    """Solve a x = b for symmetric positive definite a, batch last.

    Args:
        a: (m, m, N); b: (m, N).

    Returns:
        x (m, N). For m = 3 (the position problem) the adjugate formula is a dozen elementwise ops,
        far cheaper than N tiny LAPACK calls on a CPU; other sizes go to a batched Cholesky.
    """
    if a.shape[0] != 3:
        chol = torch.linalg.cholesky(a.permute(2, 0, 1))
        return torch.cholesky_solve(b.T[..., None], chol)[..., 0].T
    a00, a01, a02, a11, a12, a22 = a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    inv_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    b0, b1, b2 = b[0], b[1], b[2]
    return (
        torch.stack(
            [
                c00 * b0 + c01 * b1 + c02 * b2,
                c01 * b0 + c11 * b1 + c12 * b2,
                c02 * b0 + c12 * b1 + c22 * b2,
            ]
        )
        * inv_det
    )


def damped_step(jac: Tensor, e: Tensor, lam: Tensor) -> Tensor:
    """dq = Jᵀ (J Jᵀ + λ I)⁻¹ e, batch last. jac (m, k, N), e (m, N), lam (N,) -> dq (k, N).

    A floor of 16 ε · trace(J Jᵀ) is added to λ: it keeps J Jᵀ + λI positive definite in the
    working precision (float32 included) at singular configurations.
    """
    floor = 16 * torch.finfo(jac.dtype).eps
    if jac.shape[-1] <= _SMALL_N:
        # few rows: bound by per-op overhead, where batched LAPACK on (N, m, m) takes fewer ops
        jb = jac.permute(2, 0, 1)  # (N, m, k)
        a = jb @ jb.transpose(1, 2)  # (N, m, m)
        diag = a.diagonal(dim1=1, dim2=2)
        diag.add_((lam + floor * diag.sum(dim=-1))[:, None])
        y = torch.cholesky_solve(e.T[..., None], torch.linalg.cholesky_ex(a)[0])
        return (jb.transpose(1, 2) @ y)[..., 0].T
    jjt = (jac[:, None] * jac[None]).sum(dim=2)  # (m, m, N)
    diag = jjt.diagonal(dim1=0, dim2=1)  # (N, m) view
    diag.add_((lam + floor * diag.sum(dim=-1))[:, None])
    return (jac * spd_solve(jjt, e)[:, None]).sum(dim=0)


def pose_residual(
    flange: Tensor, targets: Tensor, rot_weight: float
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Residual of flange poses against targets, batch last.

    Args:
        flange: (4, 3, N) pose columns x, y, z, p of the current flange poses.
        targets: (3, N) positions [m], or (4, 3, N) pose columns.
        rot_weight: metres of residual per radian of orientation error (pose targets).

    Returns:
        e (3, N) or (6, N) residual [m], err_m (N,) position error, rot_err_rad (N,) or None.
    """
    if targets.shape[0] == 3 and targets.ndim == 2:
        e = targets - flange[3]
        return e, _norm0(e), None
    e_pos = targets[3] - flange[3]
    r, rt = flange[:3], targets[:3]  # (3 columns, 3, N)
    # Siciliano's orientation error ½ Σ n × n_d: the rotation vector to first order, smooth
    # everywhere, so the same Newton step serves rotation and position
    e_rot = 0.5 * _cross(r, rt).sum(dim=0)
    tr = (r * rt).sum(dim=(0, 1))
    rot_err = torch.acos(((tr - 1.0) / 2.0).clamp(-1.0, 1.0))
    return torch.cat([e_pos, rot_weight * e_rot]), _norm0(e_pos), rot_err


def _norm0(x: Tensor) -> Tensor:
    """Euclidean norm over dim 0; linalg.norm's strided reduction is ~30x slower here."""
    return (x * x).sum(dim=0).sqrt()


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Cross product along dim 1 of (c, 3, N) tensors."""
    a0, a1, a2 = a.unbind(1)
    b0, b1, b2 = b.unbind(1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=1)


class LeastSquaresRefiner:
    """The shared Newton loop. Subclasses implement `step`.

    Args:
        name: shown in tables.
        max_iters: iterations per round.
        n_seeds: random seeds per target when no seeds are given (S); None: 8 for a single
            target, down to 1 from 64 targets on (seeds are nearly free while per-op overhead,
            not arithmetic, bounds an iteration, and the first seed to converge ends its target).
        retries: seeds per target of each restart round; each round re-solves only the targets
            still unsolved, from fresh uniform seeds (ikflow's repeat counts). ``[]`` = single shot.
            With ``refine_joints`` only those joints are redrawn.
        refine_joints: 0-based indices of the joints to move (the paper's DTNR moves joints 1-3:
            ``[0, 1, 2]``); the others keep their seed values. None = all.
        rot_weight: residual metres per radian, full-pose targets.
        dtype: ``"float64"`` (default) or ``"float32"``: the loop's precision.
        differentiable: keep the iterations on the autograd graph (gradients reach the seeds).
        callback: ``callback(iteration, best_err_mm (N,))`` after every iteration.
        compile: fuse each iteration with ``torch.compile`` (one-off compile cost of seconds;
            pays off for repeated solves, e.g. single-target latency).
    """

    def __init__(
        self,
        name: str,
        max_iters: int = 20,
        n_seeds: int | None = None,
        retries: Sequence[int] = (4, 16, 64),
        refine_joints: Sequence[int] | None = None,
        rot_weight: float = 0.5,
        dtype: str = "float64",
        differentiable: bool = False,
        callback: Callable[[int, Tensor], None] | None = None,
        compile: bool = False,
    ) -> None:
        self.name = name
        self.max_iters = option_int("max_iters", max_iters, 1)
        self.n_seeds = None if n_seeds is None else option_int("n_seeds", n_seeds, 1)
        self.retries = [option_int("retries", r, 1) for r in retries]
        self.refine_joints = (
            None
            if refine_joints is None
            else [option_int("refine_joints", j, 0) for j in refine_joints]
        )
        self.rot_weight = option_float("rot_weight", rot_weight, 0.0, low_open=True)
        self.dtype = parse_dtype(dtype)
        self.differentiable = bool(differentiable)
        self.callback = callback
        self.compile = bool(compile)
        self._compiled = None

    # -------------------------------------------------------------- the step (subclasses)
    def step(self, jac: Tensor, e: Tensor) -> Tensor:
        """jac (m, k, N) Jacobian of the refined joints, e (m, N) residual -> dq (k, N) [rad].

        Batch last, as the loop runs (m = 3 position rows or 6 pose rows, k refined joints)."""
        raise NotImplementedError

    # -------------------------------------------------------------- the loop
    def _joint_index(self, robot: Robot, device: torch.device) -> Tensor | None:
        if self.refine_joints is None:
            return None
        bad = [j for j in self.refine_joints if not 0 <= j < robot.dof]
        if bad or not self.refine_joints or len(set(self.refine_joints)) != len(self.refine_joints):
            raise ValueError(
                f"refine_joints must be distinct 0-based joint indices in [0, {robot.dof}), "
                f"got {self.refine_joints}"
            )
        return torch.tensor(self.refine_joints, device=device)

    def _evaluate(
        self,
        robot: Robot,
        q: Tensor,
        tgt: Tensor,
        tol_m: float,
        rot_tol_rad: float,
        best: tuple[Tensor, ...],
        active: Tensor,
        group: int = 1,
    ) -> tuple[tuple[Tensor, ...], Tensor, Tensor, Tensor]:
        """Evaluate q and fold it into the best-so-far, batch last (no host sync).

        Args:
            q: (n, N) [rad]; tgt: (3, N) or (4, 3, N); active: (N,) rows still iterating.
            best: (best_q (n, N), best_score (N,), best_err_m (N,), best_rot_rad (N,)).
            group: consecutive rows that are seeds of one target; all stop when one converges.

        Returns:
            the new best tuple, the new active mask, the residual e (m, N) and Jacobian (6, n, N).
        """
        best_q, best_score, best_err, best_rot = best
        flange, jac = robot.fk_jacobian_cols(q)
        e, err_m, rot_err = pose_residual(flange, tgt, self.rot_weight)
        conv = err_m < tol_m
        score = err_m
        if rot_err is not None:
            conv = conv & (rot_err < rot_tol_rad)
            score = err_m + self.rot_weight * rot_err
        # the best candidate so far per row: converged beats unconverged, then lower error
        score = torch.where(conv, score - 1e6, score)
        better = score < best_score
        best = (
            torch.where(better, q, best_q),
            torch.where(better, score, best_score),
            torch.where(better, err_m, best_err),
            best_rot if rot_err is None else torch.where(better, rot_err, best_rot),
        )
        done = conv if group == 1 else conv.reshape(-1, group).any(1).repeat_interleave(group)
        return best, active & ~done, e, jac

    def _advance(
        self,
        robot: Robot,
        q: Tensor,
        e: Tensor,
        jac: Tensor,
        joints: Tensor | None,
        active: Tensor,
    ) -> Tensor:
        """One step on the active rows, wrapped into the limits: q (n, N) -> (n, N)."""
        jac = jac[: e.shape[0]]
        if joints is not None:
            jac = jac[:, joints]
        dq = self.step(jac, e)
        if joints is not None:
            dq = torch.zeros_like(q).index_copy(0, joints, dq)
        return torch.where(active, robot.wrap(q + dq, dim=0), q)

    def refine(
        self,
        problem: IKProblem,
        q0: Tensor,
        targets: Tensor,
        history: bool = True,
        group: int = 1,
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor, list[Tensor]]:
        """Run the loop from N starting points.

        The loop runs batch last (joint vectors as (n, N) columns): every op is then a contiguous
        elementwise op or one GEMM, with no tiny batched matrix products.

        Args:
            problem: supplies the robot and the tolerances.
            q0: (N, n) [rad] starting joint vectors, inside the limits.
            targets: (N, 3) or (N, 4, 4) the target of each row, in the loop dtype.
            group: rows come in consecutive groups of seeds of one target; a group stops as soon
                as one of its seeds converges.

        Returns:
            q (N, n) best joint vector seen per row, err_m (N,), rot_err_rad (N,) or None,
            iters (N,) iterations each row was active, and the best-error history per iteration,
            a list of (N,) [m] tensors.
        """
        robot = problem.robot
        joints = self._joint_index(robot, q0.device)
        # contiguous, unaliased buffers: one memory layout for every call (and one compiled graph);
        # the step after the last evaluation is never taken: a target solved by its seed costs
        # one evaluation
        tgt = (targets.T if targets.ndim == 2 else targets[:, :3, :].permute(2, 1, 0)).contiguous()
        q = q0.T.contiguous()
        n_rows = q.shape[1]
        best = (
            q.clone(),
            *(torch.full((n_rows,), torch.inf, dtype=q.dtype, device=q.device) for _ in range(3)),
        )
        active = torch.ones(n_rows, dtype=torch.bool, device=q.device)
        iters = torch.zeros(n_rows, dtype=torch.long, device=q.device)
        # Rows that converged are frozen, but still cost a full iteration while they sit in the
        # batch; whenever at most half the rows are active, the loop moves on with the active
        # ones only (`idx` maps them to the full batch; their results are written back at the end).
        full: list | None = None  # [best tuple, iters] of the full batch once compacted
        idx: Tensor | None = None
        trace: list[Tensor] = []
        evaluate, advance = self._kernels()

        def write_back() -> tuple[tuple[Tensor | None, ...], Tensor]:
            if full is None:
                return best, iters
            fb, fi = full
            merged = tuple(f.index_copy(-1, idx, b) for f, b in zip(fb, best))
            return merged, fi.index_copy(0, idx, iters)

        for it in range(self.max_iters + 1):
            was_active = active
            best, active, e, jac = evaluate(
                robot, q, tgt, problem.tol_m, problem.rot_tol_rad, best, active, group
            )
            if history or self.callback is not None:
                err_now = best[2] if full is None else full[0][2].index_copy(0, idx, best[2])
                if history:
                    trace.append(err_now)
                if self.callback is not None:
                    self.callback(it, err_now * 1000.0)
            n_active = int(active.sum())
            if it == self.max_iters or n_active == 0:
                break
            iters = iters + (was_active & active).long()  # rows that take a step
            q = advance(robot, q, e, jac, joints, active)
            if n_active <= active.shape[0] // 2:
                full = list(write_back())
                keep = active.nonzero()[:, 0]
                idx = keep if idx is None else idx[keep]
                q, tgt = q[:, keep], tgt[..., keep]
                best = tuple(t[..., keep] for t in best)
                active, iters = active[keep], iters[keep]
        best, iters = write_back()
        return best[0].T, best[2], None if targets.ndim == 2 else best[3], iters, trace

    def _kernels(self):
        """The per-iteration functions, fused by torch.compile when ``compile=True``."""
        if not self.compile:
            return self._evaluate, self._advance
        if self._compiled is None:
            self._compiled = (
                torch.compile(self._evaluate, dynamic=True),
                torch.compile(self._advance, dynamic=True),
            )
        return self._compiled

    def solve(
        self,
        problem: IKProblem,
        seeds: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> IKResult:
        """Refine seeds (B, S, n) or (B, n), or n_seeds uniform random seeds per target, then run
        the restart rounds on the targets still unsolved. Returns the best q per target."""
        grad = torch.enable_grad() if self.differentiable else torch.no_grad()
        with grad:
            return self._solve(problem, seeds, generator)

    def _solve(self, problem: IKProblem, seeds, generator) -> IKResult:
        robot, b, dev = problem.robot, problem.batch_size, problem.targets.device
        watch = Stopwatch(dev)
        with watch(self.name):
            n_seeds = self.n_seeds or min(8, max(1, 64 // b))
            seeds = start_points(problem, seeds, n_seeds, self.dtype, generator)
            targets = problem.targets.to(self.dtype)
            q, err, rot, iters, trace = self._round(problem, seeds, targets)
            solved = problem.converged(err, rot)
            history = [torch.stack(trace)] if trace else []
            for k in self.retries:
                todo = (~solved).nonzero()[:, 0]
                if todo.numel() == 0:
                    break
                fresh = uniform_seeds(problem, todo.numel(), k, self.dtype, generator)
                if self.refine_joints is not None:
                    # only the refined joints restart; the others keep the first seed's values
                    keep = torch.ones(robot.dof, dtype=torch.bool, device=dev)
                    keep[self.refine_joints] = False
                    fresh = torch.where(keep, seeds[todo, :1], fresh)
                q_r, err_r, rot_r, it_r, trace_r = self._round(problem, fresh, targets[todo])
                take = _less(err_r, rot_r, problem, err[todo], None if rot is None else rot[todo])
                idx = todo[take]
                q = q.index_copy(0, idx, q_r[take])
                err = err.index_copy(0, idx, err_r[take])
                if rot is not None:
                    rot = rot.index_copy(0, idx, rot_r[take])
                iters = iters.index_add(0, todo, it_r)
                solved = problem.converged(err, rot)
                if trace_r:
                    last = history[-1][-1]
                    rows = torch.stack(trace_r)  # (T_r, len(todo))
                    block = last.expand(rows.shape[0], b).clone()
                    block[:, todo] = torch.minimum(rows, last[todo])
                    history.append(block)
        hist_mm = torch.cat(history) * 1000.0 if history else None
        return problem.result(q, iters, watch.total_s, watch.times_s, hist_mm)

    def _round(
        self, problem: IKProblem, seeds: Tensor, targets: Tensor
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor, list[Tensor]]:
        """Refine seeds (B, S, n) against targets (B, ...); keep the best seed per target."""
        b, s, n = seeds.shape
        tgt = targets.repeat_interleave(s, dim=0) if s > 1 else targets
        q, err, rot, iters, trace = self.refine(problem, seeds.reshape(b * s, n), tgt, group=s)
        score = err if rot is None else err + self.rot_weight * rot
        score = torch.where(problem.converged(err, rot), score - 1e6, score).reshape(b, s)
        pick = score.argmin(dim=1)
        ar = torch.arange(b, device=seeds.device)
        flat = ar * s + pick
        iters_t = iters.reshape(b, s).amax(dim=1)  # seeds of one target run in lockstep
        trace_t = [t.reshape(b, s).amin(dim=1) for t in trace]
        return (q[flat], err[flat], None if rot is None else rot[flat], iters_t, trace_t)


def _less(err_new, rot_new, problem: IKProblem, err_old, rot_old) -> Tensor:
    """Rows where the new candidate beats the old: converged first, then lower position error."""
    c_new, c_old = problem.converged(err_new, rot_new), problem.converged(err_old, rot_old)
    return (c_new & ~c_old) | ((c_new == c_old) & (err_new < err_old))


class NewtonRaphson(LeastSquaresRefiner):
    """The paper's Newton-Raphson, eq. 9: ``q ← q + J⁺ e`` (right pseudo-inverse).

    Args:
        eps: Tikhonov floor on J Jᵀ, only to keep the step finite at exact singularities.
        max_step_rad: cap on the step's norm [rad] (None = the paper's uncapped step).
        **kwargs: see `LeastSquaresRefiner`.
    """

    def __init__(
        self,
        name: str = "nr",
        eps: float = 1e-12,
        max_step_rad: float | None = None,
        max_iters: int = 30,
        **kwargs,
    ) -> None:
        super().__init__(name=name, max_iters=max_iters, **kwargs)
        self.eps = option_float("eps", eps, 0.0)
        self.max_step_rad = (
            None
            if max_step_rad is None
            else option_float("max_step_rad", max_step_rad, 0.0, low_open=True)
        )

    def step(self, jac: Tensor, e: Tensor) -> Tensor:
        lam = torch.full(e.shape[1:], self.eps, dtype=e.dtype, device=e.device)
        dq = damped_step(jac, e, lam)
        if self.max_step_rad is not None:
            norm = _norm0(dq)
            dq = dq * (self.max_step_rad / norm.clamp_min(self.max_step_rad))
        return dq


class LevenbergMarquardt(LeastSquaresRefiner):
    """Damped least squares with Chan-style damping ``λ = k · ½‖e‖² + λ_min``.

    Args:
        k: damping gain [1/m²]: large steps far from the target, Gauss-Newton near it.
        lambda_min: floor that keeps J Jᵀ + λI invertible at singular configurations.
        **kwargs: see `LeastSquaresRefiner`.
    """

    def __init__(
        self, name: str = "lm", k: float = 0.1, lambda_min: float = 1e-9, **kwargs
    ) -> None:
        super().__init__(name=name, **kwargs)
        self.k = option_float("k", k, 0.0)
        self.lambda_min = option_float("lambda_min", lambda_min, 0.0, low_open=True)

    def step(self, jac: Tensor, e: Tensor) -> Tensor:
        lam = self.k * 0.5 * (e * e).sum(dim=0) + self.lambda_min
        return damped_step(jac, e, lam)

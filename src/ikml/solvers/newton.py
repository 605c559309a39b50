"""Batched Newton-family refiners: one algorithm, two backends, steps that differ only in damping.

Both refiners take the damped least-squares step

    dq = Jᵀ (J Jᵀ + λ I)⁻¹ e,    λ = λ₀ + k · ½‖e‖²,

with an optional cap on ‖dq‖ (the push-through identity gives the 7x7 normal equations
``(JᵀJ + λI)⁻¹ Jᵀ e`` from an m x m solve, m = 3 position rows, 5 position + axis, 6 pose):

- `NewtonRaphson`: the paper's eq. 9, the right pseudo-inverse ``J⁺ = Jᵀ (J Jᵀ)⁻¹`` (λ₀ = a
  1e-12 floor that keeps it finite at singularities, k = 0).
- `LevenbergMarquardt`: Chan-style adaptive damping ``λ = k · ½‖e‖² + λ_min`` (Chan & Lawrence;
  the best of the damping schemes measured by Haviland & Corke).

`LeastSquaresRefiner` owns the rest: seeds (B, S, n) in lockstep per target (the first seed to
converge ends its target's round), convergence, the best candidate so far (converged first, then
the lower `IKProblem.score`), joint-limit wrapping, restart rounds on the unsolved targets,
``refine_joints``, the history and the callback. Two backends run that same algorithm
(``backend``):

- ``kernel``: the whole loop compiled (`ikml.kernels.newton`, numba), parallel over targets. CPU.
- ``torch``: batched tensor ops, batch last (columns (n, N)), converged rows compacted away; runs
  on any device, and on the autograd graph with ``differentiable=True``. The tests hold the
  kernel to it.

``auto`` (the default) takes the kernel on CPU unless ``differentiable``, ``compile`` or a
subclass's own `step` needs torch. Results never leave the joint limits.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.robot import Robot
from ikml.solvers.base import (
    Stopwatch,
    check_generator,
    check_seeds,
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
    "residual",
    "spd_solve",
]

_SMALL_N = 512  # rows below which per-op overhead, not memory traffic, bounds an iteration
_TORCH_CHUNK = 1 << 16  # targets per torch-path call: bounds its memory (~0.2 GB per chunk)
_BACKENDS = ("auto", "kernel", "torch")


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
    if jac.shape[-1] <= _SMALL_N or jac.shape[0] != 3:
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


def residual(
    flange: Tensor, jac: Tensor, targets: Tensor, rot_weight: float, tool_axis: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Residual and its Jacobian rows at the current flange poses, batch last.

    Args:
        flange: (4, 3, N) pose columns x, y, z, p of the current flange poses.
        jac: (6, n, N) geometric Jacobian [v; ω].
        targets: (3, N) positions [m], (4, 3, N) pose columns, or (6, N) position + direction.
        rot_weight: metres of residual per radian of orientation error; it weighs the
            orientation rows of the residual and of the Jacobian alike (Gauss-Newton on the
            weighted residual).
        tool_axis: (3,) the flange axis that axis targets direct.

    Returns:
        e (m, N) residual [m], J (m, n, N) its Jacobian, err_m (N,) position error,
        rot_err_rad (N,) or None (position targets).
    """
    p = flange[3]
    if targets.ndim == 3:  # pose
        e_pos = targets[3] - p
        r, rt = flange[:3], targets[:3]  # (3 columns, 3, N)
        # Siciliano's orientation error ½ Σ n × n_d: the rotation vector to first order,
        # smooth everywhere, so the same Newton step serves rotation and position
        e_rot = 0.5 * _cross(r, rt).sum(dim=0)
        tr = (r * rt).sum(dim=(0, 1))
        rot_err = torch.acos(((tr - 1.0) / 2.0).clamp(-1.0, 1.0))
        e = torch.cat([e_pos, rot_weight * e_rot])
        j = torch.cat([jac[:3], rot_weight * jac[3:]])
        return e, j, _norm0(e_pos), rot_err
    e_pos = targets[:3] - p
    if targets.shape[0] == 3:
        return e_pos, jac[:3], _norm0(e_pos), None
    # position + axis: the rotation that takes the flange axis a onto the target direction b is
    # angle(a, b) about a x b; only its two components across a can be controlled
    axis = tool_axis.to(flange.dtype)
    a = (flange[:3] * axis[:, None, None]).sum(dim=0)  # (3, N)
    b = targets[3:]
    c = _cross(a[None], b[None])[0]
    sin_ab = _norm0(c)
    rot_err = torch.atan2(sin_ab, (a * b).sum(dim=0))
    helper = torch.zeros_like(a)
    use_x = a[0].abs() < 0.9
    helper[0] = use_x.to(a.dtype)
    helper[1] = (~use_x).to(a.dtype)
    u = _cross(helper[None], a[None])[0]
    u = u / _norm0(u)
    v = _cross(a[None], u[None])[0]
    f = torch.where(sin_ab > 1e-12, rot_err / sin_ab.clamp_min(1e-12), torch.zeros_like(sin_ab))
    e_u = torch.where(
        (sin_ab <= 1e-12) & (rot_err > 1.0), torch.full_like(f, math.pi), f * (u * c).sum(0)
    )
    e_v = f * (v * c).sum(0)
    z = jac[3:]  # (3, n, N)
    j_axis = torch.stack([(u[:, None] * z).sum(0), (v[:, None] * z).sum(0)])
    e = torch.cat([e_pos, rot_weight * torch.stack([e_u, e_v])])
    return e, torch.cat([jac[:3], rot_weight * j_axis]), _norm0(e_pos), rot_err


def _norm0(x: Tensor) -> Tensor:
    """Euclidean norm over dim 0; linalg.norm's strided reduction is ~30x slower here."""
    return (x * x).sum(dim=0).sqrt()


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Cross product along dim 1 of (c, 3, N) tensors."""
    a0, a1, a2 = a.unbind(1)
    b0, b1, b2 = b.unbind(1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=1)


def _loop_targets(problem: IKProblem, dtype: torch.dtype) -> Tensor:
    """The targets in the loop's layout: (3, N), (4, 3, N) pose columns or (6, N)."""
    t = problem.targets.to(dtype)
    return (t.T if t.ndim == 2 else t[:, :3, :].permute(2, 1, 0)).contiguous()


class LeastSquaresRefiner:
    """The shared Newton loop; subclasses set the damping (`damping`).

    Args:
        name: shown in tables.
        max_iters: steps per round.
        n_seeds: random seeds per target when no seeds are given (S); None: automatic, by what
            is cheapest for the backend: the torch path takes 8 for a single target, down to 1
            from 64 targets on (per-op overhead, not arithmetic, bounds its iterations, so extra
            seeds are nearly free there); the compiled kernel pays for every seed, and takes 1.
        retries: seeds per target of each restart round; each round re-solves only the targets
            still unsolved, from fresh uniform seeds (ikflow's repeat counts). ``[]`` = single shot.
            With ``refine_joints`` only those joints are redrawn.
        refine_joints: 0-based indices of the joints to move (the paper's DTNR moves joints 1-3:
            ``[0, 1, 2]``); the others keep their seed values. None = all.
        rot_weight: residual metres per radian (pose and axis targets).
        dtype: ``"float64"`` (default) or ``"float32"``: the loop's precision.
        differentiable: keep the iterations on the autograd graph (gradients reach the seeds;
            torch backend).
        callback: ``callback(iteration, best_err_mm (B,))``, once per iteration (iterations
            counted across restart rounds), after the solve: the rows of the history.
        compile: fuse each torch-path iteration with ``torch.compile`` (seconds of compile time).
        backend: ``"auto"``, ``"kernel"`` (compiled, CPU) or ``"torch"``; see the module doc.
        threads: threads for this solver's batches; None = the policy of `ikml.kernels`
            (``$IKML_NUM_THREADS``, else one thread below 256 rows, else the physical cores).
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
        backend: str = "auto",
        threads: int | None = None,
    ) -> None:
        if backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {list(_BACKENDS)}, got {backend!r}")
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
        self.backend = backend
        self.threads = None if threads is None else option_int("threads", threads, 1)
        self._compiled = None
        self._const_cache: dict[tuple, tuple] = {}

    # -------------------------------------------------------------- the step (subclasses)
    def damping(self) -> tuple[float, float, float | None]:
        """(λ₀, k, max_step_rad or None): the step's damping ``λ = λ₀ + k · ½‖e‖²`` and cap."""
        raise NotImplementedError

    def step(self, jac: Tensor, e: Tensor) -> Tensor:
        """jac (m, k, N) Jacobian of the refined joints, e (m, N) residual -> dq (k, N) [rad].

        Batch last, as the torch loop runs. A subclass that overrides this runs on torch only.
        """
        lam0, k, cap = self.damping()
        lam = lam0 + k * 0.5 * (e * e).sum(dim=0)
        dq = damped_step(jac, e, lam)
        if cap is not None:
            dq = dq * (cap / _norm0(dq).clamp_min(cap))
        return dq

    # -------------------------------------------------------------- dispatch
    def backend_for(self, problem: IKProblem) -> str:
        """The backend that solves ``problem`` (``"kernel"`` or ``"torch"``)."""
        own_step = type(self).step is not LeastSquaresRefiner.step
        needs_torch = self.differentiable or self.compile or own_step
        if self.backend == "kernel":
            kernels.require(self.name)
            if needs_torch or problem.targets.device.type != "cpu":
                raise ValueError(
                    f"{self.name}: backend 'kernel' runs on CPU without differentiable/compile "
                    f"(targets on {problem.targets.device}); use backend='torch' or 'auto'"
                )
            return "kernel"
        if self.backend == "torch" or needs_torch or problem.targets.device.type != "cpu":
            return "torch"
        return "kernel" if kernels.available() else "torch"

    def _joints(self, robot: Robot) -> list[int]:
        if self.refine_joints is None:
            return list(range(robot.dof))
        bad = [j for j in self.refine_joints if not 0 <= j < robot.dof]
        if bad or not self.refine_joints or len(set(self.refine_joints)) != len(self.refine_joints):
            raise ValueError(
                f"refine_joints must be distinct 0-based joint indices in [0, {robot.dof}), "
                f"got {self.refine_joints}"
            )
        return list(self.refine_joints)

    def _auto_seeds(self, batch: int, backend: str) -> int:
        if self.n_seeds is not None:
            return self.n_seeds
        return 1 if backend == "kernel" else min(8, max(1, 64 // batch))

    def solve(
        self,
        problem: IKProblem,
        seeds: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> IKResult:
        """Refine seeds (B, S, n) or (B, n), or n_seeds uniform random seeds per target, then run
        the restart rounds on the targets still unsolved. Returns the best q per target."""
        self._joints(problem.robot)
        check_generator(problem, generator)
        if self.backend_for(problem) == "kernel":
            res = self._solve_kernel(problem, seeds, generator)
        else:
            grad = torch.enable_grad() if self.differentiable else torch.no_grad()
            n_rows = problem.batch_size * self._auto_seeds(problem.batch_size, "torch")
            with grad, kernels.torch_threads(kernels.threads_for(n_rows, self.threads)):
                res = self._solve_torch(problem, seeds, generator)
        if self.callback is not None and res.history_mm is not None:
            for it, row in enumerate(res.history_mm):
                self.callback(it, row)
        return res

    # -------------------------------------------------------------- the compiled backend
    def _kernel_consts(self, problem: IKProblem, np_dtype: type) -> tuple:
        """The per-(robot, tolerances) arrays of a kernel call, cached: a one-target solve costs
        microseconds, and rebuilding them would be a good share of that."""
        robot = problem.robot
        key = (id(robot), robot.hash, np_dtype, problem.tol_mm, problem.rot_tol_deg,
               problem.tool_axis)  # fmt: skip
        hit = self._const_cache.get(key)
        if hit is None:
            lam0, k, cap = self.damping()
            fparams = np.array(
                [problem.tol_m, problem.rot_tol_rad, self.rot_weight, lam0, k, cap or 0.0,
                 16 * np.finfo(np_dtype).eps],
                dtype=np.float64,
            )  # fmt: skip
            hit = (
                *robot.kernel_chain(np_dtype),
                np.asarray(problem.tool_axis, dtype=np_dtype),
                np.asarray(self._joints(robot), dtype=np.int64),
                np.asarray(self.retries, dtype=np.int64),
                fparams,
            )
            if len(self._const_cache) > 64:
                self._const_cache.clear()
            self._const_cache[key] = hit
        return hit

    def _solve_kernel(self, problem: IKProblem, seeds, generator) -> IKResult:
        from ikml.kernels.chain import KIND_AXIS, KIND_POS, KIND_POSE
        from ikml.kernels.newton import solve_batch

        start = time.perf_counter()
        robot, b = problem.robot, problem.batch_size
        np_dtype = np.float64 if self.dtype == torch.float64 else np.float32
        pre, post, limits, axis, joints, retries, fparams = self._kernel_consts(problem, np_dtype)
        checked = check_seeds(problem, seeds, self.dtype)
        seeds_np = (
            np.empty((b, 0, robot.dof), dtype=np_dtype)
            if checked is None
            else np.ascontiguousarray(checked.detach().numpy(), dtype=np_dtype)
        )
        n_draw = self._auto_seeds(b, "kernel")
        kind = problem.kind
        t = problem.targets.detach()
        tgt = (t[:, :3, :].reshape(b, 12) if kind == "pose" else t).numpy()
        record = problem.history or self.callback is not None
        out = solve_batch(
            {"position": KIND_POS, "pose": KIND_POSE, "axis": KIND_AXIS}[kind],
            np.ascontiguousarray(tgt, dtype=np_dtype),
            axis,
            seeds_np,
            n_draw,
            pre,
            post,
            limits,
            joints,
            self.max_iters,
            retries,
            fparams,
            _draw_seed(generator),
            record,
            kernels.threads_for(b * max(seeds_np.shape[1], n_draw), self.threads),
        )
        elapsed = time.perf_counter() - start
        times = {self.name: elapsed}
        if self.dtype != torch.float64:
            # float32 iterations: score the result in float64 like every other solver
            hist = None if out["history"] is None else torch.from_numpy(out["history"] * 1e3)
            q = torch.from_numpy(out["q"])
            return problem.result(q, torch.from_numpy(out["iterations"]), elapsed, times, hist)
        # the kernel's errors are the float64 FK of this very q, and its success flag is
        # converged AND within the limits: nothing to recompute
        return problem.result_from_host(
            out["q"], out["err_m"], None if kind == "position" else out["rot_rad"],
            out["success"], out["iterations"], elapsed, times, out["history"],
        )  # fmt: skip

    # -------------------------------------------------------------- the torch backend
    def _solve_torch(self, problem: IKProblem, seeds, generator) -> IKResult:
        b = problem.batch_size
        if b <= _TORCH_CHUNK:
            return self._solve_torch_chunk(problem, seeds, generator)
        # large batches in chunks: memory bounded by the chunk, not by B
        parts = []
        for lo in range(0, b, _TORCH_CHUNK):
            hi = min(b, lo + _TORCH_CHUNK)
            sub = IKProblem(
                problem.robot, problem.targets[lo:hi], problem.tol_mm, problem.rot_tol_deg,
                problem.tool_axis, problem.history,
            )  # fmt: skip
            parts.append(
                self._solve_torch_chunk(sub, None if seeds is None else seeds[lo:hi], generator)
            )
        hist = None
        if parts[0].history_mm is not None:
            t_max = max(p.history_mm.shape[0] for p in parts)
            hist = torch.cat([_pad_rows(p.history_mm, t_max) for p in parts], dim=1)
        rot = None if parts[0].rot_err_deg is None else torch.cat([p.rot_err_deg for p in parts])
        return IKResult(
            q=torch.cat([p.q for p in parts]),
            err_mm=torch.cat([p.err_mm for p in parts]),
            success=torch.cat([p.success for p in parts]),
            iterations=torch.cat([p.iterations for p in parts]),
            time_s=sum(p.time_s for p in parts),
            stage_times_s={self.name: sum(p.time_s for p in parts)},
            history_mm=hist,
            rot_err_deg=rot,
        )

    def _solve_torch_chunk(self, problem: IKProblem, seeds, generator) -> IKResult:
        robot, b, dev = problem.robot, problem.batch_size, problem.targets.device
        watch = Stopwatch(dev)
        record = problem.history or self.callback is not None
        with watch(self.name):
            n_seeds = self._auto_seeds(b, "torch")
            seeds = start_points(problem, seeds, n_seeds, self.dtype, generator)
            targets = _loop_targets(problem, self.dtype)
            q, err, rot, iters, trace = self._round(problem, seeds, targets, record)
            solved = problem.converged(err, rot)
            history = [torch.stack(trace)] if record else []  # (T, 3, B) [conv, score, err]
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
                q_r, err_r, rot_r, it_r, trace_r = self._round(
                    problem, fresh, targets[..., todo], record
                )
                rot_old = None if rot is None else rot[todo]
                take = problem.better(err_r, rot_r, err[todo], rot_old, self.rot_weight)
                idx = todo[take]
                q = q.index_copy(0, idx, q_r[take])
                err = err.index_copy(0, idx, err_r[take])
                if rot is not None:
                    rot = rot.index_copy(0, idx, rot_r[take])
                iters = iters.index_add(0, todo, it_r)
                solved = problem.converged(err, rot)
                if record:
                    # every target of this round used all of the last round's evaluations, so
                    # rounds stack along the iteration axis; the others hold their last value
                    last = history[-1][-1]  # (3, B)
                    rows = torch.stack(trace_r)  # (T_r, 3, len(todo))
                    prev = last[:, todo, None].expand(3, todo.numel(), rows.shape[0])
                    pick = (
                        _best_seed(
                            torch.stack([prev[0], rows[:, 0].T]).permute(1, 2, 0).reshape(-1, 2)
                            > 0.5,
                            torch.stack([prev[1], rows[:, 1].T]).permute(1, 2, 0).reshape(-1, 2),
                        )
                        .reshape(todo.numel(), rows.shape[0])
                        .T
                    )  # (T_r, len(todo)) 0 = old
                    block = last.expand(rows.shape[0], 3, b).clone()
                    block[:, :, todo] = torch.where(pick[:, None] == 1, rows,
                                                    last[None, :, todo])  # fmt: skip
                    history.append(block)
        hist_mm = torch.cat(history)[:, 2] * 1000.0 if record else None
        return problem.result(q, iters, watch.total_s, watch.times_s, hist_mm)

    def _round(
        self, problem: IKProblem, seeds: Tensor, targets: Tensor, record: bool
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor, list[Tensor]]:
        """Refine seeds (B, S, n) against targets (..., B); keep the best seed per target."""
        b, s, n = seeds.shape
        tgt = targets.repeat_interleave(s, dim=-1) if s > 1 else targets
        q, err, rot, conv, iters, trace = self.refine(
            problem, seeds.reshape(b * s, n), tgt, group=s, history=record
        )
        ar = torch.arange(b, device=seeds.device)
        flat = ar * s + _best_seed(conv.reshape(b, s), problem.score(err, rot, self.rot_weight)
                                   .reshape(b, s))  # fmt: skip
        iters_t = iters.reshape(b, s).amax(dim=1)  # seeds of one target run in lockstep
        trace_t = []
        for row in trace:  # (3, N) -> (3, B): each target's best-ranked seed
            row = row.reshape(3, b, s)
            trace_t.append(row[:, ar, _best_seed(row[0] > 0.5, row[1])])
        return (q[flat], err[flat], None if rot is None else rot[flat], iters_t, trace_t)

    def _evaluate(
        self,
        robot: Robot,
        q: Tensor,
        tgt: Tensor,
        tol_m: float,
        rot_tol_rad: float,
        axis: Tensor,
        best: tuple[Tensor, ...],
        active: Tensor,
        group: int = 1,
    ) -> tuple[tuple[Tensor, ...], Tensor, Tensor, Tensor]:
        """Evaluate q and fold it into the best-so-far, batch last (no host sync).

        Args:
            q: (n, N) [rad]; tgt: (3, N), (4, 3, N) or (6, N); active: (N,) rows still iterating.
            best: (q (n, N), converged (N,), score (N,), err_m (N,), rot_rad (N,)).
            group: consecutive rows that are seeds of one target; all stop when one converges.

        Returns:
            the new best tuple, the new active mask, the residual e (m, N) and its Jacobian.
        """
        best_q, best_conv, best_score, best_err, best_rot = best
        flange, jac = robot.fk_jacobian_cols(q)
        e, j, err_m, rot_err = residual(flange, jac, tgt, self.rot_weight, axis)
        conv = err_m < tol_m
        score = err_m
        if rot_err is not None:
            conv = conv & (rot_err < rot_tol_rad)
            score = err_m + self.rot_weight * rot_err
        better = (conv & ~best_conv) | ((conv == best_conv) & (score < best_score))
        best = (
            torch.where(better, q, best_q),
            best_conv | conv,
            torch.where(better, score, best_score),
            torch.where(better, err_m, best_err),
            best_rot if rot_err is None else torch.where(better, rot_err, best_rot),
        )
        done = conv if group == 1 else conv.reshape(-1, group).any(1).repeat_interleave(group)
        return best, active & ~done, e, j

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
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor, Tensor, list[Tensor]]:
        """Run the torch loop from N starting points.

        The loop runs batch last (joint vectors as (n, N) columns): every op is then a contiguous
        elementwise op or one GEMM, with no tiny batched matrix products.

        Args:
            problem: supplies the robot and the tolerances.
            q0: (N, n) [rad] starting joint vectors, inside the limits.
            targets: (3, N), (4, 3, N) or (6, N): the target of each row in the loop's layout.
            history: record the best error of every row after every evaluation.
            group: rows come in consecutive groups of seeds of one target; a group stops as soon
                as one of its seeds converges.

        Returns:
            q (N, n) best joint vector seen per row, err_m (N,), rot_err_rad (N,) or None,
            converged (N,), iters (N,) steps each row took, and the history: per evaluation,
            (3, N) [converged, score, err_m] of each row's best candidate (empty without
            ``history``).
        """
        robot = problem.robot
        joints = (
            None
            if self.refine_joints is None
            else torch.tensor(self._joints(robot), device=q0.device)
        )
        axis = problem.axis_tensor(q0.dtype)
        # contiguous, unaliased buffers: one memory layout for every call (and one compiled graph);
        # the step after the last evaluation is never taken: a target solved by its seed costs
        # one evaluation
        tgt = targets.contiguous()
        q = q0.T.contiguous()
        n_rows = q.shape[1]
        inf = torch.full((n_rows,), torch.inf, dtype=q.dtype, device=q.device)
        no = torch.zeros(n_rows, dtype=torch.bool, device=q.device)
        best = (q.clone(), no, inf, inf.clone(), inf.clone())
        active = torch.ones(n_rows, dtype=torch.bool, device=q.device)
        iters = torch.zeros(n_rows, dtype=torch.long, device=q.device)
        # Rows that converged are frozen, but still cost a full iteration while they sit in the
        # batch; whenever at most half the rows are active, the loop moves on with the active
        # ones only (`idx` maps them to the full batch; their results are written back at the end).
        full: list | None = None  # [best tuple, iters] of the full batch once compacted
        idx: Tensor | None = None
        trace: list[Tensor] = []
        evaluate, advance = self._kernels()

        def write_back() -> tuple[tuple[Tensor, ...], Tensor]:
            if full is None:
                return best, iters
            fb, fi = full
            merged = tuple(f.index_copy(-1, idx, b) for f, b in zip(fb, best))
            return merged, fi.index_copy(0, idx, iters)

        for it in range(self.max_iters + 1):
            was_active = active
            best, active, e, jac = evaluate(
                robot, q, tgt, problem.tol_m, problem.rot_tol_rad, axis, best, active, group
            )
            if history:
                now = (
                    best[1:4]
                    if full is None
                    else tuple(f.index_copy(0, idx, b) for f, b in zip(full[0][1:4], best[1:4]))
                )
                trace.append(torch.stack([now[0].to(now[1].dtype), now[1], now[2]]))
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
        rot = None if targets.shape[0] == 3 and targets.ndim == 2 else best[4]
        return best[0].T, best[3], rot, best[1], iters, trace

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


def _best_seed(conv: Tensor, score: Tensor) -> Tensor:
    """(B, S) -> (B,) index of each target's best seed: converged first, then the lower score."""
    return torch.where(conv.any(dim=1, keepdim=True) & ~conv, torch.inf, score).argmin(dim=1)


def _draw_seed(generator: torch.Generator | None) -> int:
    """One 63-bit integer from the generator (torch's default one when None): the compiled
    kernel's seed, so the same generator state gives the same random seeds."""
    return int(torch.randint(0, 2**63 - 1, (1,), generator=generator, dtype=torch.int64))


def _pad_rows(hist: Tensor, t_max: int) -> Tensor:
    """(T, B) -> (t_max, B), repeating the last row (the value each target ended with)."""
    if hist.shape[0] == t_max:
        return hist
    return torch.cat([hist, hist[-1:].expand(t_max - hist.shape[0], -1)])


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

    def damping(self) -> tuple[float, float, float | None]:
        return self.eps, 0.0, self.max_step_rad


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

    def damping(self) -> tuple[float, float, float | None]:
        return self.lambda_min, self.k, None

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
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.cache import KeyedCache, LastProblem
from ikml.kernels.codes import KIND_POS
from ikml.lsq import columns, damped_step, norm0, residual
from ikml.options import option_float, option_int
from ikml.problem import DEFAULT_ROT_WEIGHT, IKProblem
from ikml.result import Outcome
from ikml.robot import Robot
from ikml.rows import KIND_CODES
from ikml.solvers.protocol import Call, SeedNet
from ikml.solvers.search import Candidates, IterativeSolver

__all__ = ["LeastSquaresRefiner", "LevenbergMarquardt", "NewtonRaphson"]

_BACKENDS = ("auto", "kernel", "torch")


class _KernelPlan(NamedTuple):
    """What a compiled call needs of a problem (`LeastSquaresRefiner._kernel_plan`), built once
    per robot, target kind, tolerances and scene."""

    code: int  # the target kind (`ikml.rows.KIND_CODES`)
    pre: np.ndarray  # (3, 4) the chain's base transform rows
    post: np.ndarray  # (m, 4, 4) its joint factors (`ikml.robot.Robot.kernel_chain`)
    limits: np.ndarray  # (n, 3) [lo, hi, period]
    axis: np.ndarray  # (3,) the flange axis of axis targets
    joints: np.ndarray  # (k,) int64 the refined joints
    retries: np.ndarray  # (r,) int64 seeds per restart round
    fparams: np.ndarray  # (8,) tol_m, rot_tol_rad, rot_weight, λ₀, k, cap, eps floor, ρ
    no_seeds: np.ndarray  # (0, 0, n) the "no seeds given" array of the working dtype
    scene: Any  # the compiled collision scene (`ikml.collision.pack.Scene.kernel`) or None
    args: Any  # `ikml.kernels.newton.RefineArgs` of these
    bound: tuple  # `ikml.kernels.newton.bind_serial` of them: the lean serial call


class _State(NamedTuple):
    q: Tensor  # (B, S, n) the current point of every seed [rad]
    e: Tensor  # (B, S, m) its residual
    jac: Tensor  # (B, S, m, n) the residual's Jacobian


class LeastSquaresRefiner(IterativeSolver):
    """The Newton family on the shared search core; subclasses set the damping (`damping`).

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
        max_time_ms: a time bound per call [ms] (a batch: the whole call), TRAC-IK's timeout:
            past it every target returns its best so far, ``success`` still true only where
            that meets the tolerances; the kernel reads its clock every few evaluations, the
            torch loop between iterations. None = no bound.
        seeds_per_round: given seeds run this many at a time, best first (a hybrid's ranked
            hypotheses), a round each while unsolved, before the restarts; None: all at once.
        seed_round_iters: steps of each round of given seeds (None: max_iters).
        seed_round_contraction: past ``seed_round_iters`` steps a round of given seeds goes
            on, up to ``max_iters``, while each step multiplies its best pose score by less
            than this (a learned seed in Newton's basin finishes at a tight tolerance; one that
            stalls hands over on time); 0: every round stops at ``seed_round_iters``.
    """

    def __init__(
        self,
        name: str,
        max_iters: int = 20,
        n_seeds: int | None = None,
        retries: Sequence[int] = (4, 16, 64),
        refine_joints: Sequence[int] | None = None,
        rot_weight: float = DEFAULT_ROT_WEIGHT,
        dtype: str = "float64",
        differentiable: bool = False,
        callback: Callable[[int, Tensor], None] | None = None,
        compile: bool = False,
        backend: str = "auto",
        threads: int | None = None,
        max_time_ms: float | None = None,
        seeds_per_round: int | None = None,
        seed_round_iters: int | None = None,
        seed_round_contraction: float = 0.5,
    ) -> None:
        super().__init__(
            name, max_iters, n_seeds, list(retries), rot_weight, dtype, compact=True,
            callback=callback, differentiable=differentiable, threads=threads,
            seeds_per_round=seeds_per_round, seed_round_iters=seed_round_iters,
            seed_round_contraction=seed_round_contraction,
        )  # fmt: skip
        if backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {list(_BACKENDS)}, got {backend!r}")
        self.refine_joints = (
            None
            if refine_joints is None
            else [option_int("refine_joints", j, 0) for j in refine_joints]
        )
        self.compile = bool(compile)
        self.backend = backend
        self.max_time_ms = (
            None
            if max_time_ms is None
            else option_float("max_time_ms", max_time_ms, 0.0, low_open=True)
        )
        self._compiled = None
        self._plans: KeyedCache[tuple] = KeyedCache()
        self._last: LastProblem[_KernelPlan | tuple] = LastProblem()
        # the fused call bound for the last small problem and compiled predictor
        self._seeded: LastProblem[Any] = LastProblem()

    # -------------------------------------------------------------- the step (subclasses)
    def damping(self) -> tuple[float, float, float | None]:
        """(λ₀, k, max_step_rad or None): the step's damping ``λ = λ₀ + k · ½‖e‖²`` and cap."""
        raise NotImplementedError

    def step_dq(self, jac: Tensor, e: Tensor) -> Tensor:
        """jac (m, k, N) Jacobian of the refined joints, e (m, N) residual -> dq (k, N) [rad].

        Batch last. A subclass that overrides this runs on the torch backend only.
        """
        lam0, k, cap = self.damping()
        lam = lam0 + k * 0.5 * (e * e).sum(dim=0)
        dq = damped_step(jac, e, lam)
        if cap is not None:
            dq = dq * (cap / norm0(dq).clamp_min(cap))
        return dq

    # -------------------------------------------------------------- dispatch
    def backend_for(self, problem: IKProblem) -> str:
        """The backend that solves ``problem`` (``"kernel"`` or ``"torch"``)."""
        own_step = type(self).step_dq is not LeastSquaresRefiner.step_dq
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

    def run(self, call: Call) -> Outcome:
        """Refine the call's seeds (B, S, n), or n_seeds uniform random seeds per target, then
        run the restart rounds on the targets still unsolved: on the compiled kernel where
        `backend_for` picks it and the call is on the host, else the torch loop."""
        problem = call.problem
        plan = self._host_plan(problem) if call.host else None
        if plan is None:
            self._joints(problem.robot)
            return super().run(call)
        return self._run_kernel(call, plan, None, self.name)

    def run_from_compiled(self, call: Call, seeds: SeedNet, key: str) -> Outcome | None:
        """`run` from the candidates a compiled predictor stage (`SeedNet`) hands on, with the
        prediction and ranking inside the same compiled call (`ikml.kernels.newton.
        bind_seeded`): the result `run` would give on those seeds, bit for bit, without the
        Python between the stages. None where that needs `run` (the torch loop, float32
        iterations, a history or callback)."""
        problem = call.problem
        if self.dtype is not torch.float64 or problem.history or self.callback is not None:
            return None
        plan = self._host_plan(problem)
        if plan is None:
            return None
        return self._run_kernel(call, plan, seeds, key)

    # -------------------------------------------------------------- the compiled backend
    def _host_plan(self, problem: IKProblem) -> _KernelPlan | None:
        """`_kernel_plan`, kept for the last small problem (`ikml.IK`'s stand-in, the same
        object every call) without even the key lookup."""
        plan = self._last.get(problem)
        if plan is None:
            plan = self._kernel_plan(problem)
            self._last.put(problem, plan)
        return plan or None

    def _kernel_plan(self, problem: IKProblem) -> _KernelPlan | tuple:
        """What a kernel call for problems like ``problem`` needs (its robot, target kind,
        tolerances, tool axis), cached: a one-target solve costs microseconds, and building
        these would be a good share of that. ``()`` where the torch loop solves them."""
        robot = problem.robot
        key = (id(robot), robot.hash, problem.tol_mm, problem.rot_tol_deg, problem.tool_axis,
               problem.kind, id(problem.scene))  # fmt: skip
        return self._plans.get(key, self._make_plan, problem)

    def _make_plan(self, problem: IKProblem) -> _KernelPlan | tuple:
        if self.backend_for(problem) != "kernel":
            return ()
        if problem.scene is not None and self.dtype is not torch.float64:
            return ()  # the compiled collision rows are float64: the torch loop solves these
        robot = problem.robot
        np_dtype = np.float64 if self.dtype == torch.float64 else np.float32
        lam0, k, cap = self.damping()
        fparams = np.array(
            [problem.tol_m, problem.rot_tol_rad, self.rot_weight, lam0, k, cap or 0.0,
             16 * np.finfo(np_dtype).eps, self.seed_round_contraction],
            dtype=np.float64,
        )  # fmt: skip
        code = KIND_CODES[problem.kind]
        pre, post, limits = robot.kernel_chain(np_dtype)
        axis = np.asarray(problem.tool_axis, dtype=np_dtype)
        joints = np.asarray(self._joints(robot), dtype=np.int64)
        retries = np.asarray(self.retries, dtype=np.int64)
        scene = None if problem.scene is None or problem.scene.empty else problem.scene.kernel()
        from ikml.kernels.newton import RefineArgs, bind_serial  # numba loads on first use

        args = RefineArgs(code, axis, pre, post, limits, joints, self.max_iters, retries, fparams,
                          self.seeds_per_round or 0, self.seed_round_iters or 0, scene)  # fmt: skip
        return _KernelPlan(code, pre, post, limits, axis, joints, retries, fparams,
                           np.empty((0, 0, robot.dof), dtype=np_dtype), scene, args,
                           bind_serial(args, self.n_seeds or 1))  # fmt: skip

    def _run_kernel(
        self, call: Call, plan: _KernelPlan, net: SeedNet | None, key: str
    ) -> Outcome:
        """The one compiled call of both entry points: from a compiled predictor's candidates
        (``net``: its `bind_seeded` call, bound once per small problem), from random seeds on
        one thread (`solve_bound`, the arguments bound in the plan), or from the call's seeds
        or any other case through `solve_batch`; the outcome's time is named ``key``."""
        start = time.perf_counter()
        exact = self.dtype is torch.float64
        deadline_s = math.inf
        if self.max_time_ms is not None:
            deadline_s = _compiled_solve()[1](self.max_time_ms)
        b = call.batch_size
        targets = call.np_targets()
        if net is not None:
            threads = 1 if b == 1 else kernels.threads_for(b * net.hand_on, self.threads)
            bound = self._seeded.get(call.problem, net)
            if bound is None:
                bound = net.net.bind_seeded(net.n_use, net.hand_on, net.q_bounds,
                                            net.rank_weight, plan.args,
                                            score_offset=net.score_offset)  # fmt: skip
                self._seeded.put(call.problem, bound, net)
            return _lean(plan, bound(targets, call.draw(), threads, deadline_s), key, start)
        if (
            exact
            and call.seeds is None
            and deadline_s == math.inf
            and not call.problem.history
            and self.callback is None
            and (b == 1 or kernels.threads_for(b * (self.n_seeds or 1), self.threads) == 1)
        ):
            # the lean serial entry: the same kernel and arguments, bound once per plan
            out = _compiled_solve()[2](plan.bound, targets, call.draw())
            return _lean(plan, out, key, start)
        np_dtype = np.float64 if exact else np.float32
        record = call.problem.history or self.callback is not None
        if not exact:
            targets = targets.astype(np.float32)
        seeds = None if call.seeds is None else call.np_seeds(np_dtype)
        n_draw = self.n_seeds or 1
        rows = b * (n_draw if seeds is None else max(seeds.shape[1], n_draw))
        out = _compiled_solve()[0](
            plan.code, targets, plan.axis, plan.no_seeds if seeds is None else seeds,
            n_draw, plan.pre, plan.post, plan.limits, plan.joints, self.max_iters,
            plan.retries, plan.fparams, call.draw(), record,
            kernels.threads_for(rows, self.threads), deadline_s=deadline_s,
            group=self.seeds_per_round or 0, group_iters=self.seed_round_iters or 0,
            collisions=plan.scene,
        )  # fmt: skip
        times = {key: time.perf_counter() - start}
        history = out["history"] if record else None
        if exact:
            # the kernel's errors are the float64 FK of this very q, and its success flag is
            # converged AND within the limits: nothing to recompute
            rot = None if plan.code == KIND_POS else out["rot_rad"]
            dist = None if plan.scene is None else out["min_distance_m"]
            res = Outcome(out["q"], out["err_m"], rot, out["success"], out["iterations"], times,
                          None, history, dist)  # fmt: skip
        else:  # float32 iterations: scored in float64 like every other result
            res = call.outcome(out["q"], out["iterations"], times, history_m=history)
        if self.callback is not None:
            self.replay(res)
        return res

    # -------------------------------------------------------------- the torch backend
    def start(self, problem: IKProblem, seeds, gen) -> Tensor:
        if seeds is not None:
            return seeds
        s = self.n_seeds or min(8, max(1, 64 // problem.batch_size))
        return self.uniform(problem, problem.batch_size, s, gen)

    def restart(self, problem: IKProblem, first: Tensor, k: int, gen) -> Tensor:
        fresh = self.uniform(problem, first.shape[0], k, gen)
        if self.refine_joints is None:
            return fresh
        # only the refined joints restart; the others keep the first seed's values
        keep = torch.ones(problem.robot.dof, dtype=torch.bool, device=first.device)
        keep[self.refine_joints] = False
        return torch.where(keep, first[:, None], fresh)

    def init(self, problem: IKProblem, targets: Tensor, x0: Tensor, gen):
        return self._evaluate(problem, targets, x0)

    def step(self, problem: IKProblem, targets: Tensor, state: _State, it: int, gen):
        advance = self._advance
        if self.compile:
            if self._compiled is None:
                self._compiled = torch.compile(self._advance, dynamic=True)
            advance = self._compiled
        return self._evaluate(problem, targets, advance(problem.robot, state))

    def _advance(self, robot: Robot, state: _State) -> Tensor:
        """One damped step of every seed, wrapped into the limits: q (B, S, n) -> (B, S, n)."""
        b, s, n = state.q.shape
        m = state.e.shape[-1]
        jac = state.jac.reshape(b * s, m, n).permute(1, 2, 0)  # (m, n, N)
        e = state.e.reshape(b * s, m).T  # (m, N)
        joints = self.refine_joints
        dq = self.step_dq(jac if joints is None else jac[:, joints], e)  # (k, N)
        if joints is not None:
            dq = torch.zeros(n, b * s, dtype=dq.dtype, device=dq.device).index_copy(
                0, torch.tensor(joints, device=dq.device), dq
            )
        q = state.q.reshape(b * s, n).T + dq
        return robot.wrap(q, dim=0).T.reshape(b, s, n)

    def _evaluate(self, problem: IKProblem, targets: Tensor, q: Tensor):
        """FK, residual and Jacobian at q (B, S, n), batch last inside (few large ops)."""
        b, s, n = q.shape
        flange, jac6 = problem.robot.fk_jacobian_cols(q.reshape(b * s, n).T.contiguous())
        tgt = columns(targets.repeat_interleave(s, dim=0) if s > 1 else targets)
        e, jac, err, rot = residual(
            flange, jac6, tgt, self.rot_weight, problem.axis_tensor(q.dtype)
        )
        m = e.shape[0]
        state = _State(q, e.T.reshape(b, s, m), jac.permute(2, 0, 1).reshape(b, s, m, n))
        return state, Candidates(q, err.reshape(b, s), None if rot is None else rot.reshape(b, s))


def _lean(plan: _KernelPlan, out: tuple, key: str, start: float) -> Outcome:
    """The outcome of a bound kernel call's (q, f (3, B), i (2, B), success): its errors are
    the float64 FK of this very q, its success converged and within the limits."""
    q, f, i, ok = out
    rot = None if plan.code == KIND_POS else f[1]
    dist = None if plan.scene is None else f[2]
    return Outcome(q, f[0], rot, ok, i[0], {key: time.perf_counter() - start}, None, None, dist)


_SOLVE_BATCH = None


def _compiled_solve():
    """`ikml.kernels.newton.solve_batch` and ``deadline_after``, imported on first use (numba
    loads then, not with ikml), and kept: an import statement per one-target solve is a
    measurable share of it."""
    global _SOLVE_BATCH
    if _SOLVE_BATCH is None:
        from ikml.kernels.newton import deadline_after, solve_batch, solve_bound

        _SOLVE_BATCH = solve_batch, deadline_after, solve_bound
    return _SOLVE_BATCH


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

"""Derivative-free local minimisers from scipy.optimize: Nelder-Mead and COBYLA.

These are the one place in ikml with a Python loop over targets: scipy minimises one scalar
function at a time, so each target (and each of its starts) is one ``scipy.optimize.minimize``
call on the position error in millimetres. The objective is the compiled FK of one joint vector
(`ikml.kernels.chain.position_error_m`, ~1 µs a call), far cheaper than a torch call on one row;
``n_workers > 1`` spreads the targets over a process pool.
"""

from __future__ import annotations

import logging
import math
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
import torch
from scipy.optimize import minimize

from ikml import kernels
from ikml.inputs import check_kind
from ikml.options import option_float, option_int
from ikml.result import Outcome
from ikml.solvers.protocol import Call, SolverBase
from ikml.solvers.timing import Stopwatch

__all__ = ["COBYLA", "NelderMead", "ScipyMinimizer"]

log = logging.getLogger(__name__)


class _Solved(Exception):
    """Raised by the objective to end a run as soon as the error is within tolerance."""


def _solve_target(job: tuple) -> tuple[np.ndarray, float, int, list[float]]:
    """Minimise one target from its starts; module level so process pools can pickle it.

    Returns the best q (n,), its error [mm], the iterations used (all starts) and the best-so-far
    error after every iteration [mm].
    """
    from ikml.kernels.chain import position_error_m

    (pre, post), target, starts, lo, hi, method, options, tol_mm, stop_at_tol = job
    bounds = list(zip(lo, hi))
    best = {"f": math.inf, "x": starts[0].copy()}
    history: list[float] = []

    def objective(q: np.ndarray) -> float:
        f = 1000.0 * position_error_m(np.clip(q, lo, hi), target, pre, post)
        if f < best["f"]:
            best["f"], best["x"] = f, np.clip(q, lo, hi).copy()
        if stop_at_tol and f < tol_mm:
            raise _Solved
        return f

    def callback(*_args: Any) -> None:
        history.append(best["f"])

    iters = 0
    for x0 in starts:
        n_before = len(history)
        try:
            res = minimize(
                objective, x0, method=method, bounds=bounds, options=options, callback=callback
            )
            iters += int(getattr(res, "nit", 0) or len(history) - n_before)
        except _Solved:
            iters += len(history) - n_before + 1
            history.append(best["f"])
            break
        if best["f"] < tol_mm:
            break
    return best["x"], best["f"], iters, history


class ScipyMinimizer(SolverBase):
    """``scipy.optimize.minimize`` per target (and per start) on the position error [mm].

    Args:
        name: shown in tables.
        method: a derivative-free scipy method (``"Nelder-Mead"``, ``"COBYLA"``, ``"Powell"``).
        options: the method's scipy options (``maxiter``, ``xatol``, ``rhobeg``, ...).
        n_starts: random starts per target when no seeds are given, tried in turn until one
            succeeds.
        stop_at_tol: end a run once the error is below the problem's tolerance (as every other
            ikml method does) instead of polishing to the method's own tolerances.
        n_workers: processes over targets (1 = in this process; 0 or -1 = all CPUs).
    """

    def __init__(
        self,
        name: str,
        method: str,
        options: dict | None = None,
        n_starts: int = 1,
        stop_at_tol: bool = True,
        n_workers: int = 1,
    ) -> None:
        self.name, self.method = name, str(method)
        self.options = dict(options or {})
        self.n_starts = option_int("n_starts", n_starts, 1)
        self.stop_at_tol = bool(stop_at_tol)
        self.n_workers = option_int("n_workers", n_workers, -1)

    def run(self, call: Call) -> Outcome:
        """Minimise from the call's seeds (B, S, n) or ``n_starts`` uniform random starts per
        target, on numpy arrays (the objective is one compiled FK per evaluation)."""
        problem = call.problem
        check_kind(problem.kind, ("position",), self.name)
        kernels.require(self.name)
        robot, b = problem.robot, call.batch_size
        watch = Stopwatch(problem.targets.device)
        with watch(self.name):
            starts = call.np_seeds()
            if starts is None:
                gen = call.torch_generator()
                starts = robot.sample_q(b * self.n_starts, gen, dtype=torch.float64)
                starts = starts.reshape(b, self.n_starts, robot.dof).numpy()
            lim = robot.limits.numpy()
            targets = call.np_targets()
            jobs = [
                (
                    robot.kernel_chain(np.float64)[:2],
                    targets[i],
                    starts[i],
                    lim[:, 0],
                    lim[:, 1],
                    self.method,
                    self.options,
                    problem.tol_mm,
                    self.stop_at_tol,
                )
                for i in range(b)
            ]
            workers = (os.cpu_count() or 1) if self.n_workers in (0, -1) else self.n_workers
            if workers > 1 and b > 1:
                with ProcessPoolExecutor(max_workers=min(workers, b)) as pool:
                    out = list(pool.map(_solve_target, jobs, chunksize=max(1, b // (4 * workers))))
            else:
                out = [_solve_target(job) for job in jobs]
        q = np.stack([o[0] for o in out]).astype(np.float64)
        iters = np.array([o[2] for o in out], dtype=np.int64)
        history = None
        if problem.history:
            history = _pad_histories([o[3] for o in out], [o[1] for o in out]) / 1000.0
        res = call.outcome(q, iters, watch.times_s, history_m=history)
        return res if call.host else res.torch(problem.targets.device)


def _pad_histories(histories: list[list[float]], final: list[float]) -> np.ndarray:
    """Ragged per-target curves -> (T, B) [mm], each padded with its final value."""
    t = max(1, max(len(h) for h in histories))
    out = np.empty((t, len(histories)))
    for j, (h, f) in enumerate(zip(histories, final)):
        h = h or [f]
        out[: len(h), j] = h
        out[len(h) :, j] = h[-1]
    return out


class NelderMead(ScipyMinimizer):
    """scipy's bounded Nelder-Mead simplex (one target at a time; see `ScipyMinimizer`).

    Args:
        max_iters: simplex iterations per start (scipy's ``maxiter``).
        adaptive: dimension-adapted coefficients (Gao & Han), scipy's ``adaptive``.
        xatol, fatol: scipy's convergence tolerances [rad], [mm].
        **kwargs: see `ScipyMinimizer`.
    """

    def __init__(
        self,
        name: str = "nm",
        max_iters: int = 1400,
        adaptive: bool = False,
        xatol: float = 1e-8,
        fatol: float = 1e-8,
        **kwargs,
    ) -> None:
        options = {
            "maxiter": option_int("max_iters", max_iters, 1),
            "adaptive": bool(adaptive),
            "xatol": option_float("xatol", xatol, 0.0, low_open=True),
            "fatol": option_float("fatol", fatol, 0.0, low_open=True),
        }
        super().__init__(name, "Nelder-Mead", options, **kwargs)


class COBYLA(ScipyMinimizer):
    """scipy's COBYLA, linear approximations in a trust region (see `ScipyMinimizer`).

    Args:
        max_iters: function evaluations per start (scipy's ``maxiter``).
        rhobeg: initial trust-region radius [rad].
        tol: final trust-region radius [rad].
        **kwargs: see `ScipyMinimizer`.
    """

    def __init__(
        self,
        name: str = "cobyla",
        max_iters: int = 1000,
        rhobeg: float = 0.5,
        tol: float = 1e-8,
        **kwargs,
    ) -> None:
        options = {
            "maxiter": option_int("max_iters", max_iters, 1),
            "rhobeg": option_float("rhobeg", rhobeg, 0.0, low_open=True),
            "tol": option_float("tol", tol, 0.0, low_open=True),
        }
        super().__init__(name, "COBYLA", options, **kwargs)

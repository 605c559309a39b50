"""A learned predictor behind the `Solver` protocol: one-shot prediction, zero iterations."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ikml.models.base import Predictor, check_robot, load_predictor
from ikml.solvers.base import check_inputs, option_float, option_int
from ikml.types import IKProblem, IKResult, pose_errors

__all__ = ["PredictorSolver"]


def _stamp(meta_json: str) -> tuple:
    """(size, mtime, inode) of the checkpoint's ``meta.json``: a save commits by replacing it
    atomically (`ikml.models.base.save_checkpoint`), so it changes whenever the model does. One
    stat per solve; a missing file stamps as empty (loading then raises the usual clear error)."""
    try:
        st = os.stat(meta_json)
    except OSError:
        return ()
    return st.st_size, st.st_mtime_ns, st.st_ino


class PredictorSolver:
    """Predict q for every target; optionally keep the best of jittered copies.

    The predictor is loaded from its checkpoint folder on first use, so building the solver
    from a config is cheap and a missing checkpoint surfaces as a ValueError from ``solve``; it
    is loaded again whenever the checkpoint's files change on disk (a retrained model).

    Args:
        predictor: a fitted `Predictor`, or the path of its checkpoint folder.
        name: shown in tables (``"tree"``).
        n_samples: candidates per target: the prediction plus ``n_samples - 1`` Gaussian
            perturbations of it; the one with the lowest position error is returned.
        jitter_rad: standard deviation of those perturbations [rad].

    ``solve`` reports ``iterations = 0`` and returns q (B, n) float64, clamped to the joint
    limits, on the targets' device. Full-pose targets are predicted from their position. Seeds
    (validated like every solver's) do not change the prediction, but where the best given seed
    already solves its target, that seed is returned instead (``uses_seeds`` is False: it does
    not start from them, so a `Pipeline` also hands them on to its next stage).
    """

    uses_seeds = False

    def __init__(
        self,
        predictor: Predictor | str | os.PathLike,
        name: str = "predictor",
        n_samples: int = 1,
        jitter_rad: float = 0.0,
    ) -> None:
        self.n_samples = option_int("n_samples", n_samples, 1)
        self.jitter_rad = option_float("jitter_rad", jitter_rad, 0.0)
        self._path = None if hasattr(predictor, "predict") else Path(predictor)
        self._meta_json = None if self._path is None else str(self._path / "meta.json")
        self._predictor = predictor if self._path is None else None
        self._stamp: tuple | None = None
        self.name = str(name)

    @property
    def predictor(self) -> Predictor:
        """The predictor, (re)loaded from its checkpoint folder when its files changed."""
        if self._path is not None:
            stamp = _stamp(self._meta_json)
            if self._predictor is None or stamp != self._stamp:
                self._predictor = load_predictor(self._path)
                self._stamp = stamp
        return self._predictor  # type: ignore[return-value]

    def __repr__(self) -> str:
        shown = self._path if self._predictor is None else self._predictor
        return f"PredictorSolver(name={self.name!r}, predictor={shown!r})"

    def solve(
        self,
        problem: IKProblem,
        seeds: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> IKResult:
        seeds = check_inputs(problem, seeds, generator, torch.float64)
        predictor = self.predictor
        robot = problem.robot
        meta: dict[str, Any] = getattr(predictor, "meta", None) or {}
        if "robot_hash" in meta:
            check_robot(meta, robot, f"of solver {self.name!r}")
        start = time.perf_counter()
        pos = problem.positions
        q = predictor.predict(pos if pos.dtype == torch.float64 else pos.to(torch.float64))
        if q.device != problem.targets.device or q.dtype != torch.float64:
            q = q.to(device=problem.targets.device, dtype=torch.float64)
        if q.shape != (problem.batch_size, robot.dof):
            raise ValueError(
                f"predictor {self.name!r} returned {tuple(q.shape)}, expected "
                f"({problem.batch_size}, {robot.dof})"
            )
        q = robot.clamp(q)
        times = {"predict": time.perf_counter() - start}
        if self.n_samples > 1:
            start = time.perf_counter()
            q = self._best_of_jittered(problem, q, generator)
            times["jitter"] = time.perf_counter() - start
        if seeds is not None:
            start = time.perf_counter()
            q = _keep_solving_seeds(problem, q, seeds)
            times["seeds"] = time.perf_counter() - start
        return problem.result(q, 0, sum(times.values()), times)

    def _best_of_jittered(
        self, problem: IKProblem, q: Tensor, generator: torch.Generator | None
    ) -> Tensor:
        """q (B, n) -> the lowest-error of q and its S - 1 perturbations, (B, n)."""
        b, n, s = q.shape[0], q.shape[1], self.n_samples
        noise = (
            torch.randn(b, s - 1, n, generator=generator, dtype=q.dtype, device=q.device)
            * self.jitter_rad
        )
        cands = problem.robot.clamp(torch.cat([q[:, None], q[:, None] + noise], dim=1))
        targets = problem.targets.to(q.dtype)
        rep = targets.repeat_interleave(s, dim=0)
        err_m, rot = pose_errors(problem.robot, cands.reshape(b * s, n), rep, problem.tool_axis)
        best = problem.best_of(err_m.reshape(b, s), None if rot is None else rot.reshape(b, s))
        return cands[torch.arange(b, device=q.device), best]


def _keep_solving_seeds(problem: IKProblem, q: Tensor, seeds: Tensor) -> Tensor:
    """q (B, n) with each target's best seed (B, S, n) put in where that seed already solves it."""
    b, s, n = seeds.shape
    targets = problem.targets.to(torch.float64)
    rep = targets.repeat_interleave(s, dim=0) if s > 1 else targets
    err_m, rot = pose_errors(problem.robot, seeds.reshape(b * s, n), rep, problem.tool_axis)
    err_m, rot = err_m.reshape(b, s), None if rot is None else rot.reshape(b, s)
    pick = problem.best_of(err_m, rot)
    best_seed = seeds[torch.arange(b, device=seeds.device), pick]
    solved = problem.converged(err_m, rot).any(dim=1)
    return torch.where(solved[:, None], best_seed, q)

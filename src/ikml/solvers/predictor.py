"""A learned predictor behind the `Solver` protocol: one-shot prediction, zero iterations."""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.models.base import Predictor, check_robot, input_kind, load_predictor
from ikml.problem import DEFAULT_ROT_WEIGHT, IKProblem
from ikml.result import IKResult
from ikml.scoring import KIND_CODES, pose_errors
from ikml.solvers.base import HostOut, check_inputs, check_kind, option_float, option_int

__all__ = ["PredictorSolver"]

# target kinds a predictor of each input kind can predict (position ones use the position of any)
_KINDS_OF_INPUT = {"position": ("position", "pose", "axis"), "pose": ("pose",)}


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
    """Predict q for every target; optionally rank several candidates, keep the best, hand them on.

    The predictor is loaded from its checkpoint folder on first use, so building the solver
    from a config is cheap and a missing checkpoint surfaces as a ValueError from ``solve``; it
    is loaded again whenever the checkpoint's files change on disk (a retrained model).

    Args:
        predictor: a fitted `Predictor`, or the path of its checkpoint folder.
        name: shown in tables (``"tree"``).
        n_samples: candidates per target, ranked by `IKProblem.best_of`'s rule (converged
            first, then the lower score); the best is returned. With ``jitter_rad > 0`` they are
            the prediction plus ``n_samples - 1`` Gaussian perturbations of it; with
            ``jitter_rad = 0`` the predictor's own hypotheses (``predict_many``: a k-NN model's
            n_samples nearest rows).
        jitter_rad: standard deviation of those perturbations [rad].
        hand_on: how many of the ranked candidates seed the next stage of a `Pipeline`
            (`IKResult.candidates`), at most ``n_samples``; 1 = the best only.

    ``solve`` reports ``iterations = 0`` and returns q (B, n) float64, clamped to the joint
    limits, on the targets' device. A position predictor predicts every target kind from its
    position; a pose predictor (``inputs = "pose"``, `ikml.models.base.input_kind`) takes pose
    targets (B, 4, 4) and refuses the others by a ValueError naming their kind. Seeds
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
        hand_on: int = 1,
    ) -> None:
        self.n_samples = option_int("n_samples", n_samples, 1)
        self.jitter_rad = option_float("jitter_rad", jitter_rad, 0.0)
        self.hand_on = option_int("hand_on", hand_on, 1)
        if self.hand_on > self.n_samples:
            raise ValueError(f"hand_on must be <= n_samples = {n_samples}, got {hand_on}")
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
        inputs = input_kind(predictor)
        check_kind(problem, _KINDS_OF_INPUT[inputs], f"{self.name} (a {inputs} predictor)")
        start = time.perf_counter()
        x = problem.positions if inputs == "position" else problem.targets
        x = x if x.dtype == torch.float64 else x.to(torch.float64)
        own = self.n_samples > 1 and self.jitter_rad == 0.0  # the predictor's own hypotheses
        shape = (problem.batch_size, *((self.n_samples,) if own else ()), robot.dof)
        q = self._many(predictor, x) if own else predictor.predict(x)
        if q.device != problem.targets.device or q.dtype != torch.float64:
            q = q.to(device=problem.targets.device, dtype=torch.float64)
        if q.shape != shape:
            raise ValueError(f"predictor {self.name!r} returned {tuple(q.shape)}, expected {shape}")
        q = robot.clamp(q)
        times = {"predict": time.perf_counter() - start}
        candidates = None
        if self.n_samples > 1:
            start = time.perf_counter()
            ranked = self._ranked(problem, q if own else self._jittered(q, generator))
            q = ranked[:, 0]
            if self.hand_on > 1:
                candidates = ranked[:, : self.hand_on]
            times["candidates"] = time.perf_counter() - start
        if seeds is not None:
            start = time.perf_counter()
            q = _keep_solving_seeds(problem, q, seeds)
            times["seeds"] = time.perf_counter() - start
        res = problem.result(q, 0, sum(times.values()), times)
        if candidates is not None:
            # a given seed that already solves its target replaced q: it leads the hand-on
            swapped = (candidates[:, 0] != q).any(dim=1)
            candidates = torch.where(swapped[:, None, None], q[:, None], candidates)
            res = replace(res, candidates=candidates)
        return res

    def host_path(self, problem: IKProblem, seeded: bool = False, scored: bool = True):
        """The prediction on host arrays (`ikml.solvers.base.host_path_of`): position
        predictors, one candidate per target, no seeds; None otherwise (and where the
        checkpoint is missing or of another robot: ``solve`` raises that)."""
        if seeded or self.n_samples > 1:
            return None
        try:
            first = self._host_predictor(problem)
        except ValueError:
            return None
        if first is None:
            return None
        robot = problem.robot
        n = robot.dof
        lo, hi = robot.limit_bounds(np.float64)
        pre, post, limits = robot.kernel_chain(np.float64)
        axis = np.asarray(problem.tool_axis, dtype=np.float64)
        code = KIND_CODES[problem.kind]
        # the position columns of each kind's rows: (B, 3) p, (B, 12) [R | p] rows, (B, 6) [p, a]
        pos_cols = {"position": None, "pose": [3, 7, 11], "axis": [0, 1, 2]}[problem.kind]
        tol_m, rot_tol = problem.tol_m, problem.rot_tol_rad
        state = [first]

        def run(targets: np.ndarray, seeds, draw) -> HostOut:
            start = time.perf_counter()
            if self._path is not None and (
                _stamp(self._meta_json) != self._stamp or self._predictor is not state[0][0]
            ):
                # retrained (or reloaded by solve): check it again, raising what solve raises
                state[0] = self._host_predictor(problem) or self._not_position()
            host = state[0][1]
            x = targets if pos_cols is None else np.ascontiguousarray(targets[:, pos_cols])
            q = host(x)
            if q.shape != (targets.shape[0], n):
                raise ValueError(
                    f"predictor {self.name!r} returned {q.shape}, expected {(targets.shape[0], n)}"
                )
            q = np.maximum(np.minimum(q, hi), lo)  # a new array: never the predictor's own
            err = rot = ok = None
            if scored:
                from ikml.kernels.chain import check_rows

                err, rot, ok = check_rows(code, q, targets, axis, pre, post, limits, tol_m,
                                          rot_tol, kernels.threads_for(q.shape[0]))  # fmt: skip
                rot = None if pos_cols is None else rot
            its = np.zeros(q.shape[0], dtype=np.int64)
            return HostOut(q, err, rot, ok, its, {"predict": time.perf_counter() - start})

        return run

    def _host_predictor(self, problem: IKProblem):
        """(predictor, ``x (B, 3) float64 -> q (B, n) float64`` on numpy) of a position
        predictor checked against the problem's robot, or None (a pose predictor)."""
        predictor = self.predictor
        meta: dict[str, Any] = getattr(predictor, "meta", None) or {}
        if "robot_hash" in meta:
            check_robot(meta, problem.robot, f"of solver {self.name!r}")
        if input_kind(predictor) != "position":
            return None
        host = getattr(predictor, "host_predict", None)
        if host is None:

            def host(x: np.ndarray) -> np.ndarray:
                q = predictor.predict(torch.from_numpy(x))
                return q.detach().to("cpu", torch.float64).numpy()

        return predictor, host

    def _not_position(self):
        raise ValueError(f"predictor {self.name!r} was replaced on disk by a pose predictor")

    def _many(self, predictor: Predictor, x: Tensor) -> Tensor:
        """The predictor's n_samples hypotheses per target (B, S, n)."""
        many = getattr(predictor, "predict_many", None)
        if many is None:
            raise ValueError(
                f"predictor solver {self.name!r}: n_samples={self.n_samples} with jitter_rad=0 "
                f"asks the predictor for {self.n_samples} hypotheses, and "
                f"{type(predictor).__name__} makes one; set jitter_rad > 0 for jittered copies"
            )
        return many(x, self.n_samples)

    def _jittered(self, q: Tensor, generator: torch.Generator | None) -> Tensor:
        """q (B, n) -> q and S - 1 Gaussian perturbations of it (B, S, n), unclamped."""
        b, n, s = q.shape[0], q.shape[1], self.n_samples
        noise = (
            torch.randn(b, s - 1, n, generator=generator, dtype=q.dtype, device=q.device)
            * self.jitter_rad
        )
        return torch.cat([q[:, None], q[:, None] + noise], dim=1)

    @staticmethod
    def _ranked(problem: IKProblem, cands: Tensor) -> Tensor:
        """Candidates (B, S, n), clamped into the limits and sorted per target by
        `IKProblem.best_of`'s rule: converged first, then the lower score."""
        cands = problem.robot.clamp(cands)
        b, s, n = cands.shape
        rep = problem.targets.to(cands.dtype).repeat_interleave(s, dim=0)
        err_m, rot = pose_errors(problem.robot, cands.reshape(b * s, n), rep, problem.tool_axis)
        err_m, rot = err_m.reshape(b, s), None if rot is None else rot.reshape(b, s)
        score = problem.score(err_m, rot, DEFAULT_ROT_WEIGHT)
        # unconverged candidates rank after every converged one of their target
        key = torch.where(problem.converged(err_m, rot), score, score + score.max() + 1.0)
        order = key.argsort(dim=1, stable=True)
        return cands.gather(1, order[..., None].expand(b, s, n))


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

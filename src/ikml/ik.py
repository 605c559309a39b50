"""`ikml.IK`: a method bound to one robot and its tolerances, called on numpy arrays.

The low-latency entry point, for a control loop that asks for one target at a time::

    ik = ikml.IK("lm", robot="iiwa7")          # built once (config, checkpoint, kernels)
    out = ik(np.array([[0.4, 0.1, 0.5]]))      # (B, 3) positions [m] -> out.q (B, 7) [rad]

It returns what `ikml.solve` returns, as numpy arrays (`IKArrays`), through the same code: the
inputs go through the same checks (`ikml.inputs`) into a host `ikml.solvers.protocol.Call`,
and the method's one ``run`` answers it. Methods that compute in numpy (the compiled Newton
refiners, predictors with a host prediction, hybrids of them) run on arrays end to end, a few
microseconds above the compiled solve itself; the others convert at their edge.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
import torch

from ikml.inputs import (
    as_real_array,
    check_generator,
    check_seed,
    check_seeds,
    prepare_targets,
)
from ikml.problem import IKProblem
from ikml.robot import Robot
from ikml.solvers.objective import with_objective
from ikml.solvers.protocol import Call, Solver, as_method, check_q_current

__all__ = ["IK", "IKArrays"]


class IKArrays(NamedTuple):
    """The result of an `IK` call, numpy arrays over B targets."""

    q: np.ndarray  # (B, n) [rad] float64: the best joint vector per target
    success: np.ndarray  # (B,) bool: within tol_mm (and rot_tol_deg) and within the limits
    err_mm: np.ndarray  # (B,) position error of q [mm]
    rot_err_deg: np.ndarray | None  # (B,) orientation error [deg]; None for position targets
    iterations: np.ndarray  # (B,) int64 iterations spent
    candidates: np.ndarray | None = None  # (B, K, n) [rad] distinct solutions (n_solutions)


_STAND_IN = {  # a target of each kind: the call's problem carries robot, kind and tolerances
    "position": np.zeros((1, 3)),
    "pose": np.eye(4)[None],
    "axis": np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]),
}

class IK:
    """A method bound to one robot and tolerances; ``ik(targets, seeds=None, seed=0)``.

    Args:
        method: a name from `ikml.available_methods`, or a `Solver`.
        robot: a robot config name, config mapping or `Robot`.
        tol_mm: success threshold on position error [mm]; rot_tol_deg on orientation [deg].
        tool_axis: (3,) the flange axis that axis targets direct.
        **overrides: options of the method's config (``max_iters=50``), names only.

    Call with targets (B, 3) positions [m], (B, 4, 4) poses or (B, 6) positions + directions
    (numpy, lists or CPU tensors), optional seeds (B, n) or (B, S, n) [rad], and ``seed``: an
    integer (the same integer, the same result), or a ``torch.Generator`` that the call
    advances; a generator in the same state as the one `Solver.solve` is given gives the same
    result as that solve. An instance holds no per-call state, and a learned predictor reloads
    when its checkpoint changes on disk, as in `ikml.solve`.
    """

    def __init__(
        self,
        method: str | Solver = "lm",
        robot: str | Robot | Mapping = "iiwa7",
        *,
        tol_mm: float = 1.0,
        rot_tol_deg: float = 1.0,
        tool_axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
        objective: str | None = None,
        n_solutions: int | None = None,
        q_ref: Any = None,
        joint_weights: Any = None,
        n_hypotheses: int | None = None,
        min_distance_rad: float | None = None,
        **overrides: Any,
    ) -> None:
        from ikml.api import _robot, get_solver

        self.robot, name = _robot(robot)
        if isinstance(method, str):
            self.solver = get_solver(method, robot=name, **overrides)
        elif isinstance(method, Solver):
            if overrides:
                raise ValueError(f"overrides {sorted(overrides)} need a method name, not a Solver")
            self.solver = method
        else:
            raise TypeError(
                f"method must be a method name or a Solver, got {type(method).__name__}"
            )
        self.solver = with_objective(
            self.solver, objective, n_solutions, q_ref=q_ref, joint_weights=joint_weights,
            n_hypotheses=n_hypotheses, min_distance_rad=min_distance_rad,
        )  # fmt: skip
        axis = tuple(float(a) for a in tool_axis)
        self._many = n_solutions is not None
        self._method = as_method(self.solver)
        self._problems = {
            kind: IKProblem(
                self.robot,
                torch.from_numpy(t),
                tol_mm=tol_mm,
                rot_tol_deg=rot_tol_deg,
                tool_axis=axis,
            )
            for kind, t in _STAND_IN.items()
        }

    def __repr__(self) -> str:
        return f"IK(solver={self.solver.name!r}, robot={self.robot.name!r})"

    def __call__(
        self,
        targets: Any,
        seeds: Any = None,
        seed: int | torch.Generator = 0,
        q_current: Any = None,
    ) -> IKArrays:
        arr = targets
        if type(arr) is not np.ndarray or arr.dtype != np.float64:
            arr = as_real_array(targets, "targets")
            if isinstance(arr, torch.Tensor):
                arr = arr.detach().cpu().to(torch.float64).numpy()
            elif arr.dtype != np.float64:
                arr = arr.astype(np.float64)
        arr = prepare_targets(arr)  # the checks and errors of IKProblem
        kind = "pose" if arr.ndim == 3 else "position" if arr.shape[1] == 3 else "axis"
        spec = self._problems[kind]
        b = arr.shape[0]
        if seeds is not None:
            s = as_real_array(seeds, "seeds")
            seeds = check_seeds(spec, torch.as_tensor(s), batch_size=b)
        if type(seed) is not int and isinstance(seed, torch.Generator):  # (isinstance: ~1 µs)
            check_generator(spec, seed)
            gen = seed
        else:
            seed, gen = check_seed(seed), None
        rows = np.ascontiguousarray(arr if kind != "pose" else arr[:, :3, :].reshape(b, 12))
        call = Call(spec, True, b, rows, seeds, gen, None if gen else seed)
        if q_current is not None:
            q_now = as_real_array(q_current, "q_current")
            call.q_current = check_q_current(spec, torch.as_tensor(q_now), batch_size=b)
        out = self._method.run(call).host()
        rot = out.rot_rad
        return IKArrays(
            out.q,
            out.success,
            out.err_m * 1000.0,
            None if rot is None else np.degrees(rot),
            out.iterations,
            out.candidates if self._many else None,
        )

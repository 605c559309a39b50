"""`ikml.IK`: a method bound to one robot and its tolerances, called on numpy arrays.

The low-latency entry point, for a control loop that asks for one target at a time::

    ik = ikml.IK("lm", robot="iiwa7")          # built once (config, checkpoint, kernels)
    out = ik(np.array([[0.4, 0.1, 0.5]]))      # (B, 3) positions [m] -> out.q (B, 7) [rad]

It returns what `ikml.solve` returns, as numpy arrays (`IKArrays`). Where the method has a
host path (`ikml.solvers.base.host_path_of`: the compiled Newton refiners, position predictors
and hybrids of them, on CPU) a call runs on arrays end to end, a few microseconds above the
compiled solve itself; every other method, and axis targets, go through ``solve`` and cost what
it costs. Bad input raises the ValueError that `ikml.solve` raises.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np
import torch

from ikml.inputs import MAX_ABS_POSITION_M, check_targets
from ikml.problem import IKProblem
from ikml.robot import Robot
from ikml.solvers.base import HostPath, Solver, draw_seed, host_path_of

__all__ = ["IK", "IKArrays"]


class IKArrays(NamedTuple):
    """The result of an `IK` call, numpy arrays over B targets."""

    q: np.ndarray  # (B, n) [rad] float64: the best joint vector per target
    success: np.ndarray  # (B,) bool: within tol_mm (and rot_tol_deg) and within the limits
    err_mm: np.ndarray  # (B,) position error of q [mm]
    rot_err_deg: np.ndarray | None  # (B,) orientation error [deg]; None for position targets
    iterations: np.ndarray  # (B,) int64 iterations spent


_DUMMY = {
    "position": np.zeros((1, 3)),
    "pose": np.eye(4)[None],
    "axis": np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]),
}
_MASK63 = (1 << 63) - 1


def _draws(seed: int | torch.Generator) -> Callable[[], int]:
    """The draws of one call: from a ``torch.Generator`` (advancing it, as `Solver.solve`
    does), or for an integer seed a Weyl sequence from it (a torch generator per call costs
    ~4 µs, as much as a one-target solve; the kernels mix every value through splitmix64 per
    target, so consecutive seeds give unrelated start points)."""
    if isinstance(seed, torch.Generator):
        return lambda: draw_seed(seed)
    state = [(seed * 0xD1342543DE82EF95) & _MASK63]

    def draw() -> int:
        value = state[0]
        state[0] = (value + 0x9E3779B97F4A7C15) & _MASK63
        return value

    return draw


def _small_positions_ok(arr: np.ndarray) -> bool:
    """A few positions (B, 3) finite and within `MAX_ABS_POSITION_M`, on plain floats (a
    numpy or torch check costs microseconds, like the solve). NaN fails the comparison."""
    if arr.shape[0] == 1:
        ((x, y, z),) = arr.tolist()
        return -_BOUND <= x <= _BOUND and -_BOUND <= y <= _BOUND and -_BOUND <= z <= _BOUND
    return all(map(_BOUND.__ge__, map(abs, arr.ravel().tolist())))


_BOUND = float(MAX_ABS_POSITION_M)


def _kind(arr: np.ndarray) -> str | None:
    if arr.ndim == 2 and arr.shape[1] == 3:
        return "position"
    if arr.ndim == 3 and arr.shape[1:] == (4, 4):
        return "pose"
    if arr.ndim == 2 and arr.shape[1] == 6:
        return "axis"
    return None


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
        axis = tuple(float(a) for a in tool_axis)
        self._problems = {
            kind: IKProblem(
                self.robot,
                torch.from_numpy(t),
                tol_mm=tol_mm,
                rot_tol_deg=rot_tol_deg,
                tool_axis=axis,
            )
            for kind, t in _DUMMY.items()
        }
        self._paths: dict[tuple[str, bool], HostPath] = {}

    def __repr__(self) -> str:
        return f"IK(solver={self.solver.name!r}, robot={self.robot.name!r})"

    def __call__(
        self,
        targets: Any,
        seeds: Any = None,
        seed: int | torch.Generator = 0,
    ) -> IKArrays:
        arr = targets
        if type(arr) is not np.ndarray or arr.dtype != np.float64:
            arr = _array(targets, "targets")
        kind = _kind(arr)
        if kind is None or arr.shape[0] == 0:
            return self._solve(arr, seeds, seed)  # IKProblem raises what is wrong
        if type(seed) is not int and not isinstance(seed, torch.Generator):
            seed = _seed_int(seed)
        if kind != "position" or arr.shape[0] > 8 or not _small_positions_ok(arr):
            check_targets(torch.from_numpy(arr))  # raises IKProblem's error for bad rows
        s = None
        if seeds is not None:
            s = self._seeds(seeds, arr.shape[0])
            if s is None:
                return self._solve(arr, seeds, seed)  # check_seeds raises what is wrong
        path = self._path(kind, s is not None)
        if path is None:
            return self._solve(arr, seeds, seed)
        tgt = arr if kind != "pose" else arr[:, :3, :].reshape(arr.shape[0], 12)
        out = path(np.ascontiguousarray(tgt), s, _draws(seed))
        return IKArrays(
            out.q,
            out.success,
            out.err_m * 1000.0,
            None if out.rot_rad is None else np.degrees(out.rot_rad),
            out.iterations,
        )

    def _path(self, kind: str, seeded: bool) -> HostPath | None:
        path = self._paths.get((kind, seeded))
        if path is None and kind != "axis":  # axis directions are normalised by IKProblem
            path = host_path_of(self.solver, self._problems[kind], seeded)
            if path is not None:  # None may pass (a checkpoint not trained yet): ask again
                self._paths[(kind, seeded)] = path
        return path

    def _seeds(self, seeds: Any, b: int) -> np.ndarray | None:
        """Seeds (B, S, n) float64, clamped into the limits; None where they are not valid
        (`ikml.solvers.base.check_seeds` then says why)."""
        from ikml.kernels.chain import clamp_checked

        try:
            s = _array(seeds, "seeds")
        except (TypeError, ValueError):
            return None
        n = self.robot.dof
        if s.ndim == 2:
            s = s[:, None, :]
        if s.dtype != np.float64 or s.ndim != 3 or s.shape[0] != b or s.shape[2] != n:
            return None
        if s.shape[1] < 1:
            return None
        flat = np.ascontiguousarray(s.reshape(-1, n))
        clamped, bad = clamp_checked(flat, *self.robot.limit_bounds(np.float64, 1e-6),
                                     *self.robot.limit_bounds(np.float64))  # fmt: skip
        return None if bad >= 0 else clamped.reshape(s.shape)

    def _solve(self, arr: np.ndarray, seeds: Any, seed: int | torch.Generator) -> IKArrays:
        """The call through `Solver.solve` (methods without a host path, and bad input)."""
        from ikml.api import _as_tensor

        problem = self._problems["position"]
        problem = IKProblem(
            self.robot, _as_tensor(arr, "targets", "cpu"), tol_mm=problem.tol_mm,
            rot_tol_deg=problem.rot_tol_deg, tool_axis=problem.tool_axis,
        )  # fmt: skip
        seeds_t = None if seeds is None else _as_tensor(seeds, "seeds", "cpu")
        gen = (
            seed
            if isinstance(seed, torch.Generator)
            else torch.Generator().manual_seed(_seed_int(seed))
        )
        res = self.solver.solve(problem, seeds_t, generator=gen)
        rot = res.rot_err_deg
        return IKArrays(
            res.q.detach().to(torch.float64).numpy(),
            res.success.numpy(),
            res.err_mm.detach().to(torch.float64).numpy(),
            None if rot is None else rot.detach().to(torch.float64).numpy(),
            res.iterations.to(torch.int64).numpy(),
        )


def _array(x: Any, name: str) -> np.ndarray:
    """x as a float64 numpy array of real numbers (the kernels' precision: float32 targets give
    the result `ikml.solve` gives them)."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    elif not isinstance(x, np.ndarray):
        if not isinstance(x, list | tuple):
            raise TypeError(f"{name} must be a numpy array, list or tensor, got {type(x).__name__}")
        try:
            x = np.asarray(x)
        except (TypeError, ValueError) as exc:  # ragged nested lists
            raise ValueError(f"{name} must be a numeric array: {exc}") from exc
    if x.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be real numbers, got dtype {x.dtype}")
    return x if x.dtype == np.float64 else x.astype(np.float64)


def _seed_int(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"seed must be an integer or a torch.Generator, got {seed!r}")
    return int(seed)

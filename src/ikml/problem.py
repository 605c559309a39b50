"""`IKProblem`: B IK queries against one robot, their tolerances, and the one ranking rule.

Units: metres and radians in every computation. This module is also the API's edge: the
tolerances a caller gives (`IKProblem.tol_mm`, ``rot_tol_deg``) and the errors a result reports
(`IKResult.err_mm`, ``history_mm``, ``rot_err_deg``) are millimetres and degrees, converted here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ikml.inputs import check_targets, target_kind
from ikml.result import IKResult
from ikml.robot import Robot
from ikml.scoring import (
    Z_AXIS,
    check_rows_of,
    host_scorable,
    nearest_rotations,
    pose_errors,
)

__all__ = ["DEFAULT_ROT_WEIGHT", "IKProblem"]

#: metres of score per radian of orientation error: how every solver ranks pose candidates that
#: meet the tolerances equally (1 rad ~ 0.5 m, so 1 deg ~ 9 mm)
DEFAULT_ROT_WEIGHT = 0.5


@dataclass(frozen=True)
class IKProblem:
    """B IK queries against one robot.

    Args:
        robot: the arm.
        targets: one of three kinds, by shape:
            (B, 3) flange positions [m] (the paper's problem);
            (B, 4, 4) flange poses (position + orientation);
            (B, 6) positions [m] + directions: ``targets[:, 3:]`` is where the flange axis
            ``tool_axis`` must point (position + approach direction, the common grasp; rotation
            about that axis is free). Directions are normalised (without overflow, at any
            scale); a zero one is refused. Poses must be rigid transforms (see `POSE_TOL`);
            float64 ones not rigid to rounding are replaced by their nearest rotation
            (`ikml.scoring.nearest_rotations`). Positions within `MAX_ABS_POSITION_M` per axis.
        tol_mm: success threshold on position error [mm] (the paper's 1 mm).
        rot_tol_deg: success threshold on orientation error [deg] (poses: the geodesic angle;
            axis targets: the angle between the tool axis and its target direction).
        tool_axis: (3,) the flange-frame axis that axis targets direct, default z (0, 0, 1).
        history: ask iterative solvers to record ``IKResult.history_mm`` (off by default: it
            costs memory proportional to iterations x targets).
    """

    robot: Robot
    targets: Tensor
    tol_mm: float = 1.0
    rot_tol_deg: float = 1.0
    tool_axis: tuple[float, float, float] = Z_AXIS
    history: bool = False

    def __post_init__(self) -> None:
        t = self.targets
        if not isinstance(t, Tensor):
            raise TypeError(f"targets must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise ValueError(f"targets must be a float tensor, got dtype {t.dtype}")
        if not (t.ndim == 2 and t.shape[1] in (3, 6)) and not (
            t.ndim == 3 and t.shape[1:] == (4, 4)
        ):
            raise ValueError(
                "targets must be (B, 3) positions [m], (B, 4, 4) poses or (B, 6) positions + "
                f"tool-axis directions, got {tuple(t.shape)}"
            )
        if t.shape[0] == 0:
            raise ValueError("targets is empty (B = 0)")
        check_targets(t)
        if not (self.tol_mm > 0 and math.isfinite(self.tol_mm)):
            raise ValueError(f"tol_mm must be a positive number, got {self.tol_mm}")
        if not (self.rot_tol_deg > 0 and math.isfinite(self.rot_tol_deg)):
            raise ValueError(f"rot_tol_deg must be a positive number, got {self.rot_tol_deg}")
        if self.tool_axis is not Z_AXIS:
            axis = tuple(float(v) for v in self.tool_axis)
            norm = math.sqrt(sum(v * v for v in axis)) if len(axis) == 3 else 0.0
            if not (norm > 0 and math.isfinite(norm)):
                raise ValueError(f"tool_axis must be a non-zero 3-vector, got {self.tool_axis}")
            object.__setattr__(self, "tool_axis", tuple(v / norm for v in axis))
        if t.ndim == 2 and t.shape[1] == 6:
            d = t[:, 3:]
            length = d.norm(dim=1)
            if not bool(((length - 1.0).abs() < 1e-12).all()):
                # scale by the largest component first: the norm of (1e200, 0, 0) overflows to
                # inf and of (1e-200, 0, 0) underflows to 0, and either made the direction 0,
                # which every orientation then met
                scale = d.abs().amax(dim=1, keepdim=True)
                if not bool((scale > 0).all()):
                    bad = (scale[:, 0] <= 0).nonzero()[:, 0].tolist()
                    raise ValueError(f"targets rows {bad[:10]} have a zero tool-axis direction")
                d = d / scale
                d = d / d.norm(dim=1, keepdim=True)
                object.__setattr__(self, "targets", torch.cat([t[:, :3], d], dim=1))
        elif t.ndim == 3 and t.dtype == torch.float64:
            # a pose rigid only to float32 precision (RᵀR - I ~ 1e-7, as another library's FK
            # gives it) is asked for as its nearest rotation: the solvers converge to that
            # one, and the errors are measured against it. A float32 tensor cannot hold a
            # rotation better than its rounding, so only float64 targets are projected.
            pose = nearest_rotations(t)
            if pose is not None:
                object.__setattr__(self, "targets", pose)

    @property
    def batch_size(self) -> int:
        return self.targets.shape[0]

    @property
    def kind(self) -> str:
        """``"position"``, ``"pose"`` or ``"axis"`` (position + tool-axis direction)."""
        return target_kind(self.targets)

    @property
    def full_pose(self) -> bool:
        return self.targets.ndim == 3

    @property
    def positions(self) -> Tensor:
        """(B, 3) the target positions [m], whatever the kind."""
        t = self.targets
        if t.ndim == 3:
            return t[:, :3, 3]
        return t if t.shape[1] == 3 else t[:, :3]

    @property
    def tol_m(self) -> float:
        return self.tol_mm / 1000.0

    @property
    def rot_tol_rad(self) -> float:
        return math.radians(self.rot_tol_deg)

    def rows(self, index: slice | Tensor) -> IKProblem:
        """The same problem on some of its targets (a chunk, the unsolved ones)."""
        return IKProblem(self.robot, self.targets[index], self.tol_mm, self.rot_tol_deg,
                         self.tool_axis, self.history)  # fmt: skip

    def axis_tensor(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """(3,) `tool_axis` as a tensor on the targets' device."""
        return torch.tensor(self.tool_axis, dtype=dtype, device=self.targets.device)

    def converged(self, err_m: Tensor, rot_err_rad: Tensor | None) -> Tensor:
        """Whether errors (...,) meet the tolerances (limits not checked)."""
        ok = err_m < self.tol_m
        if rot_err_rad is not None:
            ok = ok & (rot_err_rad < self.rot_tol_rad)
        return ok

    def score(self, err_m: Tensor, rot_err_rad: Tensor | None, rot_weight: float) -> Tensor:
        """The one ranking score of candidates that meet the tolerances equally:
        ``err_m + rot_weight * rot_err_rad`` [m] (rot_weight in metres per radian)."""
        return err_m if rot_err_rad is None else err_m + rot_weight * rot_err_rad

    def better(
        self,
        err_new: Tensor,
        rot_new: Tensor | None,
        err_old: Tensor,
        rot_old: Tensor | None,
        rot_weight: float,
    ) -> Tensor:
        """Where the new candidate beats the old: converged first, then the lower `score`."""
        c_new, c_old = self.converged(err_new, rot_new), self.converged(err_old, rot_old)
        lower = self.score(err_new, rot_new, rot_weight) < self.score(err_old, rot_old, rot_weight)
        return (c_new & ~c_old) | ((c_new == c_old) & lower)

    def best_of(
        self, err_m: Tensor, rot_err_rad: Tensor | None, rot_weight: float = DEFAULT_ROT_WEIGHT
    ) -> Tensor:
        """(B,) index of each target's best of K candidates with errors (B, K): converged
        first, then the lower `score` (the same rule as `better`)."""
        conv = self.converged(err_m, rot_err_rad)
        score = self.score(err_m, rot_err_rad, rot_weight)
        return torch.where(conv.any(dim=1, keepdim=True) & ~conv, math.inf, score).argmin(dim=1)

    def errors(self, q: Tensor) -> tuple[Tensor, Tensor | None]:
        """err_m (B,), rot_err_rad (B,) or None of joint vectors q (B, n), in float64."""
        t, q = self.targets.detach(), q.detach()
        return pose_errors(
            self.robot,
            q if q.dtype == torch.float64 else q.to(torch.float64),
            t if t.dtype == torch.float64 else t.to(torch.float64),
            self.tool_axis,
        )

    def result_from_host(
        self,
        q: np.ndarray | Tensor,
        err_m: np.ndarray,
        rot_rad: np.ndarray | None,
        success: np.ndarray,
        iterations: np.ndarray,
        time_s: float,
        stage_times_s: dict[str, float],
        history_m: np.ndarray | None = None,
    ) -> IKResult:
        """An `IKResult` from a compiled solver's numpy outputs: q (B, n) [rad], err_m (B,),
        rot_rad (B,) or None, success (B,) (converged AND within the limits, as the solver
        checked it), iterations (B,), history_m (T, B) [m]. The errors must be the float64 FK
        of this very q; nothing is recomputed."""
        dt = self.targets.dtype

        def as_dt(a: np.ndarray) -> Tensor:
            x = torch.from_numpy(a)
            return x if x.dtype == dt else x.to(dt)

        return IKResult(
            q=q if isinstance(q, Tensor) else torch.from_numpy(q),
            err_mm=as_dt(err_m * 1000.0),
            success=torch.from_numpy(success),
            iterations=torch.from_numpy(iterations),
            time_s=float(time_s),
            stage_times_s=stage_times_s,
            history_mm=None if history_m is None else torch.from_numpy(history_m * 1000.0),
            rot_err_deg=None if rot_rad is None else as_dt(np.degrees(rot_rad)),
        )

    def result(
        self,
        q: Tensor,
        iterations: Tensor | int = 0,
        time_s: float = 0.0,
        stage_times_s: dict[str, float] | None = None,
        history_mm: Tensor | None = None,
        errors: tuple[Tensor, Tensor | None] | None = None,
        success: Tensor | None = None,
    ) -> IKResult:
        """Score the best joint vector per target into an `IKResult`.

        Args:
            q: (B, n) [rad], any float dtype; errors are computed in float64.
            iterations: (B,) or a scalar count.
            history_mm: (T, B) best error so far per iteration [mm], optional.
            errors: (err_m (B,), rot_err_rad (B,) or None) of q if the caller has them exactly
                (float64 FK of this very q); otherwise they are computed.
            success: (B,) with ``errors``: converged and within the limits, if the caller
                checked exactly that; otherwise it is computed.
        """
        if errors is None and history_mm is None and host_scorable(q, self.targets):
            # small CPU results: score and assemble on numpy arrays (a handful of calls
            # instead of ~15 torch ops)
            err_np, rot_np, ok = check_rows_of(self, q.detach().numpy())
            if isinstance(iterations, Tensor):
                it = iterations.to(torch.long).numpy()
            elif iterations == 0:
                it = np.zeros(self.batch_size, dtype=np.int64)
            else:
                it = np.full(self.batch_size, int(iterations), dtype=np.int64)
            return self.result_from_host(q, err_np, rot_np, ok, it, time_s,
                                         dict(stage_times_s or {}))  # fmt: skip
        err_m, rot = self.errors(q) if errors is None else errors
        if success is None or errors is None:
            success = self.converged(err_m, rot) & self.robot.within_limits(q.detach())
        if not isinstance(iterations, Tensor):
            iterations = torch.full(
                (self.batch_size,), int(iterations), dtype=torch.long, device=q.device
            )
        elif iterations.dtype != torch.long or iterations.device != q.device:
            iterations = iterations.to(device=q.device, dtype=torch.long)
        dt = self.targets.dtype
        err_mm = err_m * 1000.0
        rot_deg = None if rot is None else torch.rad2deg(rot)
        return IKResult(
            q=q,
            err_mm=err_mm if err_mm.dtype == dt else err_mm.to(dt),
            success=success,
            iterations=iterations,
            time_s=float(time_s),
            stage_times_s=dict(stage_times_s or {}),
            history_mm=history_mm,
            rot_err_deg=rot_deg if rot_deg is None or rot_deg.dtype == dt else rot_deg.to(dt),
        )

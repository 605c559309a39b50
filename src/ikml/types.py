"""The problem and result types every solver shares, and the one error function (`pose_errors`).

Units: metres and radians in every computation. This module is also the API's edge: the
tolerances a caller gives (`IKProblem.tol_mm`, ``rot_tol_deg``) and the errors a result reports
(`IKResult.err_mm`, ``history_mm``, ``rot_err_deg``) are millimetres and degrees, converted here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.robot import Robot

__all__ = [
    "DEFAULT_ROT_WEIGHT",
    "MAX_ABS_POSITION_M",
    "POSE_TOL",
    "IKProblem",
    "IKResult",
    "pose_errors",
]

# a rigid pose: rotation block R with max |RᵀR - I| <= POSE_TOL and |det R - 1| <= POSE_TOL, bottom
# row within POSE_TOL of [0 0 0 1]. 1e-5 admits float32 poses (an FK chain in float32 drifts by
# ~1e-6) and changes no orientation error by more than ~6e-4 degrees.
POSE_TOL = 1e-5
# positions are refused beyond 1000 km: far past any arm's reach, and squared errors of
# anything below it stay finite even in float32 (whose squares overflow near 1.8e19)
MAX_ABS_POSITION_M = 1e6


def _check_targets(t: Tensor) -> None:
    """ValueError naming the first offending rows of (B, 3), (B, 6) or (B, 4, 4) targets."""
    b = t.shape[0]
    host = t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)
    arr = t.detach().numpy() if host else None
    few = host and b <= 8  # a one-target solve costs microseconds: plain floats for a few rows
    rows = arr.tolist() if few else None
    pos_of = (lambda x: x[:, :3, 3]) if t.ndim == 3 else (lambda x: x[:, :3])
    if few:
        flat = [v for row in rows for v in (row if t.ndim == 2 else row[0] + row[1] + row[2])]
        pos = [row[:3] for row in rows] if t.ndim == 2 else [[r[0][3], r[1][3], r[2][3]]
                                                              for r in rows]  # fmt: skip
        ok = all(math.isfinite(v) for v in flat) and all(
            abs(v) <= MAX_ABS_POSITION_M for p in pos for v in p
        )
        if t.ndim == 3:
            ok = ok and all(math.isfinite(v) for r in rows for v in r[3])
    else:
        # one numpy pass on the CPU: NaN fails the bound too
        ok = (
            host
            and bool((np.abs(pos_of(arr)) <= MAX_ABS_POSITION_M).all())
            and bool(np.isfinite(arr).all())
        )
    if not ok:
        finite = torch.isfinite(t).reshape(b, -1).all(dim=1)
        if not bool(finite.all()):
            bad = (~finite).nonzero()[:, 0].tolist()
            raise ValueError(f"targets has non-finite values in rows {bad[:10]}")
        huge = pos_of(t).abs().amax(dim=1) > MAX_ABS_POSITION_M
        if bool(huge.any()):
            bad = huge.nonzero()[:, 0].tolist()
            raise ValueError(
                f"targets has positions beyond {MAX_ABS_POSITION_M:g} m in rows {bad[:10]} "
                "(positions are in metres)"
            )
    if t.ndim == 2:
        return
    if few:
        per_row = [_rigidity_of(row) for row in rows]
        if max(max(d) for d in per_row) <= POSE_TOL:
            return
        devs = tuple(np.asarray(d) for d in zip(*per_row))
    elif host:
        # entries batch last, m[4 i + j] = T[:, i, j] (16, B)
        m = np.ascontiguousarray(arr.astype(np.float64, copy=False).reshape(b, 16).T)
        devs = _rigidity_deviations(m, np.maximum)
    else:
        m = t.detach().to(torch.float64).reshape(b, 16).T.contiguous()
        devs = tuple(d.cpu().numpy() for d in _rigidity_deviations(m, torch.maximum))
    for dev, what in zip(
        devs,
        (
            "bottom row is not [0 0 0 1] (max deviation",
            "rotation block is not orthonormal (max |RᵀR - I|",
            "rotation block is not a proper rotation (|det R - 1|",
        ),
    ):
        rows = np.flatnonzero(dev > POSE_TOL).tolist()
        if rows:
            raise ValueError(
                f"targets[{rows[0]}] is not a rigid pose: {what} = {float(dev[rows[0]]):.3g} > "
                f"{POSE_TOL:g}); bad rows {rows[:10]}"
            )


def _rigidity_of(pose: list) -> tuple[float, float, float]:
    """`_rigidity_deviations` of one 4x4 pose given as nested lists."""
    (a, b, c, _), (d, e, f, _), (g, h, i, _), bottom = pose
    dots = (
        a * a + d * d + g * g - 1.0,
        b * b + e * e + h * h - 1.0,
        c * c + f * f + i * i - 1.0,
        a * b + d * e + g * h,
        a * c + d * f + g * i,
        b * c + e * f + h * i,
    )
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    worst_bottom = max(abs(bottom[0]), abs(bottom[1]), abs(bottom[2]), abs(bottom[3] - 1.0))
    return worst_bottom, max(abs(x) for x in dots), abs(det - 1.0)


def _rigidity_deviations(m, maximum) -> tuple:
    """From the 16 entries of B poses batch last (numpy or torch, (16, B)): the worst deviation
    of the bottom row from [0 0 0 1], of RᵀR from I and of det R from 1, each (B,)."""
    c0, c1, c2 = (m[0], m[4], m[8]), (m[1], m[5], m[9]), (m[2], m[6], m[10])

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    def worst(*values):
        out = abs(values[0])
        for v in values[1:]:
            out = maximum(out, abs(v))
        return out

    cross = (
        c1[1] * c2[2] - c1[2] * c2[1],
        c1[2] * c2[0] - c1[0] * c2[2],
        c1[0] * c2[1] - c1[1] * c2[0],
    )
    bottom = worst(m[12], m[13], m[14], m[15] - 1.0)
    ortho = worst(
        dot(c0, c0) - 1.0,
        dot(c1, c1) - 1.0,
        dot(c2, c2) - 1.0,
        dot(c0, c1),
        dot(c0, c2),
        dot(c1, c2),
    )
    return bottom, ortho, abs(dot(c0, cross) - 1.0)


_Z_AXIS = (0.0, 0.0, 1.0)
#: metres of score per radian of orientation error: how every solver ranks pose candidates that
#: meet the tolerances equally (1 rad ~ 0.5 m, so 1 deg ~ 9 mm)
DEFAULT_ROT_WEIGHT = 0.5
_KIND_CODES = {"position": 0, "pose": 1, "axis": 2}  # ikml.kernels.chain.KIND_*
_AXIS_Z64 = np.array(_Z_AXIS)


def pose_errors(
    robot: Robot,
    q: Tensor,
    targets: Tensor,
    tool_axis: Sequence[float] | Tensor = _Z_AXIS,
) -> tuple[Tensor, Tensor | None]:
    """Position and orientation error of joint vectors against targets.

    Float64 CPU tensors off the autograd graph go through the compiled FK (one call instead of
    ~30 torch ops); everything else through torch.

    Args:
        robot: the arm.
        q: (N, n) [rad] joint vectors.
        targets: (N, 3) positions [m], (N, 4, 4) poses, or (N, 6) positions + unit tool-axis
            directions (see `IKProblem`).
        tool_axis: (3,) the flange axis that axis targets direct (default z).

    Returns:
        err_m (N,) Euclidean position error [m]; rot_err_rad (N,) the geodesic rotation error
        (poses) or the angle between the tool axis and its target direction (axis targets)
        [rad], None for position targets.
    """
    kind = _target_kind(targets)
    if _host_scorable(q, targets):
        return _pose_errors_compiled(robot, q, targets, kind, tool_axis)
    if kind == "position":
        return torch.linalg.norm(robot.fk_unchecked(q) - targets, dim=-1), None
    pose = robot.fk_pose_unchecked(q)
    pos = targets[:, :3] if kind == "axis" else targets[:, :3, 3]
    err_m = torch.linalg.norm(pose[:, :3, 3] - pos, dim=-1)
    if kind == "axis":
        axis = torch.as_tensor(tool_axis, dtype=pose.dtype, device=pose.device)
        a = pose[:, :3, :3] @ axis  # (N, 3)
        b = targets[:, 3:]
        cross = torch.linalg.cross(a, b, dim=-1).norm(dim=-1)
        return err_m, torch.atan2(cross, (a * b).sum(dim=-1))
    # trace(R_target^T R) = 1 + 2 cos(angle)
    tr = (targets[:, :3, :3] * pose[:, :3, :3]).sum(dim=(-2, -1))
    rot_err = torch.acos(((tr - 1.0) / 2.0).clamp(-1.0, 1.0))
    return err_m, rot_err


def _host_scorable(q: Tensor, targets: Tensor) -> bool:
    """Float64 CPU tensors off the autograd graph, with the compiled FK at hand."""
    return (
        q.dtype == torch.float64
        and targets.dtype == torch.float64
        and q.device.type == "cpu"
        and targets.device.type == "cpu"
        and not (q.requires_grad or targets.requires_grad)
        and kernels.available()
    )


def _check_host(
    problem: IKProblem, q: np.ndarray
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Errors and success (converged, inside the limits) of q (B, n) float64 numpy against the
    problem's targets, in one compiled call."""
    from ikml.kernels.chain import check_rows  # numba loads on first use

    pre, post, limits = problem.robot.kernel_chain(np.float64)
    kind = problem.kind
    t = problem.targets.detach()
    t_np = np.ascontiguousarray((t[:, :3, :].reshape(-1, 12) if kind == "pose" else t).numpy())
    axis = _AXIS_Z64 if problem.tool_axis is _Z_AXIS else np.asarray(problem.tool_axis)
    threads = kernels.threads_for(q.shape[0])
    err, rot, ok = check_rows(_KIND_CODES[kind], np.ascontiguousarray(q), t_np, axis, pre, post,
                              limits, problem.tol_m, problem.rot_tol_rad, threads)  # fmt: skip
    return err, None if kind == "position" else rot, ok


def _target_kind(targets: Tensor) -> str:
    if targets.ndim == 3:
        return "pose"
    return "axis" if targets.shape[-1] == 6 else "position"


def _pose_errors_compiled(
    robot: Robot, q: Tensor, targets: Tensor, kind: str, tool_axis
) -> tuple[Tensor, Tensor | None]:
    from ikml.kernels.chain import score_rows  # numba loads on first use

    pre, post, _ = robot.kernel_chain(np.float64)
    q_np = np.ascontiguousarray(q.numpy())
    if kind == "pose":
        t_np = np.ascontiguousarray(targets[:, :3, :].numpy()).reshape(-1, 12)
    else:
        t_np = np.ascontiguousarray(targets.numpy())
    axis = _AXIS_Z64 if tool_axis is _Z_AXIS else np.asarray(tool_axis, dtype=np.float64)
    threads = kernels.threads_for(q_np.shape[0])
    err_m, rot = score_rows(_KIND_CODES[kind], q_np, t_np, axis, pre, post, threads)
    return torch.from_numpy(err_m), None if kind == "position" else torch.from_numpy(rot)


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
            about that axis is free). Directions are normalised; a zero one is refused.
            Poses must be rigid transforms (see `POSE_TOL`); positions within
            `MAX_ABS_POSITION_M` per axis.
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
    tool_axis: tuple[float, float, float] = _Z_AXIS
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
        _check_targets(t)
        if not (self.tol_mm > 0 and math.isfinite(self.tol_mm)):
            raise ValueError(f"tol_mm must be a positive number, got {self.tol_mm}")
        if not (self.rot_tol_deg > 0 and math.isfinite(self.rot_tol_deg)):
            raise ValueError(f"rot_tol_deg must be a positive number, got {self.rot_tol_deg}")
        if self.tool_axis is not _Z_AXIS:
            axis = tuple(float(v) for v in self.tool_axis)
            norm = math.sqrt(sum(v * v for v in axis)) if len(axis) == 3 else 0.0
            if not (norm > 0 and math.isfinite(norm)):
                raise ValueError(f"tool_axis must be a non-zero 3-vector, got {self.tool_axis}")
            object.__setattr__(self, "tool_axis", tuple(v / norm for v in axis))
        if t.ndim == 2 and t.shape[1] == 6:
            length = t[:, 3:].norm(dim=1)
            if not bool((length > 1e-9).all()):
                bad = (length <= 1e-9).nonzero()[:, 0].tolist()
                raise ValueError(f"targets rows {bad[:10]} have a zero tool-axis direction")
            if not bool(((length - 1.0).abs() < 1e-12).all()):
                object.__setattr__(
                    self, "targets", torch.cat([t[:, :3], t[:, 3:] / length[:, None]], dim=1)
                )

    @property
    def batch_size(self) -> int:
        return self.targets.shape[0]

    @property
    def kind(self) -> str:
        """``"position"``, ``"pose"`` or ``"axis"`` (position + tool-axis direction)."""
        return _target_kind(self.targets)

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
        if errors is None and history_mm is None and _host_scorable(q, self.targets):
            # small CPU results: score and assemble on numpy arrays (a handful of calls
            # instead of ~15 torch ops)
            err_np, rot_np, ok = _check_host(self, q.detach().numpy())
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


@dataclass(frozen=True)
class IKResult:
    """The best candidate per target and how it was found.

    Attributes:
        q: (B, n) [rad] best joint vector per target.
        err_mm: (B,) position error of q [mm].
        success: (B,) bool: error below tolerance AND q within the joint limits.
        iterations: (B,) iterations used (0 for one-shot predictors; summed over stages).
        time_s: wall time of the whole solve [s].
        stage_times_s: wall time per stage of a pipeline [s].
        history_mm: (T, B) best error so far after each iteration [mm], or None.
        rot_err_deg: (B,) orientation error [deg] for pose and axis targets, else None.
        candidates: (B, S, n) [rad] the ranked candidates (best first, ``q`` among them) that a
            one-shot stage hands on to the next stage of a `Pipeline` as its seeds, or None
            (then the next stage starts from ``q``).
    """

    q: Tensor
    err_mm: Tensor
    success: Tensor
    iterations: Tensor
    time_s: float
    stage_times_s: dict[str, float] = field(default_factory=dict)
    history_mm: Tensor | None = None
    rot_err_deg: Tensor | None = None
    candidates: Tensor | None = None

    @property
    def success_rate(self) -> float:
        return float(self.success.double().mean())

    @staticmethod
    def concat(parts: list[IKResult]) -> IKResult:
        """Results of consecutive chunks of one batch as one result (histories padded by each
        target's last value; times added)."""
        hist = None
        if all(p.history_mm is not None for p in parts):
            t_max = max(p.history_mm.shape[0] for p in parts)
            hist = torch.cat(
                [torch.cat([h, h[-1:].expand(t_max - h.shape[0], -1)])
                 for h in (p.history_mm for p in parts)], dim=1)  # fmt: skip
        rot = None if parts[0].rot_err_deg is None else torch.cat([p.rot_err_deg for p in parts])
        cands = None
        if all(p.candidates is not None for p in parts):
            s_min = min(p.candidates.shape[1] for p in parts)
            cands = torch.cat([p.candidates[:, :s_min] for p in parts])
        times: dict[str, float] = {}
        for p in parts:
            for k, v in p.stage_times_s.items():
                times[k] = times.get(k, 0.0) + v
        return IKResult(
            q=torch.cat([p.q for p in parts]),
            err_mm=torch.cat([p.err_mm for p in parts]),
            success=torch.cat([p.success for p in parts]),
            iterations=torch.cat([p.iterations for p in parts]),
            time_s=sum(p.time_s for p in parts),
            stage_times_s=times,
            history_mm=hist,
            rot_err_deg=rot,
            candidates=cands,
        )

    def __repr__(self) -> str:
        return (
            f"IKResult(B={self.q.shape[0]}, success_rate={self.success_rate:.4f}, "
            f"median_err_mm={float(self.err_mm.double().median()):.3g}, time_s={self.time_s:.4g})"
        )

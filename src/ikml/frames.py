"""Frames and limit margins at the API's edge (`ikml.solve`, `ikml.IK`): a world frame the base
stands in, a tool frame after the flange, limits kept away from.

The solvers know one frame and one end frame: an `IKProblem`'s targets are the flange's, in the
robot's base frame. What a caller gives in other frames is brought there first, and the answer
comes back in joint space, where frames change nothing:

- ``base_pose`` (4, 4) or (B, 4, 4) [m]: the base's pose in the world the targets are given in.
  Targets become ``inv(T_base) @ T`` (poses), ``R^T (p - t)`` (positions; the position of an axis
  target) and ``R^T d`` (the direction of an axis target). Rigid maps keep distances and angles,
  so the errors are the same in either frame.
- ``tool_offset`` (4, 4) [m]: the tool frame in the flange frame. A pose target of the tool is a
  pose target of the flange, ``T @ inv(T_tool)``: any method solves it, a learned one included;
  its errors and success are re-scored at the tool (`Framing.rescore`), and the flange solved to
  tolerances that put the tool within the caller's (`tool_tolerances`). A position or axis target
  of the tool says nothing of the flange without the orientation, so it is solved on
  ``robot.with_tool(T_tool)``, the arm whose flange is the tool: a method without a learned
  predictor (`lm`, `nr`, the population methods, ...). A predictor's checkpoint was trained for
  the bare flange, and is refused by `RobotMismatchError` re-worded (`tool_mismatch`).
- ``limit_margin_rad`` / ``limit_margin_m`` (>= 0): the solve runs on ``robot.with_limits`` with
  every limited joint's range shrunk by the margin at both ends (revolute joints by the first,
  prismatic ones by the second [m]; continuous joints have no limit to keep off and are left
  alone), and the result reports each solution's distance to the *original* limits
  (`limit_margins`).

`IKProblem` and ``solver.solve`` stay in the base frame and at the flange: compose them with
`express_targets` and `margin_robot` for the same effect.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ikml.inputs import POSE_TOL, _rigidity_deviations, as_real_array, nearest_rotations
from ikml.options import option_float
from ikml.robot import Robot

__all__ = [
    "POSE_ON_LOW_DOF",
    "Framing",
    "LowDofPoseWarning",
    "MarginMeter",
    "check_pose_on_low_dof",
    "check_transform",
    "express_targets",
    "frame",
    "limit_margins",
    "margin_robot",
    "parent_hash",
    "pose_fit",
    "rigid_inverse",
    "tool_mismatch",
    "tool_tolerances",
]

#: what a full-pose target (B, 4, 4) on an arm of fewer than 6 joints does
POSE_ON_LOW_DOF = ("warn", "error", "ignore")


class LowDofPoseWarning(UserWarning):
    """A full pose asked of an arm with fewer than 6 joints (`pose_fit`)."""


# ---------------------------------------------------------------------------- transforms
def check_transform(
    x: Any, name: str, batch_size: int | None = None, any_rows: bool = False
) -> np.ndarray:
    """A rigid transform (4, 4), or with ``batch_size`` (or ``any_rows``) one per row (B, 4, 4),
    as float64 numpy.

    ValueError naming ``name``: another shape, a (B, 4, 4) whose B is not ``batch_size``,
    non-finite entries, a bottom row other than [0 0 0 1], a rotation block that is not a proper
    rotation (the tolerance of pose targets, `ikml.inputs.POSE_TOL`). A rotation rigid only to
    float32 precision is replaced by its nearest rotation, as pose targets are.
    """
    arr = as_real_array(x, name)
    if isinstance(arr, Tensor):
        arr = arr.detach().cpu().to(torch.float64).numpy()
    arr = np.array(arr, dtype=np.float64)  # a copy: the caller's array is never changed
    per_row = (batch_size is not None or any_rows) and arr.ndim == 3
    if arr.shape != (4, 4) and not (per_row and arr.shape[1:] == (4, 4) and len(arr)):
        shapes = (
            "(4, 4)" if batch_size is None and not any_rows
            else "(4, 4) or (B, 4, 4)" if batch_size is None
            else f"(4, 4) or (B, 4, 4) with B = {batch_size}"
        )  # fmt: skip
        raise ValueError(f"{name} must be a rigid transform {shapes}, got {arr.shape}")
    if per_row and batch_size is not None and arr.shape[0] != batch_size:
        raise ValueError(
            f"{name} has {arr.shape[0]} rows (B, 4, 4) but there are {batch_size} targets; "
            "give one (4, 4) for every target or one per target"
        )
    rows = arr.reshape(-1, 4, 4)
    finite = np.isfinite(rows).reshape(len(rows), -1).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite).tolist()
        where = name if arr.ndim == 2 else f"{name}{bad[:10]}"
        raise ValueError(f"{where} has non-finite entries")
    m = np.ascontiguousarray(rows.reshape(-1, 16).T)
    for dev, what in zip(
        _rigidity_deviations(m, np.maximum),
        ("bottom row is not [0 0 0 1] (max deviation",
         "rotation block is not orthonormal (max |RᵀR - I|",
         "rotation block is not a proper rotation (|det R - 1|"),
    ):  # fmt: skip
        bad = np.flatnonzero(dev > POSE_TOL).tolist()
        if bad:
            where = name if arr.ndim == 2 else f"{name}[{bad[0]}]"
            raise ValueError(
                f"{where} is not a rigid transform: {what} = {float(dev[bad[0]]):.3g} > "
                f"{POSE_TOL:g})" + ("" if arr.ndim == 2 else f"; bad rows {bad[:10]}")
            )
    rows = rows.copy()
    rows[:, 3] = (0.0, 0.0, 0.0, 1.0)  # exactly: it is multiplied into every target
    fixed = nearest_rotations(torch.from_numpy(rows))
    if fixed is not None:
        rows = fixed.numpy()
    return rows.reshape(arr.shape)


def rigid_inverse(t: np.ndarray) -> np.ndarray:
    """The inverse of rigid transforms (..., 4, 4): [Rᵀ | -Rᵀ p] (exact bottom row)."""
    out = np.zeros_like(t)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ t[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def express_targets(
    targets: np.ndarray | Tensor,
    base_pose: np.ndarray | None = None,
    tool_offset: np.ndarray | None = None,
) -> np.ndarray | Tensor:
    """Targets of the tool in the world -> targets of the flange in the base frame.

    Args:
        targets: (B, 3) positions [m], (B, 4, 4) poses or (B, 6) positions + unit directions,
            checked (`ikml.inputs.prepare_targets`); numpy or torch (computed in float64, returned
            in the targets' dtype and device; differentiable in the targets).
        base_pose: None, (4, 4) or (B, 4, 4) float64 the base's pose in the world
            (`check_transform`).
        tool_offset: None or (4, 4) float64 the tool frame in the flange frame: applied to pose
            targets only (``T @ inv(T_tool)``); position and axis targets of a tool are solved on
            ``robot.with_tool`` instead (`frame`).
    """
    pose = targets.ndim == 3
    if isinstance(targets, Tensor):
        dev, dt = targets.device, targets.dtype
        t = targets.to(torch.float64)

        def conv(a: np.ndarray) -> Tensor:
            return torch.from_numpy(a).to(dev)

        cat = torch.cat
    else:
        dt, t = None, targets

        def conv(a: np.ndarray) -> np.ndarray:
            return a

        cat = np.concatenate
    if pose:
        if base_pose is not None:
            t = conv(rigid_inverse(base_pose)) @ t
        if tool_offset is not None:
            t = t @ conv(rigid_inverse(tool_offset))
    elif base_pose is not None:
        r, p0 = conv(base_pose[..., :3, :3]), conv(base_pose[..., :3, 3])
        # row vectors times R are Rᵀ times column vectors; R (3, 3) or (B, 3, 3) broadcasts
        pos = ((t[:, :3] - p0)[:, None, :] @ r)[:, 0, :]
        if t.shape[1] == 6:
            pos = cat([pos, (t[:, None, 3:] @ r)[:, 0, :]], 1)
        t = pos
    return t if dt is None or t.dtype == dt else t.to(dt)


# ---------------------------------------------------------------------------- limit margins
def parent_hash(robot: Robot) -> str | None:
    """The hash of the robot whose limits ``robot`` shrank (`Robot.with_limits`), else None
    (a checkpoint of that robot fits this one: `ikml.models.base.check_robot`)."""
    return robot.limits_of


def _limited(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """(revolute, prismatic) (n,) bool masks of the joints that have limits to keep off
    (continuous joints wrap: they have none)."""
    pris = np.asarray(robot.is_prismatic, dtype=bool)
    cont = np.asarray(getattr(robot, "is_continuous", np.zeros_like(pris)), dtype=bool)
    return ~pris & ~cont, pris


def margin_robot(
    robot: Robot, limit_margin_rad: float | None = None, limit_margin_m: float | None = None
) -> Robot:
    """``robot`` with every limited joint's range shrunk by the margin at both ends: revolute
    joints by ``limit_margin_rad`` [rad], prismatic ones by ``limit_margin_m`` [m]; continuous
    joints unchanged. The robot itself where both are None or 0.

    ValueError naming the margin where it is negative or not finite, and naming the joint where
    it leaves no range (a margin of at least half the joint's range).
    """
    m_rad = 0.0 if limit_margin_rad is None else option_float(
        "limit_margin_rad", limit_margin_rad, 0.0)  # fmt: skip
    m_m = 0.0 if limit_margin_m is None else option_float("limit_margin_m", limit_margin_m, 0.0)
    if m_rad == 0.0 and m_m == 0.0:
        return robot
    revolute, prismatic = _limited(robot)
    margin = np.where(revolute, m_rad, 0.0) + np.where(prismatic, m_m, 0.0)
    lim = robot.limits.numpy().astype(np.float64)
    shrunk = np.stack([lim[:, 0] + margin, lim[:, 1] - margin], axis=1)
    names = list(getattr(robot, "joint_names", [f"joint {i}" for i in range(robot.dof)]))
    for i in np.flatnonzero(shrunk[:, 0] >= shrunk[:, 1]).tolist():
        unit, option = ("m", "limit_margin_m") if prismatic[i] else ("rad", "limit_margin_rad")
        lo, hi = lim[i].tolist()
        raise ValueError(
            f"{option}={margin[i]:g} leaves joint {i} ({names[i]!r}, limits [{lo:.6g}, "
            f"{hi:.6g}] {unit}) no range: a margin must be below half its range, "
            f"{(hi - lo) / 2:.6g} {unit}"
        )
    return robot.with_limits(shrunk)


def limit_margins(robot: Robot, q: np.ndarray | Tensor) -> tuple[Any, Any]:
    """Each solution's distance to ``robot``'s limits: (B,) [rad] over its revolute joints and
    (B,) [m] over its prismatic ones, the smallest over those joints of min(q - lower,
    upper - q) (negative outside). +inf where the arm has no joint of that kind (continuous
    joints have no limits and count as none): a margin nothing can break. Numpy in, numpy out;
    a tensor in, tensors out (float64, on its device)."""
    return MarginMeter(robot)(q)


class MarginMeter:
    """`limit_margins` of one robot, its bounds and joint masks prepared once (a control loop's
    one-target calls measure in a few microseconds)."""

    def __init__(self, robot: Robot) -> None:
        revolute, prismatic = _limited(robot)
        self.robot = robot
        self.lo, self.hi = (np.ascontiguousarray(b) for b in robot.limit_bounds(np.float64))
        # every joint of one kind (the usual arm): a plain min over the row, no gather
        self.kinds = [None if m.all() else np.flatnonzero(m) for m in (revolute, prismatic)]
        self.empty = [not m.any() for m in (revolute, prismatic)]

    def __call__(self, q: np.ndarray | Tensor) -> tuple[Any, Any]:
        if isinstance(q, Tensor):
            q64 = q.detach().to(torch.float64)
            lim = self.robot.limits.to(q64.device)
            d = torch.minimum(q64 - lim[:, 0], lim[:, 1] - q64)
            out = []
            for idx, empty in zip(self.kinds, self.empty):
                if empty:
                    out.append(torch.full(d.shape[:-1], math.inf, dtype=torch.float64,
                                          device=d.device))  # fmt: skip
                else:
                    sub = d if idx is None else d[..., torch.as_tensor(idx, device=d.device)]
                    out.append(sub.amin(dim=-1))
            return out[0], out[1]
        d = np.minimum(q - self.lo, self.hi - q)
        res = [
            np.full(d.shape[:-1], math.inf) if empty
            else (d if idx is None else d[..., idx]).min(axis=-1)
            for idx, empty in zip(self.kinds, self.empty)
        ]  # fmt: skip
        return res[0], res[1]


# ---------------------------------------------------------------------------- one framed solve
class Framing(NamedTuple):
    """What a framed solve runs and how its answer is read back (`frame`)."""

    robot: Robot  # the robot to solve on: limits shrunk, tool appended (position/axis targets)
    targets: np.ndarray | Tensor  # the flange's targets in the base frame, the solve's
    tool_robot: Robot | None  # pose targets with a tool: the arm whose flange is the tool ...
    tool_targets: np.ndarray | Tensor | None  # ... and its targets in the base frame (re-scoring)
    margins: bool  # whether the result reports `limit_margins` (a margin was asked)
    tool_solved: bool = False  # whether ``robot`` is ``with_tool`` (position/axis targets)

    @property
    def rescore(self) -> bool:
        """Whether errors and success are re-scored at the tool (pose targets with a tool)."""
        return self.tool_robot is not None


def frame(
    limited: Robot,
    targets: np.ndarray | Tensor,
    base: np.ndarray | None = None,
    tool: np.ndarray | None = None,
    margins: bool = False,
) -> Framing:
    """The solve of checked ``targets`` (B, ...) given in the world for the tool.

    Args:
        limited: the robot, or its `margin_robot` (the limits to solve within).
        targets: (B, 3), (B, 4, 4) or (B, 6), as `ikml.inputs.prepare_targets` returns them.
        base: None, (4, 4) or (B, 4, 4): the base's pose in the world (`check_transform`).
        tool: None or (4, 4): the tool frame in the flange frame (`check_transform`).
        margins: report `limit_margins` (to the robot's own limits).
    """
    pose = targets.ndim == 3
    solve_robot, tool_robot, tool_targets = limited, None, None
    if tool is not None and pose:
        tool_robot = limited.with_tool(tool)
        tool_targets = express_targets(targets, base)
        flange = express_targets(tool_targets, None, tool)
    else:
        if tool is not None:
            solve_robot = limited.with_tool(tool)
        flange = express_targets(targets, base)
    return Framing(solve_robot, flange, tool_robot, tool_targets, margins,
                   tool is not None and not pose)  # fmt: skip


def tool_tolerances(tol_mm: float, rot_tol_deg: float, tool: np.ndarray) -> tuple[float, float]:
    """The flange's tolerances (tol_mm, rot_tol_deg) that put a tool (4, 4) within the caller's.

    The tool's position error is at most the flange's plus θ·|d| (θ the rotation error, d the
    tool's offset), and its rotation error the flange's. The refiners stop as soon as they meet
    their tolerances, so a flange solved to the caller's own would leave a 10 cm tool up to 2 mm
    off: the flange is held to θ < min(rot_tol, tol / (2 |d|)) and a position error below
    tol - |d| θ_max (at least tol / 2). The tolerances themselves where d = 0.
    """
    d_mm = float(np.linalg.norm(tool[:3, 3])) * 1000.0
    if d_mm == 0.0:
        return tol_mm, rot_tol_deg
    rot_rad = min(math.radians(rot_tol_deg), tol_mm / (2.0 * d_mm))
    return tol_mm - d_mm * rot_rad, math.degrees(rot_rad)


def tool_mismatch(exc: Exception, framing: Framing, method: str) -> ValueError:
    """The plain error of a learned predictor asked to solve position or axis targets of a tool:
    its checkpoint fits the bare flange (`ikml.models.base.RobotMismatchError` ``exc``, raised
    from this one: its advice to train for the tool's robot names no config that exists)."""
    return ValueError(
        f"tool_offset with position or axis targets solves on the arm whose flange is the tool "
        f"({framing.robot.name!r}), and {method} uses a learned predictor trained for the bare "
        "flange; use a method without a learned predictor (lm, nr, ...), or give the tool's "
        "full poses (B, 4, 4), which any method solves through the flange"
    )


# ---------------------------------------------------------------------------- targets that fit
_WARNED: set[str] = set()  # the robots (hashes) already warned about full poses


def check_pose_on_low_dof(mode: Any) -> str:
    """``pose_on_low_dof``: one of `POSE_ON_LOW_DOF`; ValueError naming it otherwise."""
    if mode not in POSE_ON_LOW_DOF:
        raise ValueError(f"pose_on_low_dof must be one of {list(POSE_ON_LOW_DOF)}, got {mode!r}")
    return mode


def pose_fit(robot: Robot, mode: str, stacklevel: int = 3) -> None:
    """Full-pose targets on ``robot``: an arm of fewer than 6 joints reaches only a
    lower-dimensional family of poses (its own FK's), so a pose from elsewhere fails.
    ``mode``: ``"warn"`` (a `LowDofPoseWarning`, once per robot hash), ``"error"``
    (ValueError) or ``"ignore"``."""
    if robot.dof >= 6 or mode == "ignore":
        return
    msg = (
        f"robot {robot.name!r} has {robot.dof} joints: a full pose (B, 4, 4) fixes 6 degrees of "
        f"freedom, and a {robot.dof}-DOF arm reaches only a {robot.dof}-dimensional family of "
        "poses, so a pose from elsewhere (a grasp planner, a camera) is in general out of "
        "reach. Give axis targets (B, 6), a position and the direction the tool axis points "
        "along (rotation about it free), or positions (B, 3); pose_on_low_dof='ignore' "
        "silences this, 'error' refuses"
    )
    if mode == "error":
        raise ValueError(msg)
    if robot.hash not in _WARNED:
        _WARNED.add(robot.hash)
        warnings.warn(msg, LowDofPoseWarning, stacklevel=stacklevel)

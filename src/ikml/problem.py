"""`IKProblem`: B IK queries against one robot, their tolerances, and the one ranking rule.

Units: metres and radians in every computation. This module is also the API's edge: the
tolerances a caller gives (`IKProblem.tol_mm`, ``rot_tol_deg``) and the errors a result reports
(`IKResult.err_mm`, ``history_mm``, ``rot_err_deg``) are millimetres and degrees, converted here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from ikml.inputs import prepare_targets, target_kind
from ikml.options import option_float
from ikml.result import IKResult
from ikml.robot import Robot

if TYPE_CHECKING:
    from ikml.collision.pack import Scene
from ikml.scoring import Z_AXIS, pose_errors

__all__ = ["DEFAULT_ROT_TOL_DEG", "DEFAULT_ROT_WEIGHT", "DEFAULT_TOL_MM", "IKProblem"]

Array = np.ndarray | Tensor  # the ranking rule takes either

#: the default success thresholds, one for every entry point (`ikml.solve`, `ikml.IK`,
#: `IKProblem`, `ikml.solve_path`, the viewer) and the stages' configs (``conf/batch.yaml``,
#: ``conf/view.yaml``, ``conf/eval/default.yaml``, held to these by the tests): 1 mm, the paper's,
#: and 0.01 rad of orientation (0.5729577951308232 deg)
DEFAULT_TOL_MM = 1.0
DEFAULT_ROT_TOL_DEG = math.degrees(0.01)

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
            (`ikml.inputs.nearest_rotations`). Positions within `MAX_ABS_POSITION_M` per axis.
        tol_mm: success threshold on position error [mm] (`DEFAULT_TOL_MM`: the paper's 1 mm).
        rot_tol_deg: success threshold on orientation error [deg] (poses: the geodesic angle;
            axis targets: the angle between the tool axis and its target direction); default
            `DEFAULT_ROT_TOL_DEG`, 0.01 rad.
        tool_axis: (3,) the flange-frame axis that axis targets direct, default z (0, 0, 1).
        history: ask iterative solvers to record ``IKResult.history_mm`` (off by default: it
            costs memory proportional to iterations x targets).
        scene: the collision scene (`ikml.collision.Scene`: the robot's spheres, its
            self-collision pairs, the world, the margin), or None. With one, success also
            needs every distance >= the margin; lm and nr keep to it while they iterate.
    """

    robot: Robot
    targets: Tensor
    tol_mm: float = DEFAULT_TOL_MM
    rot_tol_deg: float = DEFAULT_ROT_TOL_DEG
    tool_axis: tuple[float, float, float] = Z_AXIS
    history: bool = False
    scene: Scene | None = None

    def __post_init__(self) -> None:
        t = prepare_targets(self.targets)
        if t is not self.targets:
            object.__setattr__(self, "targets", t)
        for name in ("tol_mm", "rot_tol_deg"):
            value = getattr(self, name)
            if type(value) is not float or not 0.0 < value < math.inf:  # the usual case, fast
                object.__setattr__(self, name, option_float(name, value, 0.0, low_open=True))
        if self.tool_axis is not Z_AXIS:
            axis = tuple(float(v) for v in self.tool_axis)
            norm = math.sqrt(sum(v * v for v in axis)) if len(axis) == 3 else 0.0
            if not (norm > 0 and math.isfinite(norm)):
                raise ValueError(f"tool_axis must be a non-zero 3-vector, got {self.tool_axis}")
            object.__setattr__(self, "tool_axis", tuple(v / norm for v in axis))

    @property
    def batch_size(self) -> int:
        return self.targets.shape[0]

    @property
    def kind(self) -> str:
        """``"position"``, ``"pose"`` or ``"axis"`` (position + tool-axis direction)."""
        kind = self.__dict__.get("_kind")
        if kind is None:  # set once: the hot paths ask for it several times per solve
            kind = target_kind(self.targets)
            object.__setattr__(self, "_kind", kind)
        return kind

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
        return self.with_targets(self.targets[index])

    def with_targets(self, targets: Tensor, robot: Robot | None = None) -> IKProblem:
        """The same problem (tolerances, tool axis, history, scene) on other targets of its
        kind, and optionally another robot of the same chain (a margin's, a tool's)."""
        return IKProblem(robot or self.robot, targets, self.tol_mm, self.rot_tol_deg,
                         self.tool_axis, self.history, self.scene)  # fmt: skip

    # ------------------------------------------------------------------ collisions
    def distances(self, q: Array) -> Array | None:
        """(B,) the raw minimum distance [m] over the scene of q (B, n), in q's form (the
        compiled pass on host arrays, the torch twin on tensors), or None without a scene."""
        if self.scene is None:
            return None
        if isinstance(q, np.ndarray):
            return self.scene.host_distances(q)
        q64 = q.detach()
        if q64.device.type == "cpu":
            d = self.scene.host_distances(q64.to(torch.float64).numpy())
            return torch.from_numpy(d)
        return self.scene.min_distances(q64.to(torch.float64))

    def collision_penalty(self, q: Array, step_m: float) -> Array:
        """(...,) [m] added to the position errors of candidates q (..., n) that are not
        collision-free with the margin: ``step_m`` plus their depth, 0 for free ones, in q's
        form. A ranking on the penalised errors takes free candidates first (all of them
        first when ``step_m`` exceeds every pose score) and never counts a colliding one as
        converged."""
        shape = q.shape[:-1]
        d = self.distances(q.reshape(-1, q.shape[-1])).reshape(shape)
        gap = self.scene.margin_m - d
        if isinstance(gap, Tensor):
            gap = gap.to(q.device)
        return (gap > 0) * (step_m + gap)

    def collision_free(self, q: Array) -> Array | None:
        """(B,) bool: every distance of q (B, n) >= the scene's margin; None without a scene."""
        d = self.distances(q)
        return None if d is None else d >= self.scene.margin_m

    def axis_array(self) -> np.ndarray:
        """(3,) `tool_axis` as a float64 numpy array (the compiled kernels' argument), kept."""
        axis = self.__dict__.get("_axis_np")
        if axis is None:
            axis = np.asarray(self.tool_axis, dtype=np.float64)
            object.__setattr__(self, "_axis_np", axis)
        return axis

    def axis_tensor(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """(3,) `tool_axis` as a tensor on the targets' device."""
        return torch.tensor(self.tool_axis, dtype=dtype, device=self.targets.device)

    # ------------------------------------------------------------------ the ranking rule
    # One rule for every ranking and merge, on numpy arrays and tensors alike: converged first,
    # then the lower score. Each solver passes its own rot_weight.
    def converged(self, err_m: Array, rot_err_rad: Array | None) -> Array:
        """Whether errors (...,) meet the tolerances (limits not checked)."""
        ok = err_m < self.tol_m
        if rot_err_rad is not None:
            ok = ok & (rot_err_rad < self.rot_tol_rad)
        return ok

    def score(self, err_m: Array, rot_err_rad: Array | None, rot_weight: float) -> Array:
        """The one ranking score of candidates that meet the tolerances equally:
        ``err_m + rot_weight * rot_err_rad`` [m] (rot_weight in metres per radian)."""
        return err_m if rot_err_rad is None else err_m + rot_weight * rot_err_rad

    def better(
        self,
        err_new: Array,
        rot_new: Array | None,
        err_old: Array,
        rot_old: Array | None,
        rot_weight: float,
        ties: bool = False,
    ) -> Array:
        """Where the new candidate beats the old: converged first, then the lower `score`
        (``ties``: an equal score goes to the new one too)."""
        c_new, c_old = self.converged(err_new, rot_new), self.converged(err_old, rot_old)
        s_new = self.score(err_new, rot_new, rot_weight)
        s_old = self.score(err_old, rot_old, rot_weight)
        lower = (s_new <= s_old) if ties else (s_new < s_old)
        return (c_new & ~c_old) | ((c_new == c_old) & lower)

    def best_of(
        self, err_m: Array, rot_err_rad: Array | None, rot_weight: float = DEFAULT_ROT_WEIGHT
    ) -> Array:
        """(B,) index of each target's best of K candidates with errors (B, K): converged
        first, then the lower `score` (the same rule as `better`; ties to the first)."""
        conv = self.converged(err_m, rot_err_rad)
        score = self.score(err_m, rot_err_rad, rot_weight)
        passed = conv.any(1)[:, None] & ~conv  # unconverged where a converged one exists
        if isinstance(score, Tensor):
            return torch.where(passed, math.inf, score).argmin(dim=1)
        return np.where(passed, math.inf, score).argmin(axis=1)

    def order(
        self, err_m: Array, rot_err_rad: Array | None, rot_weight: float = DEFAULT_ROT_WEIGHT
    ) -> Array:
        """(B, K) each target's candidates sorted by the rule of `best_of` (stable: ties keep
        their order, so ``order[:, 0]`` is `best_of`)."""
        conv = self.converged(err_m, rot_err_rad)
        # an unconverged candidate's key lies past every converged one's: scores are below
        # 1e7 (positions are bounded by MAX_ABS_POSITION_M, angles by pi)
        key = self.score(err_m, rot_err_rad, rot_weight) + (~conv) * 1e12
        if isinstance(key, Tensor):
            return key.argsort(dim=1, stable=True)
        return np.argsort(key, axis=1, kind="stable")

    # ------------------------------------------------------------------ errors
    def errors(self, q: Tensor) -> tuple[Tensor, Tensor | None]:
        """err_m (B,), rot_err_rad (B,) or None of joint vectors q (B, n), in float64."""
        t = self.targets.detach()
        return self.errors_of(q, t if t.dtype == torch.float64 else t.to(torch.float64))

    def errors_of(self, q: Tensor, targets: Tensor) -> tuple[Tensor, Tensor | None]:
        """err_m (N,), rot_err_rad (N,) or None of q (N, n) against targets (N, ...) of this
        problem's kind (rows repeated per candidate), in float64."""
        q = q.detach()
        return pose_errors(
            self.robot,
            q if q.dtype == torch.float64 else q.to(torch.float64),
            targets if targets.dtype == torch.float64 else targets.to(torch.float64),
            self.tool_axis,
        )

    def result(self, q: Tensor, iterations: Tensor | int = 0, time_s: float = 0.0) -> IKResult:
        """q (B, n) [rad] scored into an `IKResult` (float64 errors; success = converged and
        within the limits, judged in float64): what a solver's answer is judged by."""
        q64 = q.detach()
        q64 = q64 if q64.dtype == torch.float64 else q64.to(torch.float64)
        err_m, rot = self.errors(q64)
        success = self.converged(err_m, rot) & self.robot.within_limits(q64)
        dist = self.distances(q64)
        if dist is not None:
            dist = dist.to(q.device)
            success = success & (dist >= self.scene.margin_m)
        if not isinstance(iterations, Tensor):
            iterations = torch.full((self.batch_size,), int(iterations), dtype=torch.long)
        dt = self.targets.dtype
        return IKResult(
            q=q,
            err_mm=(err_m * 1000.0).to(dt),
            success=success,
            iterations=iterations.to(device=q.device, dtype=torch.long),
            time_s=float(time_s),
            rot_err_deg=None if rot is None else torch.rad2deg(rot).to(dt),
            min_distance_m=dist,
            collision_free=None if dist is None else dist >= self.scene.margin_m,
        )

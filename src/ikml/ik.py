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

from ikml.cache import KeyedCache
from ikml.frames import (
    MarginMeter,
    check_pose_on_low_dof,
    check_transform,
    frame,
    margin_robot,
    pose_fit,
    tool_mismatch,
    tool_tolerances,
)
from ikml.inputs import (
    as_real_array,
    check_generator,
    check_q_current,
    check_seed,
    check_seeds,
    prepare_targets,
)
from ikml.models.base import RobotMismatchError
from ikml.problem import DEFAULT_ROT_TOL_DEG, DEFAULT_TOL_MM, IKProblem
from ikml.robot import Robot
from ikml.rows import pose_rows
from ikml.solvers.protocol import Call, Solver, as_method
from ikml.solvers.ranked import with_objective

__all__ = ["IK", "IKArrays"]


class IKArrays(NamedTuple):
    """The result of an `IK` call, numpy arrays over B targets."""

    q: np.ndarray  # (B, n) [rad] float64: the best joint vector per target
    success: np.ndarray  # (B,) bool: within tol_mm (and rot_tol_deg) and within the limits
    err_mm: np.ndarray  # (B,) position error of q [mm]
    rot_err_deg: np.ndarray | None  # (B,) orientation error [deg]; None for position targets
    iterations: np.ndarray  # (B,) int64 iterations spent
    solutions: np.ndarray | None = None  # (B, K, n) [rad] distinct solutions (n_solutions)
    # (B,) [rad] / [m] distance to the robot's own limits over its revolute / prismatic joints
    # (+inf without any), only where a limit margin was asked (`ikml.frames.limit_margins`)
    limit_margin_rad: np.ndarray | None = None
    limit_margin_m: np.ndarray | None = None
    # (B,) [m] the smallest signed distance to the world and between the arm's links, and
    # whether it keeps collision_margin_m, only with a world or self_collision
    min_distance_m: np.ndarray | None = None
    collision_free: np.ndarray | None = None


_CPU = torch.device("cpu")  # where IK's arrays live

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
        tol_mm: success threshold on position error [mm]; rot_tol_deg on orientation [deg]
            (defaults 1 mm and 0.01 rad: `ikml.problem.DEFAULT_TOL_MM`, ``DEFAULT_ROT_TOL_DEG``).
        tool_axis: (3,) the flange axis that axis targets direct (the tool's, with a tool).
        base_pose: (4, 4) or (B, 4, 4) [m] the base's pose in the world frame the targets are
            given in; every call's default (a call's own ``base_pose=`` replaces it).
        tool_offset: (4, 4) [m] a tool frame in the flange frame: the targets are the tool's;
            every call's default (a call's own ``tool_offset=`` replaces it). Poses solve
            through the flange (any method), positions and axis targets on
            ``robot.with_tool`` (methods without a learned predictor).
        limit_margin_rad, limit_margin_m: keep revolute joints this far [rad], prismatic ones
            this far [m] inside their limits, and report each solution's distance to the
            original ones (``out.limit_margin_rad``, ``out.limit_margin_m``); None: neither.
        pose_on_low_dof: full poses (B, 4, 4) on an arm of fewer than 6 joints: ``"warn"``
            (once per robot), ``"error"`` (ValueError) or ``"ignore"``.
        world, self_collision, collision_margin_m: the collision scene, as in `ikml.solve`
            (built once here); ``out.min_distance_m`` and ``out.collision_free`` report it.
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
        tol_mm: float = DEFAULT_TOL_MM,
        rot_tol_deg: float = DEFAULT_ROT_TOL_DEG,
        tool_axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
        objective: str | None = None,
        n_solutions: int | None = None,
        q_ref: Any = None,
        joint_weights: Any = None,
        n_hypotheses: int | None = None,
        min_distance_rad: float | None = None,
        base_pose: Any = None,
        tool_offset: Any = None,
        limit_margin_rad: float | None = None,
        limit_margin_m: float | None = None,
        pose_on_low_dof: str = "warn",
        world: Any = None,
        self_collision: bool = False,
        collision_margin_m: float = 0.0,
        **overrides: Any,
    ) -> None:
        from ikml.api import as_robot, resolve_method
        from ikml.collision.pack import collision_scene

        self.robot, name = as_robot(robot)
        self._pose_mode = check_pose_on_low_dof(pose_on_low_dof)
        self._low_dof = self.robot.dof < 6 and pose_on_low_dof != "ignore"
        # the limits solved within (the robot's, or shrunk by the margins): checked here
        self._limited = margin_robot(self.robot, limit_margin_rad, limit_margin_m)
        self._margins = limit_margin_rad is not None or limit_margin_m is not None
        self._meter = MarginMeter(self.robot) if self._margins else None
        # checked now, so a bad one fails at construction; a (B, 4, 4) one by row at the call
        self._base = None
        if base_pose is not None:
            self._base = check_transform(base_pose, "base_pose", any_rows=True)
        self._tool = None if tool_offset is None else check_transform(tool_offset, "tool_offset")
        # any of these takes every call through `_call_framed`; without them the one-target
        # path stays as it was (three tests more)
        self._framed = self._margins or self._base is not None or self._tool is not None
        self.solver = with_objective(
            resolve_method(method, name, **overrides), objective, n_solutions, q_ref=q_ref,
            joint_weights=joint_weights, n_hypotheses=n_hypotheses,
            min_distance_rad=min_distance_rad,
        )  # fmt: skip
        self._axis = tuple(float(a) for a in tool_axis)
        self._tols = (tol_mm, rot_tol_deg)
        # the scene of the robot solved on (its own, a margin's or a tool's copy), per robot
        self._scene = lambda solved: collision_scene(
            self.robot, solved, world, self_collision, collision_margin_m)  # fmt: skip
        self._collides = self._scene(self.robot) is not None
        self._method = as_method(self.solver)
        self._problems = self._stand_ins(self.robot)
        # (robot, tolerances) of framed calls (limits shrunk, a tool) -> their stand-ins
        self._framed_problems: KeyedCache[dict[str, IKProblem]] = KeyedCache(16)

    def _stand_ins(self, robot: Robot, tols: tuple[float, float] | None = None):
        """A stand-in problem per target kind on ``robot``: robot, kind, tolerances (the
        instance's, or ``tols`` (tol_mm, rot_tol_deg)), axis."""
        tol_mm, rot_tol_deg = self._tols if tols is None else tols
        scene = self._scene(robot) if self._collides else None
        return {
            kind: IKProblem(
                robot,
                torch.from_numpy(t),
                tol_mm=tol_mm,
                rot_tol_deg=rot_tol_deg,
                tool_axis=self._axis,
                scene=scene,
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
        *,
        base_pose: Any = None,
        tool_offset: Any = None,
    ) -> IKArrays:
        """Solve targets (B, ...) [m]; ``base_pose`` (4, 4) or (B, 4, 4) and ``tool_offset``
        (4, 4) replace the instance's for this call (see the class doc)."""
        if self._framed or base_pose is not None or tool_offset is not None:
            return self._call_framed(targets, seeds, seed, q_current, base_pose, tool_offset)
        arr = targets
        if type(arr) is not np.ndarray or arr.dtype != np.float64:
            arr = _float64(targets)
        arr = prepare_targets(arr)  # the checks and errors of IKProblem
        kind = "pose" if arr.ndim == 3 else "position" if arr.shape[1] == 3 else "axis"
        if kind == "pose" and self._low_dof:
            pose_fit(self.robot, self._pose_mode)
        spec = self._problems[kind]
        b = arr.shape[0]
        if seeds is not None:
            s = as_real_array(seeds, "seeds")
            seeds = check_seeds(self.robot, torch.as_tensor(s), b, _CPU)
        if type(seed) is not int and isinstance(seed, torch.Generator):  # (type() first: cheaper)
            check_generator(_CPU, seed)
            gen = seed
        else:
            seed, gen = check_seed(seed), None
        rows = pose_rows(arr) if kind == "pose" else np.ascontiguousarray(arr)
        call = Call(spec, True, b, rows, seeds, gen, None if gen else seed)
        if q_current is not None:
            q_now = as_real_array(q_current, "q_current")
            self._method.take_q_current(
                call, check_q_current(self.robot, torch.as_tensor(q_now), b, _CPU))  # fmt: skip
        out = self._method.run(call).host()
        rot = out.rot_rad
        res = IKArrays(
            out.q,
            out.success,
            out.err_m * 1000.0,
            None if rot is None else np.degrees(rot),
            out.iterations,
            out.solutions,
        )
        return res if spec.scene is None else self._with_distances(res, out, spec)

    @staticmethod
    def _with_distances(res: IKArrays, out, spec: IKProblem) -> IKArrays:
        """The result with its collision fields: the compiled loop's distances, or measured."""
        dist = out.min_distance_m
        if dist is None:
            dist = spec.distances(np.ascontiguousarray(out.q, dtype=np.float64))
        return res._replace(min_distance_m=dist, collision_free=dist >= spec.scene.margin_m)

    def _call_framed(self, targets, seeds, seed, q_current, base_pose, tool_offset) -> IKArrays:
        """`__call__` with a base pose, a tool or limit margins (`ikml.frames`): the same
        checks and run, on the framed targets and robot."""
        arr = prepare_targets(_float64(targets))
        kind = "pose" if arr.ndim == 3 else "position" if arr.shape[1] == 3 else "axis"
        if kind == "pose" and self._low_dof:
            pose_fit(self.robot, self._pose_mode, stacklevel=4)
        b = arr.shape[0]
        if base_pose is not None:
            base = check_transform(base_pose, "base_pose", b)
        else:
            base = self._base
            if base is not None and base.ndim == 3 and base.shape[0] != b:
                raise ValueError(
                    f"base_pose of this IK has {base.shape[0]} rows (B, 4, 4) but the call "
                    f"has {b} targets; give one per target, or a (4, 4) one"
                )
        tool = self._tool if tool_offset is None else check_transform(tool_offset, "tool_offset")
        framing = frame(self._limited, arr, base, tool, self._margins)
        own = self._problems[kind]  # seeds are checked against the limits the caller knows
        tols = self._tols
        if framing.rescore:  # the flange's, tighter: the tool within the caller's
            tols = tool_tolerances(own.tol_mm, own.rot_tol_deg, tool)
        spec = self._framed_problems.get(
            (framing.robot, tols), self._stand_ins, framing.robot, tols)[kind]  # fmt: skip
        if seeds is not None:
            s = check_seeds(own.robot, torch.as_tensor(as_real_array(seeds, "seeds")), b, _CPU)
            seeds = s if framing.robot is self.robot else framing.robot.clamp(s)
        if type(seed) is not int and isinstance(seed, torch.Generator):
            check_generator(_CPU, seed)
            gen = seed
        else:
            seed, gen = check_seed(seed), None
        t = framing.targets
        rows = pose_rows(t) if kind == "pose" else np.ascontiguousarray(t)
        call = Call(spec, True, b, rows, seeds, gen, None if gen else seed)
        if q_current is not None:
            q_now = as_real_array(q_current, "q_current")
            q_now = check_q_current(own.robot, torch.as_tensor(q_now), b, _CPU)
            if framing.robot is not self.robot:
                q_now = framing.robot.clamp(q_now)
            self._method.take_q_current(call, q_now)
        try:
            out = self._method.run(call).host()
        except RobotMismatchError as exc:
            if not framing.tool_solved:
                raise
            raise tool_mismatch(exc, framing, f"IK({self.solver.name!r})") from exc
        err, rot, success = out.err_m, out.rot_rad, out.success
        if framing.rescore:  # the solve met the flange's target; the caller asked the tool's
            key = (framing.tool_robot, self._tols)
            tool_spec = self._framed_problems.get(key, self._stand_ins, framing.tool_robot)[kind]
            tt = framing.tool_targets
            tool_rows = pose_rows(tt)
            err, rot, success = Call(tool_spec, True, b, tool_rows, None, None, 0).judge(out.q)
        m_rad = m_m = None
        if framing.margins:
            m_rad, m_m = self._meter(out.q)
        res = IKArrays(
            out.q,
            success,
            err * 1000.0,
            None if rot is None else np.degrees(rot),
            out.iterations,
            out.solutions,
            m_rad,
            m_m,
        )
        if spec.scene is None:
            return res
        res = self._with_distances(res, out, spec)
        return res._replace(success=res.success & res.collision_free)


def _float64(targets: Any) -> np.ndarray:
    """A caller's targets as a float64 numpy array (`ikml.inputs.as_real_array`)."""
    arr = as_real_array(targets, "targets")
    if isinstance(arr, torch.Tensor):
        return arr.detach().cpu().to(torch.float64).numpy()
    return arr if arr.dtype == np.float64 else arr.astype(np.float64)

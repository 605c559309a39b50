"""Checks of the targets a caller gives, before anything is solved: shapes, finite values,
positions in range, rigid poses. Errors are ValueErrors naming the first offending rows."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.kernels.codes import RIGID_TO_ROUNDING

if TYPE_CHECKING:
    from ikml.robot import Robot

__all__ = [
    "MAX_ABS_POSITION_M",
    "POSE_TOL",
    "as_real_array",
    "check_device",
    "check_generator",
    "check_kind",
    "check_q_current",
    "check_seed",
    "check_seeds",
    "check_targets",
    "nearest_rotations",
    "prepare_targets",
    "target_kind",
]


# a rigid pose: rotation block R with max |RᵀR - I| <= POSE_TOL and |det R - 1| <= POSE_TOL, bottom
# row within POSE_TOL of [0 0 0 1]. 1e-5 admits float32 poses (an FK chain in float32 drifts by
# ~1e-6) and changes no orientation error by more than ~6e-4 degrees.
POSE_TOL = 1e-5
# positions are refused beyond 1000 km: far past any arm's reach, and squared errors of
# anything below it stay finite even in float32 (whose squares overflow near 1.8e19)
MAX_ABS_POSITION_M = 1e6


def prepare_targets(t: Tensor | np.ndarray) -> Tensor | np.ndarray:
    """The one check of targets, shared by `ikml.problem.IKProblem` (tensors) and `ikml.IK`
    (float64 numpy arrays): shape, rows (`check_targets`), and axis directions brought to unit
    length. Returns the targets to solve, of the type given (the same object where nothing
    changed)."""
    host = isinstance(t, np.ndarray)
    if host and t.shape == (1, 3):  # one position, the latency-bound case: one check
        ((x, y, z),) = t.tolist()
        bound = MAX_ABS_POSITION_M
        if -bound <= x <= bound and -bound <= y <= bound and -bound <= z <= bound:
            return t
    if not host:
        if not isinstance(t, Tensor):
            raise TypeError(f"targets must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise ValueError(f"targets must be a float tensor, got dtype {t.dtype}")
        if t.device.type == "meta":
            raise ValueError("targets is on the meta device, which holds no values")
    if not (t.ndim == 2 and t.shape[1] in (3, 6)) and not (t.ndim == 3 and t.shape[1:] == (4, 4)):
        raise ValueError(
            "targets must be (B, 3) positions [m], (B, 4, 4) poses or (B, 6) positions + "
            f"tool-axis directions, got {tuple(t.shape)}"
        )
    if t.shape[0] == 0:
        raise ValueError("targets is empty (B = 0)")
    ortho = check_targets(t)
    if t.ndim == 2 and t.shape[1] == 6:
        d = t[:, 3:]
        length = (d * d).sum(1) ** 0.5
        if not bool((abs(length - 1.0) < 1e-12).all()):
            # scale by the largest component first: the norm of (1e200, 0, 0) overflows to inf
            # and of (1e-200, 0, 0) underflows to 0, and either made the direction 0, which
            # every orientation then met
            scale = abs(d).max(1)
            scale = scale.values if not host else scale
            if not bool((scale > 0).all()):
                bad = np.flatnonzero(np.asarray(scale <= 0)).tolist()
                raise ValueError(f"targets rows {bad[:10]} have a zero tool-axis direction")
            d = d / scale[:, None]
            unit = d / ((d * d).sum(1) ** 0.5)[:, None]
            t = np.concatenate([t[:, :3], unit], 1) if host else torch.cat([t[:, :3], unit], 1)
    elif t.ndim == 3 and t.dtype in (np.float64, torch.float64) and ortho > RIGID_TO_ROUNDING:
        # a pose rigid only to float32 precision (RᵀR - I ~ 1e-7, as another library's FK gives
        # it) is asked for as its nearest rotation: the solvers converge to that one, and the
        # errors are measured against it. A float32 tensor cannot hold a rotation better than
        # its rounding, so only float64 targets are projected.
        pose = nearest_rotations(torch.from_numpy(t) if host else t)
        if pose is not None:
            t = pose.numpy() if host else pose
    return t




_POSE_CHECK: list = []


def _pose_rows_check():
    """`ikml.kernels.chain.pose_rows_check`, imported on first use (numba loads then); an
    import statement per call costs a good share of a one-pose solve."""
    if not _POSE_CHECK:
        from ikml.kernels.chain import pose_rows_check

        _POSE_CHECK.append(pose_rows_check)
    return _POSE_CHECK[0]


def check_targets(t: Tensor | np.ndarray) -> float:
    """ValueError naming the first offending rows of (B, 3), (B, 6) or (B, 4, 4) targets.
    Returns the worst |RᵀR - I| of poses (0.0 for the other kinds)."""
    b = t.shape[0]
    if isinstance(t, np.ndarray):
        host, arr = True, t
    else:
        host = t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)
        arr = t.detach().numpy() if host else None
    if host and arr.ndim == 3 and kernels.available():
        # one compiled pass: a one-pose solve spent a third of its time here in Python
        ok, *devs = _pose_rows_check()(arr, MAX_ABS_POSITION_M)
        if ok and max(devs) <= POSE_TOL:
            return float(devs[1])
        # else the checks below name what is wrong
    # a one-target solve costs microseconds: plain floats for a few rows of positions
    few = host and b <= 8 and t.ndim == 2
    rows = arr.tolist() if few else None
    if few and b == 1 and t.shape[1] == 3:  # one position: the latency-bound case
        ((x, y, z),) = rows
        ok = (-MAX_ABS_POSITION_M <= x <= MAX_ABS_POSITION_M
              and -MAX_ABS_POSITION_M <= y <= MAX_ABS_POSITION_M
              and -MAX_ABS_POSITION_M <= z <= MAX_ABS_POSITION_M)  # fmt: skip
    elif few:
        # NaN fails both comparisons, and infinities the bound
        ok = all(-MAX_ABS_POSITION_M <= v <= MAX_ABS_POSITION_M for r in rows for v in r[:3])
        ok = ok and all(math.isfinite(v) for r in rows for v in r[3:])
    else:
        # one numpy pass on the CPU: NaN fails the bound too
        ok = (
            host
            and bool((np.abs(_positions(arr)) <= MAX_ABS_POSITION_M).all())
            and bool(np.isfinite(arr).all())
        )
    if not ok and isinstance(t, np.ndarray):
        t = torch.from_numpy(t)
    if not ok:
        finite = torch.isfinite(t).reshape(b, -1).all(dim=1)
        if not bool(finite.all()):
            bad = (~finite).nonzero()[:, 0].tolist()
            raise ValueError(f"targets has non-finite values in rows {bad[:10]}")
        huge = _positions(t).abs().amax(dim=1) > MAX_ABS_POSITION_M
        if bool(huge.any()):
            bad = huge.nonzero()[:, 0].tolist()
            raise ValueError(
                f"targets has positions beyond {MAX_ABS_POSITION_M:g} m in rows {bad[:10]} "
                "(positions are in metres)"
            )
    if t.ndim == 2:
        return 0.0
    if host:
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
    return float(devs[1].max())


def _positions(x):
    """(B, 3) the position columns of targets of any kind (numpy or torch)."""
    return x[:, :3, 3] if x.ndim == 3 else x[:, :3]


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


def target_kind(targets: Tensor) -> str:
    """``"position"`` (B, 3), ``"pose"`` (B, 4, 4) or ``"axis"`` (B, 6), by shape."""
    if targets.ndim == 3:
        return "pose"
    return "axis" if targets.shape[-1] == 6 else "position"


_SHAPES = {"position": "(B, 3)", "pose": "(B, 4, 4)", "axis": "(B, 6)"}


def check_kind(kind: str, kinds: Sequence[str], who: str) -> None:
    """ValueError unless the target kind (`IKProblem.kind`) is one of ``kinds``."""
    if kind not in kinds:
        allowed = " or ".join(f"{k} targets {_SHAPES[k]}" for k in kinds)
        raise ValueError(f"{who} solves {allowed} only, got {kind} targets")


def check_generator(device: torch.device, generator: torch.Generator | None) -> None:
    """Refuse anything but a ``torch.Generator`` (or None) on the targets' ``device`` (torch
    would fail deep inside)."""
    if generator is None:
        return
    if not isinstance(generator, torch.Generator):
        raise TypeError(
            f"generator must be a torch.Generator or None, got {type(generator).__name__}; "
            "e.g. torch.Generator().manual_seed(0)"
        )
    if generator.device != device:
        raise ValueError(f"generator is on {generator.device}, targets on {device}")


def check_seeds(
    robot: Robot,
    seeds: Tensor | None,
    batch_size: int,
    device: torch.device,
    dtype: torch.dtype = torch.float64,
    name: str = "seeds",
) -> Tensor | None:
    """Validate seeds and bring them to (B, S, n) in ``dtype`` on ``device`` (the targets'),
    clamped into the limits (seeds within 1e-6 rad outside them pass).

    Raises ValueError naming ``name``: wrong shape, non-finite values, outside the limits.
    """
    if seeds is None:
        return None
    b = batch_size
    if not isinstance(seeds, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(seeds).__name__}")
    if seeds.ndim == 2:
        seeds = seeds[:, None, :]
    if seeds.ndim != 3 or seeds.shape[0] != b or seeds.shape[2] != robot.dof or seeds.shape[1] < 1:
        raise ValueError(
            f"{name} must be (B, {robot.dof}) or (B, S, {robot.dof}) with B = {b}, "
            f"got {tuple(seeds.shape)}"
        )
    if not seeds.is_floating_point():
        raise ValueError(f"{name} must be a float tensor, got dtype {seeds.dtype}")
    if seeds.device.type == "meta":
        raise ValueError(f"{name} is on the meta device (no values); give real numbers")
    dev = device
    if (
        seeds.device.type == "cpu" == dev.type
        and seeds.dtype in (torch.float32, torch.float64)
        and not seeds.requires_grad
        and kernels.available()
    ):
        # one compiled pass: a one-target solve costs microseconds, a numpy or torch op one
        from ikml.kernels.chain import clamp_checked  # numba loads on first use

        arr = np.ascontiguousarray(seeds.numpy().reshape(-1, robot.dof))
        clamped, bad = clamp_checked(arr, *robot.limit_bounds(arr.dtype, 1e-6),
                                     *robot.limit_bounds(arr.dtype))  # fmt: skip
        if bad >= 0:
            if not np.isfinite(arr).all():
                raise ValueError(f"{name} has non-finite values")
            _outside(robot, seeds, robot.within_limits(seeds, tol_rad=1e-6), name)
        out = torch.from_numpy(clamped.reshape(seeds.shape))
        return out if out.dtype == dtype else out.to(dtype)
    if not bool(torch.isfinite(seeds).all()):
        raise ValueError(f"{name} has non-finite values")
    inside = robot.within_limits(seeds, tol_rad=1e-6)
    if not bool(inside.all()):
        _outside(robot, seeds, inside, name)
    return robot.clamp(seeds.to(device=dev, dtype=dtype))


def check_q_current(robot: Robot, q: Tensor, batch_size: int, device: torch.device) -> Tensor:
    """q_current (B, n) [rad], the arm's current joints, validated like seeds (finite, within
    1e-6 rad of the limits, then clamped), float64 on ``device``."""
    if isinstance(q, Tensor) and q.ndim != 2:
        raise ValueError(f"q_current must be (B, {robot.dof}), got {tuple(q.shape)}")
    return check_seeds(robot, q, batch_size, device, name="q_current")[:, 0]


def _outside(robot, seeds: Tensor, inside: Tensor, name: str) -> None:
    bt, st = (~inside).nonzero()[0].tolist()
    raise ValueError(
        f"{name}[{bt}, {st}] = {seeds[bt, st].tolist()} is outside the joint limits "
        f"{robot.limits.tolist()}"
    )


_REAL = (np.float16, np.float32, np.float64)


def as_real_array(x: Any, name: str) -> np.ndarray | Tensor:
    """A caller's array as real numbers: a tensor stays a tensor; numpy arrays (matrices and
    non-native byte orders included), lists and tuples become a native numpy array. Integers
    become float64; bools, complex numbers, strings, objects and floats wider than float64 are
    refused by a ValueError naming ``name`` (the one coercion of `ikml.solve` and `ikml.IK`)."""
    if isinstance(x, Tensor):
        if x.is_complex() or x.dtype == torch.bool or not (
            x.is_floating_point() or x.dtype in _TORCH_INTS
        ):
            raise ValueError(f"{name} must be real numbers, got dtype {x.dtype}")
        if x.device.type == "meta":
            raise ValueError(f"{name} is on the meta device, which holds no values")
        return x
    if not isinstance(x, np.ndarray | list | tuple):
        raise TypeError(
            f"{name} must be a numpy array, list or torch.Tensor, got {type(x).__name__}"
        )
    try:
        arr = np.asarray(x)  # a plain ndarray: np.matrix and other subclasses drop their class
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise ValueError(f"{name} must be a numeric array: {exc}") from exc
    kind = arr.dtype.kind
    if kind in "iu":
        return arr.astype(np.float64)
    if kind != "f" or arr.dtype.type not in _REAL:
        raise ValueError(
            f"{name} must be real numbers (float16/32/64 or integers), got dtype {arr.dtype}"
        )
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return arr


_TORCH_INTS = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)


def check_seed(seed: Any) -> int:
    """A random seed: an integer in [0, 2**63); ValueError naming it (bools, floats with a
    fraction, strings and larger integers are refused)."""
    if type(seed) is int and 0 <= seed < 2**63:  # the usual case, fast
        return seed
    ok = isinstance(seed, int | np.integer) and not isinstance(seed, bool | np.bool_)
    if not ok or not 0 <= int(seed) < 2**63:
        raise ValueError(
            f"seed must be an integer in [0, 2**63) or a torch.Generator, got {seed!r}"
        )
    return int(seed)


def check_device(device: Any, what: str = "device") -> torch.device:
    """``"auto"`` (CUDA when present, else the CPU), ``"cpu"``, ``"cuda"``, ``"cuda:<i>"`` or a
    ``torch.device``, as a device torch can use here; ValueError naming ``what`` otherwise."""
    if isinstance(device, str) and device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = device if isinstance(device, torch.device) else torch.device(str(device))
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be auto, cpu or cuda[:i], got {device!r}") from exc
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"{what} must be auto, cpu or cuda[:i], got {device!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"{what}={device} but torch sees no CUDA device here; use auto or cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"{what}={device} but there are {torch.cuda.device_count()} CUDA devices"
            )
    return dev


def nearest_rotations(poses: Tensor) -> Tensor | None:
    """Poses (B, 4, 4) float64 with each rotation block replaced by the nearest rotation (its
    polar factor), or None where every block is a rotation to rounding already.

    Compiled on the CPU (`ikml.kernels.chain.nearest_rotations`, the same steps); elsewhere
    Newton-Schulz steps ``R <- R (I - ½ (RᵀR - I))`` in torch, quadratic from the
    `ikml.inputs.POSE_TOL` deviations the input check lets through (1e-5 -> 1e-10 -> 1e-20).
    """
    if poses.device.type == "cpu" and not poses.requires_grad and kernels.available():
        from ikml.kernels.chain import nearest_rotations as compiled

        out = compiled(poses.detach().numpy())
        return None if out is None else torch.from_numpy(out)
    r = poses[:, :3, :3]
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    moved = False
    for _ in range(6):
        gram = r.transpose(1, 2) @ r - eye
        if float(gram.detach().abs().max()) <= 1e-13:
            break
        r = r - 0.5 * (r @ gram)
        moved = True
    if not moved:
        return None
    out = poses.clone()
    out[:, :3, :3] = r
    return out

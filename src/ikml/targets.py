"""IK target samplers: points in the arm's workspace (paper eq. 3-5, Figures 2-3).

The paper bounds the workspace by the sphere centred at the shoulder (0, 0, d1) with radius
R = d3 + d5 + d7 (eq. 4), and draws targets in it with eq. 5, which takes the radius as
``sqrt(random)`` with ``random`` uniform in (0, R^2), i.e. r = R·U^(1/2). That is uniform in a
*disc* (2-D); in the 3-D ball it gives the radial density 2r/R^2 instead of 3r^2/R^3, so points
crowd towards the centre (volume density ∝ 1/r). `sample_sphere` does what the paper intends —
a uniform direction and r = R·U^(1/3), uniform in volume — and `sample_paper_eq5` keeps the
paper's literal law for the comparison of Figure 3.

Both sphere samplers can return unreachable targets (the sphere is an upper bound on the reach;
the joint limits cut holes in it). `sample_reachable` returns FK of joint vectors uniform within
the limits, so every target has a solution; `sample_reachable_kind` gives those as full poses
(B, 4, 4) or partial poses (B, 6: position + the direction of the flange's tool axis), the
targets of full- and partial-pose IK (`ikml.problem.IKProblem`).

The ``*Sampler`` classes wrap these functions behind one ``sample(robot, n, generator)`` method
so configs can pick a target distribution by ``_target_``; each has a ``kind`` (`TARGET_KINDS`):
the sphere samplers draw positions only, `ReachableSampler` any kind.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from ikml.robot import Robot

__all__ = [
    "TARGET_KINDS",
    "PaperEq5Sampler",
    "ReachableSampler",
    "Sampler",
    "SphereSampler",
    "sample_ball",
    "sample_paper_eq5",
    "sample_reachable",
    "sample_reachable_kind",
    "sample_sphere",
]

_F64 = torch.float64
#: the target kinds of `ikml.problem.IKProblem`: positions (B, 3), poses (B, 4, 4), position + tool
#: axis direction (B, 6)
TARGET_KINDS = ("position", "pose", "axis")


def _check_kind(kind: str, allowed: tuple[str, ...], who: str) -> str:
    if kind not in allowed:
        hint = (
            "; pose and axis targets come from ikml.targets.ReachableSampler (reachable poses)"
            if kind in TARGET_KINDS
            else ""
        )
        raise ValueError(f"{who} draws {' or '.join(allowed)} targets, not {kind!r}{hint}")
    return kind


def _device(generator: torch.Generator | None, device: torch.device | str | None) -> torch.device:
    if device is not None:
        return torch.device(device)
    return generator.device if generator is not None else torch.device("cpu")


def _check_n(n: int) -> int:
    if isinstance(n, bool) or int(n) != n or int(n) < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    return int(n)


def sample_ball(
    robot: Robot,
    n: int,
    radius_exponent: float,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = _F64,
    device: torch.device | str | None = None,
) -> Tensor:
    """Points in the workspace sphere with a uniform direction and radius r = R·U^exponent.

    ``radius_exponent`` 1/3 is uniform in volume, 1/2 is the paper's eq. 5, 1 is the naive
    "uniform radius" (volume density ∝ 1/r^2).

    Args:
        robot: the arm; the sphere is centred at ``robot.shoulder_m`` with radius ``robot.reach_m``.
        n: number of points.
        radius_exponent: the exponent of U in the radius law, > 0.
        generator: source of randomness (its device is the default device).
        dtype, device: of the result.

    Returns:
        (n, 3) [m] positions in the robot's base frame.
    """
    n = _check_n(n)
    if not radius_exponent > 0:
        raise ValueError(f"radius_exponent must be > 0, got {radius_exponent!r}")
    device = _device(generator, device)
    # a Gaussian vector has a uniform direction; drawn in float64 so the norm never underflows
    g = torch.randn(n, 3, generator=generator, dtype=_F64, device=device)
    direction = g / torch.linalg.norm(g, dim=-1, keepdim=True).clamp_min(1e-300)
    u = torch.rand(n, 1, generator=generator, dtype=_F64, device=device)
    r_m = robot.reach_m * u.pow(radius_exponent)
    centre = robot.shoulder_m.to(device=device, dtype=_F64)
    return (centre + r_m * direction).to(dtype)


def sample_sphere(
    robot: Robot,
    n: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = _F64,
    device: torch.device | str | None = None,
) -> Tensor:
    """n targets uniform in the volume of the workspace sphere: (n, 3) [m].

    Centre ``robot.shoulder_m`` (0, 0, d1 for the iiwa), radius ``robot.reach_m`` (d3 + d5 + d7);
    uniform direction and r = R·U^(1/3). This is what the paper's eq. 5 means to do; eq. 5
    itself (r = R·U^(1/2)) is not uniform, see `sample_paper_eq5`.
    """
    return sample_ball(robot, n, 1.0 / 3.0, generator, dtype, device)


def sample_paper_eq5(
    robot: Robot,
    n: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = _F64,
    device: torch.device | str | None = None,
) -> Tensor:
    """n targets by the paper's eq. 5 taken literally: r = sqrt(U·R^2), uniform direction.

    (n, 3) [m]. Radial density 2r/R^2: over-dense near the shoulder compared with the uniform
    3r^2/R^3. Kept for Figure 3, not for benchmarks.
    """
    return sample_ball(robot, n, 0.5, generator, dtype, device)


def sample_reachable(
    robot: Robot,
    n: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = _F64,
    device: torch.device | str | None = None,
) -> tuple[Tensor, Tensor]:
    """n reachable targets: FK of joint vectors uniform within the limits.

    FK runs in float64 whatever ``dtype`` is, so a float32 target is the rounding of an exact one.

    Returns:
        targets (n, 3) [m] and the joint vectors q (n, dof) [rad] that reach them.
    """
    n = _check_n(n)
    device = _device(generator, device)
    q = robot.sample_q(n, generator=generator, dtype=_F64, device=device)
    targets = robot.fk_unchecked(q) if n else q.new_zeros(0, 3)
    return targets.to(dtype), q.to(dtype)


def sample_reachable_kind(
    robot: Robot,
    n: int,
    kind: str,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = _F64,
    device: torch.device | str | None = None,
    tool_axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> tuple[Tensor, Tensor]:
    """n reachable targets of a kind (`TARGET_KINDS`): FK of joint vectors uniform within the
    limits (float64), as positions (n, 3) [m], flange poses (n, 4, 4), or positions + the unit
    direction of the flange axis ``tool_axis`` (n, 6). The same generator state gives the same
    joint vectors for every kind.

    Returns:
        targets, and the joint vectors q (n, dof) [rad] that reach them.
    """
    _check_kind(kind, TARGET_KINDS, "sample_reachable_kind")
    if kind == "position":
        return sample_reachable(robot, n, generator, dtype, device)
    n = _check_n(n)
    device = _device(generator, device)
    q = robot.sample_q(n, generator=generator, dtype=_F64, device=device)
    pose = robot.fk_pose_unchecked(q) if n else q.new_zeros(0, 4, 4)
    if kind == "pose":
        return pose.to(dtype), q.to(dtype)
    axis = torch.as_tensor(tool_axis, dtype=_F64, device=device)
    direction = pose[:, :3, :3] @ (axis / torch.linalg.norm(axis))
    return torch.cat([pose[:, :3, 3], direction], dim=1).to(dtype), q.to(dtype)


@runtime_checkable
class Sampler(Protocol):
    """A distribution of IK targets: ``sample(robot, n, generator)`` -> (n, 3) [m] positions,
    or the sampler's other ``kind`` of targets (`TARGET_KINDS`)."""

    name: str

    def sample(
        self,
        robot: Robot,
        n: int,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = _F64,
        device: torch.device | str | None = None,
    ) -> Tensor: ...


@dataclass(frozen=True)
class SphereSampler:
    """Targets uniform in the volume of the workspace sphere (`sample_sphere`); positions only
    (``kind`` other than ``"position"`` is a ValueError naming the sampler that has it)."""

    name: str = "sphere"
    kind: str = "position"
    _law = staticmethod(sample_sphere)  # (robot, n, generator, dtype, device) -> (n, 3) [m]

    def __post_init__(self) -> None:
        _check_kind(self.kind, ("position",), f"the {self.name} sampler")

    def sample(self, robot, n, generator=None, dtype=_F64, device=None) -> Tensor:
        """(n, 3) [m]."""
        return self._law(robot, n, generator, dtype, device)


@dataclass(frozen=True)
class PaperEq5Sampler(SphereSampler):
    """Targets by the paper's literal eq. 5 (`sample_paper_eq5`), for comparison only;
    positions only."""

    name: str = "paper_eq5"
    _law = staticmethod(sample_paper_eq5)


@dataclass(frozen=True)
class ReachableSampler:
    """Reachable targets: FK of joint vectors uniform within the limits
    (`sample_reachable_kind`), as positions (n, 3) [m], poses (n, 4, 4) or positions + the
    direction of the flange axis ``tool_axis`` (n, 6), by ``kind``."""

    name: str = "reachable"
    kind: str = "position"
    tool_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        _check_kind(self.kind, TARGET_KINDS, f"the {self.name} sampler")
        object.__setattr__(self, "tool_axis", tuple(float(v) for v in self.tool_axis))

    def sample(self, robot, n, generator=None, dtype=_F64, device=None) -> Tensor:
        """(n, 3), (n, 4, 4) or (n, 6) by ``kind``; use `sample_reachable_kind` to get the
        joint vectors too."""
        return sample_reachable_kind(robot, n, self.kind, generator, dtype, device,
                                     self.tool_axis)[0]  # fmt: skip

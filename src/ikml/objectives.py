"""What a solution is judged by beyond reaching its target: the objectives of TRAC-IK's solve
types, as objects (`Objective`: its reference, its start points, its value) registered by name.

- ``speed``: the first solution found (no ranking).
- ``closest``: the weighted squared joint distance to the current configuration ``q_current``
  (TRAC-IK's Distance), which stays on the current branch.
- ``posture``: the weighted squared joint distance to a reference posture ``q_ref``.
- ``manipulability``: minus Yoshikawa's measure √det(J Jᵀ) of the full 6 x n Jacobian (TRAC-IK's
  Manip1): away from singularities.

Under every objective the call's ``q_current`` is the first start point (a warm start); only
``closest`` also measures against it. `register_objective` adds one (mink's tasks and PyRoki's
cost factories are the same shape): `ikml.solvers.ranked.ObjectiveSolver` ranks by any of them.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.robot import Robot

__all__ = [
    "OBJECTIVES",
    "Closest",
    "Manipulability",
    "Objective",
    "Posture",
    "Speed",
    "get_objective",
    "manipulability",
    "objective_names",
    "objective_values",
    "register_objective",
]

Array = Tensor | np.ndarray


def manipulability(robot: Robot, q: Array) -> Array:
    """Yoshikawa's manipulability √det(J Jᵀ) of joint vectors q (B, n) [rad] -> (B,), in q's form
    (numpy or torch), from the full 6 x n geometric Jacobian in float64."""
    host = isinstance(q, np.ndarray)
    qt = torch.from_numpy(q) if host else q.detach()
    if host:
        # small host batches: torch's intra-op threads on tiny ops stall on a busy core
        with kernels.torch_threads(kernels.threads_for(qt.shape[0])):
            jac = robot.jacobian(qt.to(torch.float64)).numpy()  # (B, 6, n)
        gram = jac @ jac.transpose(0, 2, 1)
        # clamp: a singular configuration's determinant rounds to a tiny negative number
        return np.sqrt(np.maximum(np.linalg.det(gram), 0.0))
    jac = robot.jacobian(qt.to(torch.float64))
    gram = jac @ jac.transpose(1, 2)
    return torch.linalg.det(gram).clamp_min(0.0).sqrt().to(q.device)


class Objective:
    """One objective: what its solutions are measured against, where fresh start points are
    drawn, and the value each solution is ranked by (lower is better).

    A subclass sets ``name`` and overrides `value`; one with a reference configuration sets
    ``reference_name`` and overrides `reference`.
    """

    name: ClassVar[str] = "objective"
    #: the call input the value measures against ("q_current", "q_ref"), or None
    reference_name: ClassVar[str | None] = None

    def reference(
        self, q_current: Tensor | None, q_ref: np.ndarray | None, batch_size: int, dof: int
    ) -> Tensor | None:
        """(B, n) [rad] float64 what the value measures against, or None (the default)."""
        return None

    def starts(
        self,
        robot: Robot,
        reference: Tensor | None,
        batch_size: int,
        k: int,
        spread_rad: float,
        generator: torch.Generator | None,
    ) -> Tensor | None:
        """(B, k, n) [rad] fresh start points: Gaussian ``spread_rad`` around the reference
        (the branch the answer should be on), clamped into the limits; None without a
        reference (the solver then draws them uniformly within the limits)."""
        if reference is None:
            return None
        noise = torch.randn(batch_size, k, robot.dof, generator=generator, dtype=torch.float64)
        return robot.clamp(reference.cpu()[:, None] + spread_rad * noise)

    def value(
        self, robot: Robot, q: Array, reference: Array | None, weights: Array | None
    ) -> Array:
        """The value to minimise of solutions q (B, S, n) [rad] -> (B, S), in q's form;
        ``weights`` (n,) weigh the joints of a distance (None: all 1)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Speed(Objective):
    """The first solution found: every solution values 0 (TRAC-IK's Speed)."""

    name = "speed"

    def value(self, robot, q, reference, weights):
        return q[..., 0] * 0.0


class _Distance(Objective):
    """The weighted squared joint distance to the reference (continuous joints the short way)."""

    def value(self, robot, q, reference, weights):
        diff = robot.joint_delta(q, reference[:, None, :])
        sq = diff * diff
        return (sq if weights is None else sq * weights).sum(-1)


class Closest(_Distance):
    """Nearest the arm's current joints ``q_current`` (TRAC-IK's Distance)."""

    name = "closest"
    reference_name = "q_current"

    def reference(self, q_current, q_ref, batch_size, dof):
        if q_current is None:
            raise ValueError(
                "objective='closest' needs q_current, the arm's current joints (B, n) [rad]"
            )
        return q_current


class Posture(_Distance):
    """Nearest a reference posture ``q_ref`` (n,) or (B, n) [rad]."""

    name = "posture"
    reference_name = "q_ref"

    def reference(self, q_current, q_ref, batch_size, dof):
        if q_ref is None:
            raise ValueError("objective='posture' needs q_ref, the reference joints (n,) [rad]")
        ref = torch.as_tensor(q_ref, dtype=torch.float64)
        if ref.shape[-1] != dof or (ref.ndim == 2 and ref.shape[0] != batch_size):
            raise ValueError(
                f"q_ref must be ({dof},) or ({batch_size}, {dof}), got {tuple(ref.shape)}"
            )
        return ref.expand(batch_size, dof)


class Manipulability(Objective):
    """Farthest from singularities: minus Yoshikawa's measure (`manipulability`)."""

    name = "manipulability"

    def value(self, robot, q, reference, weights):
        b, s, n = q.shape
        return -manipulability(robot, q.reshape(b * s, n)).reshape(b, s)


_REGISTRY: dict[str, Objective] = {}


def register_objective(objective: Objective) -> Objective:
    """Make ``objective`` available by its name (`get_objective`, every ``objective=``)."""
    if not isinstance(objective, Objective):
        raise TypeError(f"an objective must be an Objective, got {type(objective).__name__}")
    _REGISTRY[objective.name] = objective
    return objective


for _builtin in (Speed(), Closest(), Posture(), Manipulability()):
    register_objective(_builtin)

#: the built-in objectives' names
OBJECTIVES = ("speed", "closest", "posture", "manipulability")


def objective_names() -> list[str]:
    """Every registered objective's name."""
    return list(_REGISTRY)


def get_objective(objective: str | Objective, option: str = "objective") -> Objective:
    """The objective of a name (or an `Objective` as it is); ValueError naming ``option`` and
    the registered names otherwise (an empty name too: it does not mean ``speed``)."""
    if isinstance(objective, Objective):
        return objective
    if isinstance(objective, str) and objective in _REGISTRY:
        return _REGISTRY[objective]
    raise ValueError(f"{option} must be one of {objective_names()}, got {objective!r}")


def objective_values(
    objective: str | Objective,
    robot: Robot,
    q: Array,
    reference: Array | None,
    weights: Array | None,
) -> Array:
    """The value to minimise of candidates q (B, S, n) [rad] -> (B, S), in q's form
    (`Objective.value` of the named objective)."""
    return get_objective(objective).value(robot, q, reference, weights)

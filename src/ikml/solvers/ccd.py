"""Cyclic coordinate descent (the paper's Fig. 5), batched over targets and starts.

For joint i with axis z_i through p_i, flange e and target t, rotating about z_i moves e on a
circle; the angle that brings e closest to t is the angle between the projections of e - p_i
and t - p_i on the plane normal to z_i:

    u = P(e - p_i),  v = P(t - p_i),  P = I - z zᵀ,  θ = atan2(z · (u × v), u · v).

The error as a function of the joint angle is ``const - 2|u||v| cos(q - q*)``, unimodal on the
circle, so inside the joint limits the best angle is q* (or its 2π twin) when allowed, else the
nearer limit. Every joint step therefore never increases the error. The projections come from
the geometric Jacobian alone: its column i is ``[z_i × (e - p_i); z_i]``, so
``u = (z_i × (e - p_i)) × z_i``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from ikml.options import option_int
from ikml.problem import IKProblem
from ikml.solvers.search import IterativeSolver

__all__ = ["CCD", "ccd_joint_angle"]


def ccd_joint_angle(
    jac_col: Tensor, pos: Tensor, targets: Tensor, q_i: Tensor, lo: float, hi: float
) -> Tensor:
    """The best angle of one joint for the position objective, within its limits.

    Args:
        jac_col: (N, 6) that joint's geometric-Jacobian column [z × (e - p); z].
        pos: (N, 3) flange positions e [m].
        targets: (N, 3) target positions t [m].
        q_i: (N,) the joint's current angle [rad].
        lo, hi: the joint's limits [rad] (hi - lo < 2π).

    Returns:
        (N,) the new angle [rad].
    """
    z = jac_col[:, 3:]
    u = torch.linalg.cross(jac_col[:, :3], z, dim=-1)
    d = targets - pos
    v = u + d - z * (z * d).sum(dim=-1, keepdim=True)
    theta = torch.atan2((z * torch.linalg.cross(u, v, dim=-1)).sum(dim=-1), (u * v).sum(dim=-1))
    want = q_i + theta
    twin = lo + torch.remainder(want - lo, 2 * math.pi)
    cands = torch.stack(
        [
            torch.where(twin <= hi, twin, torch.full_like(twin, lo)),
            torch.full_like(twin, lo),
            torch.full_like(twin, hi),
        ],
        dim=-1,
    )
    pick = torch.cos(cands - want[:, None]).argmax(dim=-1, keepdim=True)
    return torch.gather(cands, 1, pick)[:, 0]


class _State(NamedTuple):
    q: Tensor  # (B, S, n) [rad]
    pose: Tensor  # (B, S, 4, 4) flange poses of q
    jac: Tensor  # (B, S, 6, n) their geometric Jacobians


class CCD(IterativeSolver):
    """Geometric cyclic coordinate descent for position targets, on the search core.

    One iteration is a sweep over all joints (last to first by default, the classic order), each
    set to its best angle (a prismatic joint: its best length) in closed form; every start of a
    target descends at once. The recorded curve is the paper's clipped one: the best error so far
    after each sweep.

    Args:
        name: shown in tables.
        max_iters: sweeps at most (the paper's 300).
        n_starts: random starts per target when no seeds are given.
        order: ``"backward"`` (flange to base) or ``"forward"``.
        dtype: ``"float64"`` (default) or ``"float32"``.
        compact: drop finished targets from the working tensors whenever half of them are done.
        callback: ``callback(iteration, best_err_mm (B,))`` per sweep (after the solve).
    """

    tracks_seeds = False  # each sweep turns every joint to its own optimum: no branch is kept

    kinds = ("position",)

    def __init__(
        self,
        name: str = "ccd",
        max_iters: int = 300,
        n_starts: int = 1,
        order: str = "backward",
        dtype: str = "float64",
        compact: bool = True,
        callback: Callable[[int, Tensor], None] | None = None,
    ) -> None:
        if order not in ("backward", "forward"):
            raise ValueError(f"order must be 'backward' or 'forward', got {order!r}")
        super().__init__(name, max_iters, option_int("n_starts", n_starts, 1), (), dtype=dtype,
                         compact=compact, callback=callback)  # fmt: skip
        self.n_starts = self.n_seeds
        self.order = order

    def _state(self, robot, q: Tensor) -> _State:
        b, s, n = q.shape
        pose, jac = robot.fk_jacobian_unchecked(q.reshape(b * s, n))
        return _State(q, pose.reshape(b, s, 4, 4), jac.reshape(b, s, 6, n))

    def init(self, problem: IKProblem, targets: Tensor, x0: Tensor, gen):
        if problem.robot.mimic:
            raise ValueError(
                f"ccd sets one joint at a time in closed form, which a mimic coupling breaks "
                f"(robot {problem.robot.name!r} couples {sorted(problem.robot.mimic)}); use "
                f"method='lm' or 'nr'"
            )
        return self._state(problem.robot, x0), self.evaluate(problem, targets, x0)

    def step(self, problem: IKProblem, targets: Tensor, state: _State, it: int, gen):
        robot = problem.robot
        b, s, n = state.q.shape
        q = state.q.reshape(b * s, n)
        pose, jac = state.pose.reshape(b * s, 4, 4), state.jac.reshape(b * s, 6, n)
        rep = targets.repeat_interleave(s, dim=0) if s > 1 else targets
        limits = robot.limits.tolist()
        joints = range(n - 1, -1, -1) if self.order == "backward" else range(n)
        seen = []
        for i in joints:
            lo, hi = limits[i]
            if robot.is_prismatic[i]:
                # a slide along z moves the flange by d z: the best d is z · (t - e), clamped
                z = jac[:, :3, i]
                want = q[:, i] + (z * (rep - pose[:, :3, 3])).sum(-1)
                new_i = want.clamp(lo, hi)
            else:
                new_i = ccd_joint_angle(jac[:, :, i], pose[:, :3, 3], rep, q[:, i], lo, hi)
            q = torch.cat([q[:, :i], new_i[:, None], q[:, i + 1 :]], dim=1)
            pose, jac = robot.fk_jacobian_unchecked(q)
            # every joint update is a candidate: the best of a sweep may come before its end
            seen.append(q.reshape(b, s, n))
        cand = torch.cat(seen, dim=1)  # (B, n S, n)
        state = _State(q.reshape(b, s, n), pose.reshape(b, s, 4, 4), jac.reshape(b, s, 6, n))
        return state, self.evaluate(problem, targets, cand)

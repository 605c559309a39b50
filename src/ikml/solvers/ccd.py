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

import torch
from torch import Tensor

from ikml.solvers.base import (
    Stopwatch,
    option_int,
    parse_dtype,
    require_positions,
    start_points,
)
from ikml.types import IKProblem, IKResult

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


def _err_mm(pose: Tensor, targets: Tensor) -> Tensor:
    """(N, 4, 4) poses, (N, 3) targets [m] -> (N,) position error [mm]."""
    return ((pose[:, :3, 3] - targets) ** 2).sum(dim=-1).sqrt() * 1000.0


class CCD:
    """Geometric cyclic coordinate descent for position targets.

    One iteration is a sweep over all joints (last to first by default, the classic order), each
    set to its best angle in closed form. The recorded curve is the paper's clipped one: the best
    error so far after each sweep. A target stops when its best start is within tolerance.

    Args:
        name: shown in tables.
        max_iters: sweeps at most (the paper's 300).
        n_starts: random starts per target when no seeds are given (all run at once).
        order: ``"backward"`` (flange to base) or ``"forward"``.
        dtype: ``"float64"`` (default) or ``"float32"``.
        compact: drop finished targets from the working tensors whenever half of them are done
            (at most log2 B index_selects), so a few slow targets do not keep B-sized sweeps.
        callback: ``callback(iteration, best_err_mm (B,))`` after every sweep.
    """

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
        self.name = name
        self.max_iters = option_int("max_iters", max_iters, 1)
        self.n_starts = option_int("n_starts", n_starts, 1)
        self.order = order
        self.dtype = parse_dtype(dtype)
        self.compact = bool(compact)
        self.callback = callback

    def solve(
        self,
        problem: IKProblem,
        seeds: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> IKResult:
        """Descend from seeds (B, S, n) or ``n_starts`` uniform random starts per target."""
        require_positions(problem, self.name)
        with torch.no_grad():
            return self._solve(problem, seeds, generator)

    def _solve(self, problem: IKProblem, seeds, gen) -> IKResult:
        robot, b, dev = problem.robot, problem.batch_size, problem.targets.device
        watch = Stopwatch(dev)
        with watch(self.name):
            seeds = start_points(problem, seeds, self.n_starts, self.dtype, gen)
            s = seeds.shape[1]
            q = seeds.reshape(b * s, robot.dof)  # (N, n), N = B S, target-major
            targets = problem.targets.to(self.dtype).repeat_interleave(s, dim=0)  # (N, 3)
            limits = robot.limits.tolist()
            joints = range(robot.dof - 1, -1, -1) if self.order == "backward" else range(robot.dof)
            pose, jac = robot.fk_jacobian_unchecked(q)
            best_err, best_q = _err_mm(pose, targets), q  # (N,) [mm], (N, n)
            tgt_best = best_err.reshape(b, s).min(dim=1).values  # (B,)
            active_t = tgt_best >= problem.tol_mm
            iters = torch.zeros(b, dtype=torch.long, device=dev)
            # working targets: rows_t[i] is the target of working target i; out_* hold all
            rows_t = torch.arange(b, device=dev)
            out_err = best_err.reshape(b, s)
            out_q = best_q.reshape(b, s, robot.dof)
            out_iters = iters
            history = [tgt_best]
            for it in range(self.max_iters):
                n_active = int(active_t.sum())
                if n_active == 0:
                    break
                bw = active_t.shape[0]
                if self.compact and 2 * n_active <= bw:
                    out_err = out_err.index_copy(0, rows_t, best_err.reshape(bw, s))
                    out_q = out_q.index_copy(0, rows_t, best_q.reshape(bw, s, robot.dof))
                    out_iters = out_iters.index_copy(0, rows_t, iters)
                    keep = active_t.nonzero()[:, 0]
                    keep_rows = (keep[:, None] * s + torch.arange(s, device=dev)).reshape(-1)
                    rows_t, iters, active_t, tgt_best = (
                        t[keep] for t in (rows_t, iters, active_t, tgt_best)
                    )
                    q, targets, best_err, best_q, pose, jac = (
                        t[keep_rows] for t in (q, targets, best_err, best_q, pose, jac)
                    )
                    bw = n_active
                active = active_t.repeat_interleave(s)
                for i in joints:
                    lo, hi = limits[i]
                    new_i = ccd_joint_angle(jac[:, :, i], pose[:, :3, 3], targets, q[:, i], lo, hi)
                    q = torch.where(
                        active[:, None],
                        torch.cat([q[:, :i], new_i[:, None], q[:, i + 1 :]], dim=1),
                        q,
                    )
                    pose, jac = robot.fk_jacobian_unchecked(q)
                    err = _err_mm(pose, targets)
                    better = active & (err < best_err)
                    best_err = torch.where(better, err, best_err)
                    best_q = torch.where(better[:, None], q, best_q)
                iters = iters + active_t.long()
                tgt_best = best_err.reshape(bw, s).min(dim=1).values
                history.append(out_err.min(dim=1).values.index_copy(0, rows_t, tgt_best))
                if self.callback is not None:
                    self.callback(it, history[-1])
                active_t = active_t & (tgt_best >= problem.tol_mm)
            bw = active_t.shape[0]
            out_err = out_err.index_copy(0, rows_t, best_err.reshape(bw, s))
            out_q = out_q.index_copy(0, rows_t, best_q.reshape(bw, s, robot.dof))
            out_iters = out_iters.index_copy(0, rows_t, iters)
            pick = out_err.argmin(dim=1)
            q_best = out_q[torch.arange(b, device=dev), pick]
        return problem.result(q_best, out_iters, watch.total_s, watch.times_s, torch.stack(history))

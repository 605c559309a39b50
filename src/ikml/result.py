"""What a solve returns: `Outcome`, the solvers' own form (metres, radians; numpy arrays on the
host, tensors elsewhere), and `IKResult`, its tensor form at the API's edge (mm, degrees)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

__all__ = ["IKResult", "Outcome"]


class Outcome(NamedTuple):
    """A solver's answer for B targets, all arrays numpy or all tensors (`ikml.solvers.protocol`).

    ``err_m``, ``rot_rad`` and ``success`` are those of this very q (float64 FK; success =
    converged AND within the limits), or None where the call asked not to score.
    """

    q: Any  # (B, n) [rad]
    err_m: Any | None  # (B,) [m]
    rot_rad: Any | None  # (B,) [rad]; None for position targets
    success: Any | None  # (B,) bool
    iterations: Any  # (B,) int64
    times_s: dict[str, float]
    candidates: Any | None = None  # (B, S, n) [rad] ranked, best first, for a next stage
    history_m: Any | None = None  # (T, B) [m] best position error after each iteration
    # (B,) [m] the raw minimum distance over the collision scene of q (the compiled loop
    # measures it), or None (no scene, or not measured: `to_result` measures it)
    min_distance_m: Any | None = None
    solutions: Any | None = None  # (B, K, n) [rad] distinct solutions (n_solutions), NaN-padded

    def host(self) -> Outcome:
        """The same outcome as numpy arrays (zero-copy from CPU tensors)."""
        if isinstance(self.q, np.ndarray):
            return self
        return Outcome(*(_np(v) for v in self[:5]), self.times_s, _np(self.candidates),
                       _np(self.history_m), _np(self.min_distance_m),
                       _np(self.solutions))  # fmt: skip

    def torch(self, device: torch.device | str = "cpu") -> Outcome:
        """The same outcome as tensors on ``device`` (zero-copy from numpy on the CPU)."""
        dev = device if isinstance(device, torch.device) else torch.device(device)
        if isinstance(self.q, Tensor) and self.q.device == dev:
            return self
        cpu = dev.type == "cpu"
        return Outcome(*(_t(v, dev, cpu) for v in self[:5]), self.times_s,
                       _t(self.candidates, dev, cpu), _t(self.history_m, dev, cpu),
                       _t(self.min_distance_m, dev, cpu), _t(self.solutions, dev, cpu))  # fmt: skip


def _np(x: Any) -> Any:
    return x.detach().cpu().numpy() if isinstance(x, Tensor) else x


def _t(x: Any, device: torch.device, cpu: bool) -> Any:
    if x is None:
        return None
    if isinstance(x, np.ndarray):
        t = torch.from_numpy(x)
        return t if cpu else t.to(device)
    return x if x.device == device else x.to(device)


@dataclass(frozen=True)
class IKResult:
    """The best candidate per target and how it was found.

    Attributes:
        q: (B, n) [rad] best joint vector per target.
        err_mm: (B,) position error of q [mm].
        success: (B,) bool: error below tolerance AND q within the joint limits (AND
            collision-free with the margin, where the problem has a collision scene).
        iterations: (B,) iterations used (0 for one-shot predictors; summed over stages).
        time_s: wall time of the whole solve [s].
        stage_times_s: wall time per stage of a pipeline [s] (``"0:tree"``); a compiled
            predictor and the refiner it seeds that ran as one call share one key
            (``"0:ffnn_pose+1:lm"``).
        history_mm: (T, B) best error so far after each iteration [mm], or None.
        rot_err_deg: (B,) orientation error [deg] for pose and axis targets, else None.
        candidates: (B, S, n) [rad] the ranked candidates (best first, ``q`` among them) that a
            one-shot stage hands on to the next stage of a `Pipeline` as its seeds, or None
            (then the next stage starts from ``q``).
        solutions: (B, K, n) [rad] up to K distinct solutions per target (``n_solutions=K``),
            best first, NaN rows where fewer were found; else None.
        limit_margin_rad: (B,) [rad] float64, only where a limit margin was asked
            (``limit_margin_rad=`` / ``limit_margin_m=`` of `ikml.solve`; else None): each q's
            smallest distance to the robot's own limits over its revolute joints (negative
            outside, +inf on an arm without any; `ikml.frames.limit_margins`).
        limit_margin_m: (B,) [m] the same over its prismatic joints (+inf on an arm without).
        min_distance_m: (B,) [m] float64, only with a collision scene (``world=`` /
            ``self_collision=``; else None): each q's smallest signed distance between the
            robot's spheres and the world or each other (negative: penetration).
        collision_free: (B,) bool, with ``min_distance_m``: it is >= ``collision_margin_m``.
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
    solutions: Tensor | None = None
    limit_margin_rad: Tensor | None = None
    limit_margin_m: Tensor | None = None
    min_distance_m: Tensor | None = None
    collision_free: Tensor | None = None

    @property
    def success_rate(self) -> float:
        return float(self.success.double().mean())

    def __repr__(self) -> str:
        return (
            f"IKResult(B={self.q.shape[0]}, success_rate={self.success_rate:.4f}, "
            f"median_err_mm={float(self.err_mm.double().median()):.3g}, time_s={self.time_s:.4g})"
        )

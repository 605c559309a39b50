"""`IKResult`: the best candidate per target and how it was found."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["IKResult"]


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

"""Simulated annealing: P Metropolis chains per target on scikit-opt's fast schedule."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from ikml.options import option_float, option_int
from ikml.solvers.population.base import PopulationSolver, check_positive

__all__ = ["SA"]


class SAState(NamedTuple):
    x: Tensor  # (B, P, n) chain states [rad]
    f: Tensor  # (B, P) [mm]
    log_u: Tensor  # (B, P) the pending Metropolis coins, log U(0, 1)
    log_t: Tensor  # (B,) log temperature
    k: Tensor  # (B,) temperature levels done
    best_f: Tensor  # (B,) best so far [mm]
    prev_best_f: Tensor  # (B,) best at the end of the previous level
    stay: Tensor  # (B,) levels without improvement


class SA(PopulationSolver):
    """Simulated annealing, the paper's Algorithm 1 with scikit-opt's fast schedule (SAFast).

    P independent Metropolis chains per target. At temperature T a move adds
    ``sign(r) T ((1 + 1/T)^|r| - 1) (hi - lo)`` with r ~ U(-1, 1) per joint (clamped to the
    limits: heavy-tailed, so it keeps exploring while narrowing) and is accepted when it is not
    worse or with probability ``exp(-ΔE / T)``. One iteration = one temperature level of
    ``chain_length`` moves per chain, then ``T = T_max exp(-c k^quench)`` with
    ``c = m e^(-n quench)``.
    A target stops when T < T_min or its best stayed the same (``isclose``) for more than
    ``max_stay_counter`` levels. Temperatures are kept as logarithms so T_min = 1e-50 works in
    float32 too. Energies are position errors in millimetres, the unit of the paper's tuning.

    Budget: P x chain_length evaluations per level; the default 20 x 15 = 300 equals
    scikit-opt's single chain of L = 300, with 15 sequential steps instead of 300.

    Random draws per move, in order: r (B, P, n), u (B, P).

    Args:
        pop_size: chains per target.
        max_iters: temperature levels at most (T_min stops at 326 with the defaults).
        chain_length: moves per chain per level.
        t_max, t_min: the temperature range (the paper's tuned 100 and 1e-50).
        max_stay_counter: the paper's tuned 20.
        m, n, quench: the schedule constants.
        **kwargs: see `PopulationSolver`.
    """

    def __init__(
        self,
        name: str = "sa",
        pop_size: int = 20,
        max_iters: int = 400,
        chain_length: int = 15,
        t_max: float = 100.0,
        t_min: float = 1e-50,
        max_stay_counter: int = 20,
        m: float = 1.0,
        n: float = 1.0,
        quench: float = 1.0,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        check_positive(t_max=t_max, t_min=t_min, m=m, quench=quench)
        option_float("n", n)
        if not t_min < t_max:
            raise ValueError(f"need t_min < t_max, got t_min={t_min}, t_max={t_max}")
        self.chain_length = option_int("chain_length", chain_length, 1)
        self.max_stay_counter = option_int("max_stay_counter", max_stay_counter, 0)
        self.steps_per_iter = self.chain_length
        self.t_max, self.t_min = float(t_max), float(t_min)
        self.quench = float(quench)
        self.c = float(m) * math.exp(-float(n) * self.quench)

    def setup(self, pop, fit, bounds, gen):
        fit = fit * 1000.0  # energies in mm: the unit the paper's temperatures are tuned for
        b, dev, dt = pop.shape[0], pop.device, pop.dtype
        best = fit.min(dim=1).values
        return SAState(
            pop,
            fit,
            torch.zeros_like(fit),
            torch.full((b,), math.log(self.t_max), dtype=dt, device=dev),
            torch.zeros(b, dtype=torch.long, device=dev),
            best,
            best,
            torch.zeros(b, dtype=torch.long, device=dev),
        )

    def ask(self, state, bounds, it, gen):
        x = state.x
        r = 2 * torch.rand(x.shape, generator=gen, dtype=x.dtype, device=x.device) - 1
        u = torch.rand(x.shape[:2], generator=gen, dtype=x.dtype, device=x.device)
        a = r.abs()
        log_t = state.log_t[:, None, None]
        # T ((1 + 1/T)^a - 1) = exp((1 - a) log T + a log(1 + T)) - T, finite for tiny T
        step = torch.exp((1 - a) * log_t + a * torch.log1p(log_t.exp())) - log_t.exp()
        cand = bounds.clamp(x + torch.sign(r) * step * bounds.span)
        return cand, state._replace(log_u=torch.log(u))

    def tell(self, state, cand, fit):
        fit = fit * 1000.0  # [mm]
        d_e = fit - state.f
        inv_t = torch.exp(-state.log_t)[:, None]
        accept = (d_e < 0) | (state.log_u < -d_e * inv_t)
        return state._replace(
            x=torch.where(accept[..., None], cand, state.x),
            f=torch.where(accept, fit, state.f),
            best_f=torch.minimum(state.best_f, fit.min(dim=1).values),
        )

    def end_iter(self, state, it):
        k = state.k + 1
        log_t = math.log(self.t_max) - self.c * k.to(state.log_t.dtype) ** self.quench
        # numpy.isclose(new, old): scikit-opt's stay test
        same = (state.best_f - state.prev_best_f).abs() <= 1e-8 + 1e-5 * state.prev_best_f.abs()
        stay = torch.where(same, state.stay + 1, torch.zeros_like(state.stay))
        return state._replace(log_t=log_t, k=k, prev_best_f=state.best_f, stay=stay)

    def stopped(self, state):
        return (state.log_t < math.log(self.t_min)) | (state.stay > self.max_stay_counter)

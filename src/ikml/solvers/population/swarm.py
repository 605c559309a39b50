"""Swarms: particle swarm optimisation (the paper's PSO) and quantum-behaved PSO."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ikml.options import option_float
from ikml.solvers.population.base import PopulationSolver, check_positive, take

__all__ = ["PSO", "QPSO"]


class SwarmState(NamedTuple):
    x: Tensor  # (B, P, n) positions [rad]
    v: Tensor  # (B, P, n) velocities [rad / iteration] (zeros for QPSO)
    pbest_x: Tensor  # (B, P, n) personal bests
    pbest_f: Tensor  # (B, P) [m]
    gbest_x: Tensor  # (B, n) swarm best
    gbest_f: Tensor  # (B,) [m]


def _swarm_tell(state: SwarmState, cand: Tensor, fit: Tensor) -> SwarmState:
    better = fit < state.pbest_f
    pbest_f = torch.where(better, fit, state.pbest_f)
    pbest_x = torch.where(better[..., None], cand, state.pbest_x)
    g_f, g_idx = pbest_f.min(dim=1)
    g_x = take(pbest_x, g_idx)
    improved = g_f < state.gbest_f
    return SwarmState(
        cand,
        state.v,
        pbest_x,
        pbest_f,
        torch.where(improved[:, None], g_x, state.gbest_x),
        torch.where(improved, g_f, state.gbest_f),
    )


def _swarm_init(pop: Tensor, fit: Tensor, v: Tensor) -> SwarmState:
    g_f, g_idx = fit.min(dim=1)
    return SwarmState(pop, v, pop, fit, take(pop, g_idx), g_f)


class PSO(PopulationSolver):
    """Particle swarm optimisation, the paper's Algorithm 3 (eq. 10-11).

    ``v ← w v + c1 r1 (pbest - x) + c2 r2 (gbest - x)``, ``x ← clamp(x + v)`` with r1, r2
    uniform per particle and joint; velocities start uniform in ±(hi - lo) (scikit-opt's rule).

    Random draws per iteration: r1, r2 ~ U(0, 1) of shape (B, P, n), in that order.

    Args:
        pop_size: particles per target (the paper's tuned 20).
        max_iters: iterations.
        w: inertia weight; c1, c2: cognitive and social coefficients (scikit-opt's defaults).
        **kwargs: see `PopulationSolver`.
    """

    def __init__(
        self,
        name: str = "pso",
        pop_size: int = 20,
        max_iters: int = 150,
        w: float = 0.8,
        c1: float = 0.5,
        c2: float = 0.5,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        self.w = option_float("w", w)
        self.c1, self.c2 = option_float("c1", c1, 0.0), option_float("c2", c2, 0.0)

    def setup(self, pop, fit, bounds, gen):
        v = 2 * torch.rand(pop.shape, generator=gen, dtype=pop.dtype, device=pop.device) - 1
        return _swarm_init(pop, fit, v * bounds.span)

    def ask(self, state, bounds, it, gen):
        r1 = torch.rand(state.x.shape, generator=gen, dtype=state.x.dtype, device=state.x.device)
        r2 = torch.rand(state.x.shape, generator=gen, dtype=state.x.dtype, device=state.x.device)
        v = (
            self.w * state.v
            + self.c1 * r1 * (state.pbest_x - state.x)
            + self.c2 * r2 * (state.gbest_x[:, None] - state.x)
        )
        return bounds.clamp(state.x + v), state._replace(v=v)

    def tell(self, state, cand, fit):
        return _swarm_tell(state, cand, fit)


class QPSO(PopulationSolver):
    """Quantum-behaved PSO (Sun, Feng & Xu 2004): particles sample a delta potential well.

    ``p = φ pbest + (1 - φ) gbest``, ``x ← p ± β |mbest - x| ln(1/u)`` with mbest the mean of the
    personal bests and the contraction-expansion coefficient β falling linearly from
    ``beta_start`` to ``beta_end`` over ``max_iters``.

    Random draws per iteration: φ, u, s ~ U(0, 1) of shape (B, P, n), in that order
    (s < 1/2 takes the minus sign).

    Args:
        pop_size: particles per target.
        max_iters: iterations.
        beta_start, beta_end: the β schedule (Sun et al.'s 1.0 -> 0.5).
        **kwargs: see `PopulationSolver`.
    """

    def __init__(
        self,
        name: str = "qpso",
        pop_size: int = 20,
        max_iters: int = 300,
        beta_start: float = 1.0,
        beta_end: float = 0.5,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        check_positive(beta_start=beta_start, beta_end=beta_end)
        self.beta_start, self.beta_end = float(beta_start), float(beta_end)

    def setup(self, pop, fit, bounds, gen):
        return _swarm_init(pop, fit, torch.zeros_like(pop))

    def ask(self, state, bounds, it, gen):
        x = state.x
        beta = self.beta_start - (self.beta_start - self.beta_end) * it / self.max_iters
        phi = torch.rand(x.shape, generator=gen, dtype=x.dtype, device=x.device)
        u = torch.rand(x.shape, generator=gen, dtype=x.dtype, device=x.device)
        s = torch.rand(x.shape, generator=gen, dtype=x.dtype, device=x.device)
        mbest = state.pbest_x.mean(dim=1, keepdim=True)
        p = phi * state.pbest_x + (1 - phi) * state.gbest_x[:, None]
        jump = beta * (mbest - x).abs() * torch.log(1.0 / u.clamp_min(1e-300))
        return bounds.clamp(torch.where(s < 0.5, p - jump, p + jump)), state

    def tell(self, state, cand, fit):
        return _swarm_tell(state, cand, fit)

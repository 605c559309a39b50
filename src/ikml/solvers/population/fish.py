"""The artificial fish swarm algorithm (Li 2002), scikit-opt's variant, batched."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ikml.options import option_int
from ikml.solvers.population.base import PopulationSolver, check_positive, take

__all__ = ["AFSA"]


class AFSAState(NamedTuple):
    x: Tensor  # (B, P, n) fish [rad]
    f: Tensor  # (B, P) [m]
    visual: Tensor  # (B,) visual range [rad], decays by q per iteration
    target: Tensor  # (B, P, n) pending move target of the current behaviour
    move: Tensor  # (B, P) bool: the pending move goes towards target
    n_vis: Tensor  # (B, P) fish in sight in the current behaviour
    leader_f: Tensor  # (B, P) fitness of the best fish in sight (follow) [m]
    phase: int  # 0 swarm probe, 1 swarm move, 2 follow probe, 3 follow move


class AFSA(PopulationSolver):
    """Artificial fish swarm (Li 2002), scikit-opt's variant, all fish moving synchronously.

    Each iteration every fish *swarms* (moves towards the centre of the fish within ``visual``
    when that centre is better and not crowded: ``f_centre · n < δ f``), then *follows* (towards
    the best fish in sight, same test); a fish that cannot do either *preys*: up to
    ``max_try_num`` random points within ``visual``, moving towards the first better one, or a
    random step within ``visual`` if none is better. Moves go ``x + step · U(0, 1) · (target - x)``.
    After each iteration the visual range shrinks by the factor q. scikit-opt moves the fish one
    at a time (each sees the others' new positions); here all fish of a behaviour move at once,
    which is what makes one batched FK call per phase possible (4 per iteration).

    Budget: P (2 · max_try_num + 5) evaluations per iteration.

    Random draws per iteration, in order: swarm phase: prey tries (B, P, M, n), random step
    (B, P, n); swarm move U(0, 1) (B, P, 1); follow phase: the same.

    Args:
        pop_size: fish per target (Table 3 tunes it to 1, where only preying is left).
        max_iters: iterations.
        max_try_num: prey attempts (the paper's MAS, 4).
        step: step fraction of a move towards a target (scikit-opt's 0.5).
        visual: initial visual range [rad] (the paper's 0.6).
        q: per-iteration decay of the visual range (the paper's 0.971).
        delta: crowding factor (scikit-opt's 0.5).
        **kwargs: see `PopulationSolver`.
    """

    steps_per_iter = 4

    def __init__(
        self,
        name: str = "afsa",
        pop_size: int = 1,
        max_iters: int = 300,
        max_try_num: int = 4,
        step: float = 0.5,
        visual: float = 0.6,
        q: float = 0.971,
        delta: float = 0.5,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        self.max_try_num = option_int("max_try_num", max_try_num, 1)
        check_positive(step=step, visual=visual, q=q, delta=delta)
        self.step_fraction, self.visual, self.q, self.delta = (
            float(step),
            float(visual),
            float(q),
            float(delta),
        )

    def setup(self, pop, fit, bounds, gen):
        b = fit.shape[0]
        full = lambda v: torch.full((b,), v, dtype=pop.dtype, device=pop.device)  # noqa: E731
        return AFSAState(
            pop,
            fit,
            full(self.visual),
            torch.zeros_like(pop),
            torch.zeros_like(fit, dtype=torch.bool),
            torch.zeros_like(fit),
            torch.zeros_like(fit),
            0,
        )

    def _in_sight(self, state: AFSAState) -> Tensor:
        """(B, P, P) bool: fish j is within fish i's visual range (and is not i)."""
        dist = torch.cdist(state.x, state.x)
        return (dist > 0) & (dist < state.visual[:, None, None])

    def ask(self, state, bounds, it, gen):
        x = state.x
        (b, p, n), dev, dt = x.shape, x.device, x.dtype
        if state.phase in (1, 3):
            r = torch.rand(b, p, 1, generator=gen, dtype=dt, device=dev)
            cand = x + self.step_fraction * r * (state.target - x)
            return bounds.clamp(torch.where(state.move[..., None], cand, x)), state
        sight = self._in_sight(state)
        n_vis = sight.sum(dim=2)  # (B, P)
        vis = state.visual[:, None, None, None]
        tries = x[:, :, None] + vis * (
            2 * torch.rand(b, p, self.max_try_num, n, generator=gen, dtype=dt, device=dev) - 1
        )
        wander = x + vis[:, :, 0] * (
            2 * torch.rand(b, p, n, generator=gen, dtype=dt, device=dev) - 1
        )
        probes = [tries, wander[:, :, None]]
        if state.phase == 0:
            centre = (sight.to(dt) @ x) / n_vis.clamp_min(1)[..., None].to(dt)
            probes.insert(0, centre[:, :, None])
            leader_x, leader_f = state.target, state.leader_f
        else:
            masked = torch.where(sight, state.f[:, None, :], torch.inf)
            leader_f, leader = masked.min(dim=2)
            leader_x = take(x, leader)
        cand = bounds.clamp(torch.cat(probes, dim=2))  # (B, P, K, n)
        return cand, state._replace(n_vis=n_vis, target=leader_x, leader_f=leader_f)

    def tell(self, state, cand, fit):
        phase = state.phase
        if phase in (1, 3):
            x = torch.where(state.move[..., None], cand, state.x)
            f = torch.where(state.move, fit, state.f)
            return state._replace(x=x, f=f, phase=(phase + 1) % 4)
        m = self.max_try_num
        if phase == 0:
            leader_x, leader_f = cand[:, :, 0], fit[:, :, 0]
            cand, fit = cand[:, :, 1:], fit[:, :, 1:]
        else:
            leader_x, leader_f = state.target, state.leader_f
        f_now = state.f
        social = (state.n_vis > 0) & (leader_f * state.n_vis < self.delta * f_now)
        found = fit[:, :, :m] < f_now[..., None]  # (B, P, M)
        first = found.to(torch.int8).argmax(dim=2)  # first better try (0 when none)
        prey_x = torch.gather(
            cand[:, :, :m], 2, first[:, :, None, None].expand(-1, -1, 1, cand.shape[-1])
        )[:, :, 0]
        preyed = found.any(dim=2)
        target = torch.where(social[..., None], leader_x, prey_x)
        move = social | preyed
        # a fish with neither a leader nor a better try wanders, and its wander is already scored
        x = torch.where(move[..., None], state.x, cand[:, :, m])
        f = torch.where(move, f_now, fit[:, :, m])
        return state._replace(x=x, f=f, target=target, move=move, phase=phase + 1)

    def end_iter(self, state, it):
        return state._replace(visual=state.visual * self.q)

"""Evolution: the paper's real-coded genetic algorithm and differential evolution."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ikml.options import option_float, option_int
from ikml.solvers.population.base import PopulationSolver, check_prob, reflect, take

__all__ = ["DE", "GA"]


class PopState(NamedTuple):
    x: Tensor  # (B, P, n) [rad]
    f: Tensor  # (B, P) [m]


class GA(PopulationSolver):
    """Real-coded genetic algorithm, the paper's Algorithm 2.

    Each generation makes P children: two parents by tournament on the fitness, blend crossover
    (BLX-α: each gene uniform in the parents' interval widened by α on both sides) with
    probability ``crossover_rate``, then mutation as in a binary GA of ``bits`` bits per gene
    with per-bit rate ``mutation_rate`` (a gene flips one random bit k with probability
    1 - (1 - rate)^bits, a kick of ±(hi - lo) 2^-k); genes are reflected into the limits.
    "Replace worst old with best new": the next population is the best P of parents and
    children (elitist, μ + λ). A plain uniform-reset mutation at 1 % leaves the population
    collapsed and stuck at a few mm; the bit-scale kicks are what let the paper's binary GA reach
    1e-4 mm.

    Random draws per iteration, in order: tournament indices randint(P) (B, P, 2, k); blend
    u ~ U(0, 1) (B, P, n); crossover coin (B, P, 1); flip coin (B, P, n); bit randint (B, P, n);
    direction coin (B, P, n).

    Args:
        pop_size: individuals per target (the paper's tuned 30).
        max_iters: generations.
        mutation_rate: per-bit mutation probability (the paper's tuned 1 %).
        crossover_rate: probability that a child is a blend rather than a copy of parent 1.
        tournament_size: k.
        blend_alpha: α of BLX-α.
        bits: bits per gene of the emulated binary code (25 ≈ scikit-opt's 1e-7 precision).
        **kwargs: see `PopulationSolver`.
    """

    def __init__(
        self,
        name: str = "ga",
        pop_size: int = 30,
        max_iters: int = 200,
        mutation_rate: float = 0.01,
        crossover_rate: float = 0.9,
        tournament_size: int = 3,
        blend_alpha: float = 0.5,
        bits: int = 25,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        check_prob(mutation_rate=mutation_rate, crossover_rate=crossover_rate)
        self.mutation_rate, self.crossover_rate = float(mutation_rate), float(crossover_rate)
        self.tournament_size = option_int("tournament_size", tournament_size, 1)
        self.blend_alpha = option_float("blend_alpha", blend_alpha, 0.0)
        self.bits = option_int("bits", bits, 1)

    def setup(self, pop, fit, bounds, gen):
        return PopState(pop, fit)

    def ask(self, state, bounds, it, gen):
        x, f = state
        (b, p, n), dev, dt = x.shape, x.device, x.dtype
        entrants = torch.randint(0, p, (b, p, 2, self.tournament_size), generator=gen, device=dev)
        f_ent = torch.gather(f, 1, entrants.reshape(b, -1)).reshape(entrants.shape)
        winners = torch.gather(entrants, 3, f_ent.argmin(dim=3, keepdim=True))[..., 0]  # (B, P, 2)
        parents = take(x, winners)  # (B, P, 2, n)
        p1, p2 = parents[:, :, 0], parents[:, :, 1]
        a = self.blend_alpha
        u = torch.rand(b, p, n, generator=gen, dtype=dt, device=dev) * (1 + 2 * a) - a
        cross = torch.rand(b, p, 1, generator=gen, dtype=dt, device=dev) < self.crossover_rate
        child = torch.where(cross, p1 + u * (p2 - p1), p1)
        # a binary GA's bit flip, as scikit-opt's GA (which the paper used) mutates: a gene of
        # `bits` bits flips some bit with probability 1 - (1 - rate)^bits, and flipping bit k
        # moves it by ±span 2^-k, so the kicks span every scale from coarse to fine
        p_gene = 1.0 - (1.0 - self.mutation_rate) ** self.bits
        flip = torch.rand(b, p, n, generator=gen, dtype=dt, device=dev) < p_gene
        k = torch.randint(1, self.bits + 1, (b, p, n), generator=gen, device=dev).to(dt)
        down = torch.rand(b, p, n, generator=gen, dtype=dt, device=dev) < 0.5
        kick = torch.where(down, -1.0, 1.0) * torch.exp2(-k) * bounds.span
        return reflect(torch.where(flip, child + kick, child), bounds), state

    def tell(self, state, cand, fit):
        x = torch.cat([state.x, cand], dim=1)
        f = torch.cat([state.f, fit], dim=1)
        keep = torch.argsort(f, dim=1, stable=True)[:, : state.x.shape[1]]
        return PopState(take(x, keep), torch.gather(f, 1, keep))


class DE(PopulationSolver):
    """Differential evolution, ``best1bin`` or ``rand1bin`` with synchronous (deferred) updates.

    Mutant ``v = base + F (x_r1 - x_r2)`` (base = the population's best for best1, x_r0 for
    rand1; r0, r1, r2 distinct and not the target individual), binomial crossover with
    ``recombination`` (one gene always from the mutant), reflected into the limits, then greedy
    one-to-one selection (a trial replaces its parent when not worse). The defaults are scipy's
    ``differential_evolution`` ones with ``updating="deferred"``; F dithers uniformly in
    ``mutation = (lo, hi)`` once per generation and target.

    Random draws per iteration, in order: F coin (B, 1, 1) (when dithering); index keys
    (B, P, P); crossover coin (B, P, n); forced gene randint(n) (B, P).

    Args:
        pop_size: individuals per target (the paper's tuned 20).
        max_iters: generations.
        strategy: ``"best1bin"`` or ``"rand1bin"``.
        mutation: F, a number or a (lo, hi) dither range.
        recombination: CR.
        **kwargs: see `PopulationSolver`.
    """

    _STRATEGIES = ("best1bin", "rand1bin")

    def __init__(
        self,
        name: str = "de",
        pop_size: int = 20,
        max_iters: int = 200,
        strategy: str = "best1bin",
        mutation: float | tuple[float, float] = (0.5, 1.0),
        recombination: float = 0.7,
        **kwargs,
    ) -> None:
        super().__init__(name, pop_size, max_iters, **kwargs)
        if strategy not in self._STRATEGIES:
            raise ValueError(f"strategy must be one of {self._STRATEGIES}, got {strategy!r}")
        if self.pop_size < 4:
            raise ValueError(f"DE needs pop_size >= 4, got {self.pop_size}")
        if isinstance(mutation, int | float):
            mutation = (mutation, mutation)
        mutation = tuple(option_float("mutation", m, 0.0, 2.0) for m in mutation)
        if len(mutation) != 2 or not 0 <= mutation[0] <= mutation[1] <= 2:
            raise ValueError(
                f"mutation must be F or (lo, hi) with 0 <= lo <= hi <= 2, got {mutation}"
            )
        check_prob(recombination=recombination)
        self.strategy, self.mutation = strategy, mutation
        self.recombination = float(recombination)

    def setup(self, pop, fit, bounds, gen):
        return PopState(pop, fit)

    def ask(self, state, bounds, it, gen):
        x, f = state
        (b, p, n), dev, dt = x.shape, x.device, x.dtype
        lo_f, hi_f = self.mutation
        if hi_f > lo_f:
            big_f = lo_f + (hi_f - lo_f) * torch.rand(b, 1, 1, generator=gen, dtype=dt, device=dev)
        else:
            big_f = torch.full((b, 1, 1), lo_f, dtype=dt, device=dev)
        keys = torch.rand(b, p, p, generator=gen, dtype=dt, device=dev)
        keys = keys + 2.0 * torch.eye(p, dtype=dt, device=dev)  # never pick yourself
        r = keys.argsort(dim=2)[:, :, :3]  # (B, P, 3) distinct donors
        donors = take(x, r)  # (B, P, 3, n)
        if self.strategy == "best1bin":
            base = take(x, f.argmin(dim=1, keepdim=True))  # (B, 1, n)
            mutant = base + big_f * (donors[:, :, 0] - donors[:, :, 1])
        else:
            mutant = donors[:, :, 0] + big_f * (donors[:, :, 1] - donors[:, :, 2])
        cross = torch.rand(b, p, n, generator=gen, dtype=dt, device=dev) < self.recombination
        forced = torch.randint(0, n, (b, p), generator=gen, device=dev)
        cross = cross | torch.nn.functional.one_hot(forced, n).bool()
        return reflect(torch.where(cross, mutant, x), bounds), state

    def tell(self, state, cand, fit):
        take = fit <= state.f
        return PopState(
            torch.where(take[..., None], cand, state.x), torch.where(take, fit, state.f)
        )

"""The Newton-family refinement loop, compiled (numba): one call solves a batch of targets.

Per target, in compiled code: its seeds iterate in lockstep (the first iteration at which one of
them converges ends the round), each iteration evaluates FK and the geometric Jacobian of the
chain, the residual (position, pose, or position + tool axis), one damped least-squares step

    dq = Jᵀ (J Jᵀ + λ I)⁻¹ e,    λ = λ₀ + k · ½‖e‖² + 16 ε tr(J Jᵀ)

(Cholesky of the m x m system, m = 3, 5 or 6), an optional cap on ‖dq‖ and the wrap into the joint
limits; the best candidate so far (converged first, then the lower score) is kept; unsolved
targets restart from fresh uniform seeds for every entry of ``retries``. Targets are independent,
so a batch is split into chunks run in parallel; each target draws its random seeds from its own
counter-based stream (splitmix64 keyed by the call's seed and the target's index), so results do
not depend on the thread count or the chunking. A deadline (``max_time_ms``) is read from
CLOCK_MONOTONIC every few evaluations, never when there is none.

This is the same algorithm as the torch path of `ikml.solvers.newton` (the tests hold one to the
other); the torch path stays for CUDA and for differentiable refinement. The compiled loop itself
is in `ikml.kernels.chain`, beside the FK it calls (see there why).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from ikml.kernels import run_chunks
from ikml.kernels.chain import (
    HAS_CLOCK,
    _seeded_range,
    _solve_range,
    monotonic_s,
    no_collisions,
)

__all__ = [
    "RefineArgs",
    "SeededCall",
    "bind_seeded",
    "bind_serial",
    "deadline_after",
    "seeded_chain",
    "solve_batch",
    "solve_bound",
]

# (0, 0): nothing is recorded into them, so one pair serves every call
_NO_HISTORY = (np.empty((0, 0), dtype=np.float64), np.empty((0, 0), dtype=np.float32))
_NONE = no_collisions()  # the empty scene of a call without collision checks


def solve_batch(
    kind: int,
    targets: np.ndarray,
    axis_local: np.ndarray,
    seeds: np.ndarray,
    n_draw: int,
    pre: np.ndarray,
    post: np.ndarray,
    limits: np.ndarray,
    refine: np.ndarray,
    max_iters: int,
    retries: np.ndarray,
    fparams: np.ndarray,
    rng_seed: int,
    history: bool,
    n_threads: int = 1,
    index_offset: int = 0,
    deadline_s: float = math.inf,
    group: int = 0,
    group_iters: int = 0,
    collisions: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Refine a batch of B targets in compiled code.

    Args:
        kind: target kind (`ikml.kernels.chain.KIND_POS` / ``KIND_POSE`` / ``KIND_AXIS``).
        targets: (B, 3), (B, 12) or (B, 6) as ``kind`` says, in the working dtype.
        axis_local: (3,) the flange axis of axis targets.
        seeds: (B, S, n) [rad] starting points, or (B, 0, n) to draw ``n_draw`` uniform seeds.
        pre, post, limits: the chain (3, 4), (m, 4, 4) and the joint limits (n, 3)
            (`ikml.robot.Robot.kernel_chain`).
        refine: (k,) int64 indices of the joints that move.
        max_iters: steps per round; retries: (R,) int64 seeds per restart round.
        fparams: (8,) [tol_m, rot_tol_rad, rot_weight, λ₀, k, max_step_rad (<= 0: none),
            ε floor, ρ]: ρ > 0 lets a round of given seeds go on past ``group_iters`` steps
            (up to max_iters) while each step multiplies its best score by less than ρ.
        rng_seed: the call's seed (uint64 range); target b draws from stream (seed, offset + b).
        history: record the best position error after every evaluation.
        n_threads: 1 = serial in the calling thread; more = chunks on a thread pool.
        deadline_s: `deadline_after`'s time bound of the whole call (inf: none). Past it each
            target returns its best so far (success still means converged and within the
            limits), and the targets not reached yet evaluate their first seeds only.
        collisions: the scene (cgeo, cpairs) of `ikml.collision.pack` (None: no checks).

    Returns:
        q (B, n), err_m (B,), rot_rad (B,), success (B,) (converged and within the limits,
        and collision-free with a scene), iterations (B,) steps taken, evaluations (B,),
        min_distance_m (B,) (inf without a scene), and history (T, B) [m] (T = the most
        evaluations of any target) or None.
    """
    _check_fparams(fparams)
    b = targets.shape[0]
    dt = targets.dtype
    q_out = np.empty((b, limits.shape[0]), dtype=dt)
    f_out = np.empty((3, b), dtype=dt)
    i_out = np.empty((2, b), dtype=np.int64)
    success = np.empty(b, dtype=np.bool_)
    if history:
        n_given = seeds.shape[1]
        size = n_given if group <= 0 or group >= n_given else group
        n_groups = 1 if n_given == 0 else -(-n_given // size)
        cap = group_iters if group_iters > 0 and n_given > 0 else max_iters
        if fparams[7] > 0.0:  # given rounds may go on to max_iters while contracting
            cap = max(cap, max_iters)
        rows = n_groups * (cap + 1) + retries.shape[0] * (max_iters + 1)
        hist = np.empty((rows, b), dtype=dt)
    else:
        hist = _NO_HISTORY[0] if dt == np.float64 else _NO_HISTORY[1]
    args = (
        kind, targets, axis_local, seeds, 0, n_draw, int(group), int(group_iters),
        pre, post, limits, refine, max_iters, retries,
        fparams, np.uint64(rng_seed), index_offset, float(deadline_s), *(collisions or _NONE),
        q_out, f_out, i_out, success, hist,
    )  # fmt: skip
    _run(_solve_range, b, args, n_threads)
    return _result(q_out, f_out, i_out, success,
                   hist[: int(i_out[1].max())] if history and b else None)  # fmt: skip


class RefineArgs(NamedTuple):
    """The refinement's arguments that stay the same from call to call of one solver on one
    kind of problem (`solve_batch` documents each)."""

    kind: int
    axis_local: np.ndarray
    pre: np.ndarray
    post: np.ndarray
    limits: np.ndarray
    refine: np.ndarray
    max_iters: int
    retries: np.ndarray
    fparams: np.ndarray
    group: int = 0
    group_iters: int = 0
    collisions: tuple[np.ndarray, np.ndarray] | None = None


def bind_serial(args: RefineArgs, n_draw: int) -> tuple:
    """The arguments of `solve_batch` that stay the same from call to call of one solver on one
    kind of problem (random seeds, no history, no deadline), bound once for `solve_bound`."""
    a = args
    _check_fparams(a.fparams)
    dt = a.pre.dtype
    no_seeds = np.empty((0, 0, a.limits.shape[0]), dtype=dt)
    fixed = (a.axis_local, no_seeds, 0, int(n_draw), int(a.group), int(a.group_iters), a.pre,
             a.post, a.limits, a.refine, int(a.max_iters), a.retries, a.fparams)  # fmt: skip
    tail = (0, math.inf, *(a.collisions or _NONE))
    hist = _NO_HISTORY[0] if dt == np.float64 else _NO_HISTORY[1]
    return a.limits.shape[0], dt, int(a.kind), fixed, tail, hist


def solve_bound(bound: tuple, targets: np.ndarray, rng_seed: int) -> tuple:
    """`solve_batch` of ``targets`` (B, ...) from ``n_draw`` random seeds each, on the calling
    thread, with the arguments `bind_serial` bound: the same result bit for bit, without the
    per-call Python of the general entry (a one-target call's overhead is a good share of its
    time). Returns q (B, n), f (3, B) [err_m, rot_rad, min_distance_m], i (2, B) [steps,
    evaluations], success (B,)."""
    n, dt, kind, fixed, tail, hist = bound
    b = targets.shape[0]
    q_out = np.empty((b, n), dtype=dt)
    f_out = np.empty((3, b), dtype=dt)
    i_out = np.empty((2, b), dtype=np.int64)
    success = np.empty(b, dtype=np.bool_)
    _solve_range(0, b, kind, targets, *fixed, np.uint64(rng_seed), *tail, q_out, f_out, i_out,
                 success, hist)  # fmt: skip
    return q_out, f_out, i_out, success


N_FPARAMS = 8


def _check_fparams(fparams: np.ndarray) -> None:
    # the compiled loop indexes them without bounds checks
    if fparams.shape != (N_FPARAMS,) or fparams.dtype != np.float64:
        raise ValueError(f"fparams must be a float64 array of shape ({N_FPARAMS},), "
                         f"got {fparams.dtype} {fparams.shape}")  # fmt: skip


def _run(kernel, b: int, args: tuple, n_threads: int) -> None:
    """``kernel(lo, hi, *args)`` over targets 0..b-1: serial, or in chunks on threads."""
    if n_threads <= 1:
        kernel(0, b, *args)
    else:
        run_chunks(lambda lo, hi: kernel(lo, hi, *args), b, n_threads)


def _result(q_out, f_out, i_out, success, history) -> dict[str, np.ndarray]:
    return {
        "q": q_out,
        "err_m": f_out[0],
        "rot_rad": f_out[1],
        "min_distance_m": f_out[2],
        "success": success,
        "iterations": i_out[0],
        "evaluations": i_out[1],
        "history": history,
    }


def deadline_after(max_time_ms: float | None) -> float:
    """The deadline [s] on the compiled loop's clock ``max_time_ms`` from now (None, or a
    platform without CLOCK_MONOTONIC: inf, no bound)."""
    if max_time_ms is None or not HAS_CLOCK:
        return math.inf
    return monotonic_s() + max_time_ms * 1e-3


class SeededCall(NamedTuple):
    """A fused predict-refine kernel with every argument but the targets, the random seed and
    the deadline bound once (`MLP.bind_seeded`, `ikml.kernels.tree.TreeWalk.bind_seeded`):
    ``call(targets, rng_seed, n_threads, deadline_s) -> (q (B, n), f (3, B), i (2, B),
    success (B,))``, the outputs of `solve_batch`. A one-target call then pays no per-call
    Python beyond its output arrays."""

    kernel: Any  # the compiled range function: (lo, hi, x, *net, targets, *chain, ...)
    net: tuple  # the net's arrays and options, after its input rows x
    chain: tuple  # after the targets: axis, pre, post, limits, refine, retries, fparams
    scene: tuple  # (cgeo, cpairs)
    n: int  # joints
    columns: list | None  # the net's input: these columns of the rows (None: the rows)

    def __call__(self, targets: np.ndarray, rng_seed: int, n_threads: int = 1,
                 deadline_s: float = math.inf) -> tuple:  # fmt: skip
        b = targets.shape[0]
        x = targets if self.columns is None else np.ascontiguousarray(targets[:, self.columns])
        q_out = np.empty((b, self.n))
        f_out = np.empty((3, b))
        i_out = np.empty((2, b), dtype=np.int64)
        success = np.empty(b, dtype=np.bool_)
        args = (x, *self.net, targets, *self.chain, np.uint64(rng_seed), float(deadline_s),
                *self.scene, q_out, f_out, i_out, success)  # fmt: skip
        _run(self.kernel, b, args, n_threads)
        return q_out, f_out, i_out, success


def bind_seeded(
    net, n_use: int, hand_on: int, q_bounds: np.ndarray, rank_weight: float, args: RefineArgs,
    score_offset: int = -1,
) -> SeededCall:
    """A net's hypotheses refined in one compiled call, bound: what predicting the target rows
    (the net's input columns index them) with ``net`` (`ikml.kernels.mlp.MLP`, n_heads * n
    outputs, + n_heads ranking scores from ``score_offset`` on where that is >= 0), clamping
    its first ``n_use`` heads into ``q_bounds`` (2, n) [lo, hi], ranking them (by the net's
    scores, lower first, stable; else `ikml.kernels.chain.rank_candidates` with
    ``rank_weight``; not for n_use = 1) and refining the best ``hand_on`` per target
    (`solve_batch` from those seeds) would give. float64 throughout; no history."""
    a = args
    _check_fparams(a.fparams)
    if score_offset >= 0 and score_offset + n_use > net.n_out:
        raise ValueError(f"score_offset {score_offset} + {n_use} heads is past the net's "
                         f"{net.n_out} outputs")  # fmt: skip
    ints = np.array([a.kind, n_use, hand_on, a.max_iters, a.group, a.group_iters,
                     score_offset], dtype=np.int64)  # fmt: skip
    return SeededCall(
        _seeded_range, (net.spec, net.norm, net.params, ints, q_bounds, float(rank_weight)),
        seeded_chain(a), a.collisions or _NONE, a.limits.shape[0], None,
    )  # fmt: skip


def seeded_chain(a: RefineArgs) -> tuple:
    """The chain arguments of a fused kernel, after its targets."""
    return a.axis_local, a.pre, a.post, a.limits, a.refine, a.retries, a.fparams

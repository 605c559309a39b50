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
not depend on the thread count or the chunking.

This is the same algorithm as the torch path of `ikml.solvers.newton` (the tests hold one to the
other); the torch path stays for CUDA and for differentiable refinement.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ikml.kernels import run_chunks
from ikml.kernels.chain import KIND_POS, KIND_POSE, _axis, chain_frames

__all__ = ["solve_batch"]

_TWO_PI = 2.0 * math.pi
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_STREAM = np.uint64(0xD1B54A32D192ED03)


@njit(cache=True, nogil=True)
def _uniform(state):
    """splitmix64: the next uniform double in [0, 1) of the stream ``state`` (1-element uint64)."""
    z = state[0] + _GOLDEN
    state[0] = z
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True, nogil=True, error_model="numpy")
def _residual(kind, t, zs, ps, tgt, axis_local, w, refine, e, jac):
    """Residual e (m,) and Jacobian rows jac (m, k) of the refined joints at flange pose t.

    Returns (m, position error [m], rotation error [rad]).
    """
    px, py, pz = t[0, 3], t[1, 3], t[2, 3]
    if kind == KIND_POSE:
        e[0] = tgt[3] - px
        e[1] = tgt[7] - py
        e[2] = tgt[11] - pz
    else:
        e[0] = tgt[0] - px
        e[1] = tgt[1] - py
        e[2] = tgt[2] - pz
    err = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    for jj in range(refine.shape[0]):
        j = refine[jj]
        dx, dy, dz = px - ps[j, 0], py - ps[j, 1], pz - ps[j, 2]
        jac[0, jj] = zs[j, 1] * dz - zs[j, 2] * dy
        jac[1, jj] = zs[j, 2] * dx - zs[j, 0] * dz
        jac[2, jj] = zs[j, 0] * dy - zs[j, 1] * dx
    if kind == KIND_POS:
        return 3, err, 0.0
    if kind == KIND_POSE:
        # Siciliano's orientation error ½ Σ_c r_c x r*_c: the rotation vector to first order,
        # smooth everywhere; its rows and the angular Jacobian rows share the weight w, so the
        # step is Gauss-Newton on the weighted residual
        r0 = r1 = r2 = 0.0
        tr = 0.0
        for c in range(3):
            ax, ay, az = t[0, c], t[1, c], t[2, c]
            bx, by, bz = tgt[c], tgt[4 + c], tgt[8 + c]
            r0 += ay * bz - az * by
            r1 += az * bx - ax * bz
            r2 += ax * by - ay * bx
            tr += ax * bx + ay * by + az * bz
        e[3] = 0.5 * w * r0
        e[4] = 0.5 * w * r1
        e[5] = 0.5 * w * r2
        for jj in range(refine.shape[0]):
            j = refine[jj]
            jac[3, jj] = w * zs[j, 0]
            jac[4, jj] = w * zs[j, 1]
            jac[5, jj] = w * zs[j, 2]
        return 6, err, math.acos(min(1.0, max(-1.0, 0.5 * (tr - 1.0))))
    # position + axis: the rotation taking the flange axis a onto the target direction b is
    # angle(a, b) about a x b; only its two components across a can be controlled
    a0, a1, a2 = _axis(t, axis_local)
    b0, b1, b2 = tgt[3], tgt[4], tgt[5]
    c0 = a1 * b2 - a2 * b1
    c1 = a2 * b0 - a0 * b2
    c2 = a0 * b1 - a1 * b0
    sin_ab = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    rot = math.atan2(sin_ab, a0 * b0 + a1 * b1 + a2 * b2)
    # u, v: an orthonormal basis across a
    if abs(a0) < 0.9:
        u0, u1, u2 = 0.0, -a2, a1  # e_x x a
    else:
        u0, u1, u2 = a2, 0.0, -a0  # e_y x a
    nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    u0, u1, u2 = u0 / nu, u1 / nu, u2 / nu
    v0 = a1 * u2 - a2 * u1
    v1 = a2 * u0 - a0 * u2
    v2 = a0 * u1 - a1 * u0
    if sin_ab > 1e-12:
        f = rot / sin_ab
        e[3] = w * f * (u0 * c0 + u1 * c1 + u2 * c2)
        e[4] = w * f * (v0 * c0 + v1 * c1 + v2 * c2)
    elif rot > 1.0:  # antiparallel: any axis across a turns it by π
        e[3] = w * math.pi
        e[4] = 0.0
    else:
        e[3] = 0.0
        e[4] = 0.0
    for jj in range(refine.shape[0]):
        j = refine[jj]
        jac[3, jj] = w * (u0 * zs[j, 0] + u1 * zs[j, 1] + u2 * zs[j, 2])
        jac[4, jj] = w * (v0 * zs[j, 0] + v1 * zs[j, 1] + v2 * zs[j, 2])
    return 5, err, rot


@njit(cache=True, nogil=True, error_model="numpy")
def _step(m, k, e, jac, lam, eps_floor, max_step, a, y, dq):
    """dq (k,) = Jᵀ (J Jᵀ + λ' I)⁻¹ e; False (and dq untouched) if the system breaks down.

    m = 3 (position) by the adjugate of the 3x3 matrix, no square root; larger m by Cholesky.
    """
    tr = 0.0
    for i in range(m):
        for j in range(i + 1):
            s = 0.0
            for c in range(k):
                s += jac[i, c] * jac[j, c]
            a[i, j] = s
        tr += a[i, i]
    damp = lam + eps_floor * tr
    for i in range(m):
        a[i, i] += damp
    if m == 3:
        a00, a01, a02, a11, a12, a22 = a[0, 0], a[1, 0], a[2, 0], a[1, 1], a[2, 1], a[2, 2]
        c00 = a11 * a22 - a12 * a12
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        c11 = a00 * a22 - a02 * a02
        c12 = a01 * a02 - a00 * a12
        c22 = a00 * a11 - a01 * a01
        det = a00 * c00 + a01 * c01 + a02 * c02
        if not det > 0.0:
            return False
        inv = 1.0 / det
        y[0] = (c00 * e[0] + c01 * e[1] + c02 * e[2]) * inv
        y[1] = (c01 * e[0] + c11 * e[1] + c12 * e[2]) * inv
        y[2] = (c02 * e[0] + c12 * e[1] + c22 * e[2]) * inv
        return _push_through(m, k, jac, y, max_step, dq)
    for j in range(m):  # Cholesky, lower triangle in place
        s = a[j, j]
        for c in range(j):
            s -= a[j, c] * a[j, c]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        a[j, j] = d
        for i in range(j + 1, m):
            s = a[i, j]
            for c in range(j):
                s -= a[i, c] * a[j, c]
            a[i, j] = s / d
    for i in range(m):
        s = e[i]
        for c in range(i):
            s -= a[i, c] * y[c]
        y[i] = s / a[i, i]
    for i in range(m - 1, -1, -1):
        s = y[i]
        for c in range(i + 1, m):
            s -= a[c, i] * y[c]
        y[i] = s / a[i, i]
    return _push_through(m, k, jac, y, max_step, dq)


@njit(cache=True, nogil=True, error_model="numpy")
def _push_through(m, k, jac, y, max_step, dq):
    """dq = Jᵀ y, its norm capped at max_step (> 0)."""
    norm2 = 0.0
    for c in range(k):
        s = 0.0
        for i in range(m):
            s += jac[i, c] * y[i]
        dq[c] = s
        norm2 += s * s
    if max_step > 0.0 and norm2 > max_step * max_step:
        f = max_step / math.sqrt(norm2)
        for c in range(k):
            dq[c] *= f
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _wrap(x, lo, hi):
    """The 2π-equivalent of x inside [lo, hi] when one exists, else x clamped."""
    if lo <= x <= hi:
        return x
    wrapped = lo + (x - lo) - _TWO_PI * math.floor((x - lo) / _TWO_PI)
    if wrapped <= hi:
        return wrapped
    return min(max(x, lo), hi)


@njit(cache=True, nogil=True, error_model="numpy")
def _solve_range(
    lo_b, hi_b, kind, targets, axis_local, seeds, n_draw, pre, post, limits, refine,
    max_iters, retries, fparams, rng_seed, index_offset,
    q_out, f_out, i_out, success_out, hist,
):  # fmt: skip
    """Solve targets lo_b..hi_b-1 into the output arrays (see `solve_batch`): q_out (B, n),
    f_out (2, B) [err_m, rot_rad], i_out (2, B) [steps, evaluations], success_out (B,)."""
    n = post.shape[0]
    k = refine.shape[0]
    s_max = max(seeds.shape[1], n_draw)
    for r in range(retries.shape[0]):
        s_max = max(s_max, retries[r])
    # scratch for the whole range: nothing is allocated per target or per iteration
    dt = q_out.dtype
    work = np.empty((s_max, n), dtype=dt)  # the seeds in flight
    vecs = np.empty((5, max(n, 6)), dtype=dt)
    t = np.empty((3, 4), dtype=dt)
    zs = np.empty((n, 3), dtype=dt)
    ps = np.empty((n, 3), dtype=dt)
    jac = np.empty((6, n), dtype=dt)
    a = np.empty((6, 6), dtype=dt)
    state = np.empty(1, dtype=np.uint64)
    tol_m, rot_tol, w = fparams[0], fparams[1], fparams[2]
    lam0, lam_k, max_step, eps_floor = fparams[3], fparams[4], fparams[5], fparams[6]
    first, best_q, dq, e, y = vecs[0], vecs[1], vecs[2], vecs[3], vecs[4]
    record = hist.shape[0] > 0
    for b in range(lo_b, hi_b):
        tgt = targets[b]
        state[0] = (rng_seed + np.uint64(index_offset + b) * _STREAM) ^ _GOLDEN
        # the best candidate so far: converged beats unconverged, then the lower score
        best_conv = False
        best_score = np.inf
        best_err = np.inf
        best_rot = 0.0
        steps = 0
        evals = 0
        for rnd in range(retries.shape[0] + 1):
            if rnd > 0 and best_conv:
                break
            n_seeds = seeds.shape[1] if rnd == 0 else retries[rnd - 1]
            if rnd == 0 and n_seeds == 0:
                n_seeds = n_draw
            for s in range(n_seeds):
                for j in range(n):
                    if rnd == 0 and seeds.shape[1] > 0:
                        work[s, j] = seeds[b, s, j]
                    elif rnd == 0 or (rnd > 0 and _moves(refine, j)):
                        work[s, j] = limits[j, 0] + _uniform(state) * (limits[j, 1] - limits[j, 0])
                    else:
                        # only the refined joints restart; the others keep the first seed's
                        work[s, j] = first[j]
            if rnd == 0:
                for j in range(n):
                    first[j] = work[0, j]
            for it in range(max_iters + 1):
                any_conv = False
                for s in range(n_seeds):
                    q = work[s]
                    chain_frames(q, pre, post, t, zs, ps)
                    m, err, rot = _residual(kind, t, zs, ps, tgt, axis_local, w, refine, e, jac)
                    conv = err < tol_m and (kind == KIND_POS or rot < rot_tol)
                    score = err + w * rot
                    if (conv and not best_conv) or (conv == best_conv and score < best_score):
                        best_conv, best_score, best_err, best_rot = conv, score, err, rot
                        for j in range(n):
                            best_q[j] = q[j]
                    if conv:
                        any_conv = True
                    elif it < max_iters:
                        # a step from seed s is never evaluated if another seed converged now
                        e2 = 0.0
                        for i in range(m):
                            e2 += e[i] * e[i]
                        lam = lam0 + lam_k * 0.5 * e2
                        if _step(m, k, e, jac, lam, eps_floor, max_step, a, y, dq):
                            for jj in range(k):
                                j = refine[jj]
                                q[j] = _wrap(q[j] + dq[jj], limits[j, 0], limits[j, 1])
                if record:
                    hist[evals, b] = best_err
                evals += 1
                if any_conv or it == max_iters:
                    break
                steps += 1
        inside = True
        for j in range(n):
            q_out[b, j] = best_q[j]
            inside = inside and limits[j, 0] - 1e-9 <= best_q[j] <= limits[j, 1] + 1e-9
        f_out[0, b] = best_err
        f_out[1, b] = best_rot
        i_out[0, b] = steps
        i_out[1, b] = evals
        success_out[b] = best_conv and inside
        if record:
            for ev in range(evals, hist.shape[0]):
                hist[ev, b] = best_err


@njit(cache=True, nogil=True)
def _moves(refine, j):
    for jj in range(refine.shape[0]):
        if refine[jj] == j:
            return True
    return False


# (0, 0): nothing is recorded into them, so one pair serves every call
_NO_HISTORY = (np.empty((0, 0), dtype=np.float64), np.empty((0, 0), dtype=np.float32))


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
) -> dict[str, np.ndarray]:
    """Refine a batch of B targets in compiled code.

    Args:
        kind: target kind (`ikml.kernels.chain.KIND_POS` / ``KIND_POSE`` / ``KIND_AXIS``).
        targets: (B, 3), (B, 12) or (B, 6) as ``kind`` says, in the working dtype.
        axis_local: (3,) the flange axis of axis targets.
        seeds: (B, S, n) [rad] starting points, or (B, 0, n) to draw ``n_draw`` uniform seeds.
        pre, post, limits: the chain (3, 4), (n, 3, 4) and the joint limits (n, 2) [rad].
        refine: (k,) int64 indices of the joints that move.
        max_iters: steps per round; retries: (R,) int64 seeds per restart round.
        fparams: [tol_m, rot_tol_rad, rot_weight, λ₀, k, max_step_rad (<= 0: none), ε floor].
        rng_seed: the call's seed (uint64 range); target b draws from stream (seed, offset + b).
        history: record the best position error after every evaluation.
        n_threads: 1 = serial in the calling thread; more = chunks on a thread pool.

    Returns:
        q (B, n), err_m (B,), rot_rad (B,), success (B,) (converged and within the limits),
        iterations (B,) steps taken, evaluations (B,), and history (T, B) [m] (T = the most
        evaluations of any target) or None.
    """
    b = targets.shape[0]
    dt = targets.dtype
    q_out = np.empty((b, post.shape[0]), dtype=dt)
    f_out = np.empty((2, b), dtype=dt)
    i_out = np.empty((2, b), dtype=np.int64)
    success = np.empty(b, dtype=np.bool_)
    if history:
        hist = np.empty(((max_iters + 1) * (1 + retries.shape[0]), b), dtype=dt)
    else:
        hist = _NO_HISTORY[0] if dt == np.float64 else _NO_HISTORY[1]
    args = (
        kind, targets, axis_local, seeds, n_draw, pre, post, limits, refine, max_iters, retries,
        fparams, np.uint64(rng_seed), index_offset, q_out, f_out, i_out, success, hist,
    )  # fmt: skip
    if n_threads <= 1:
        _solve_range(0, b, *args)
    else:
        run_chunks(lambda lo, hi: _solve_range(lo, hi, *args), b, n_threads)
    return {
        "q": q_out,
        "err_m": f_out[0],
        "rot_rad": f_out[1],
        "success": success,
        "iterations": i_out[0],
        "evaluations": i_out[1],
        "history": hist[: int(i_out[1].max())] if history and b else None,
    }

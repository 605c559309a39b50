"""Compiled forward kinematics of the robot's chain ``T(q) = P_0 · Π_i Rz(q_i) · P_i`` (numba).

The chain arrives as two arrays (`ikml.robot.Robot.kernel_chain`): ``pre (3, 4)`` = P_0 and
``post (n, 3, 4)`` = P_1..P_n, the top three rows of each affine transform. Every function works on
one joint vector at a time with caller-owned scratch, so the solver loops allocate nothing.

Target kinds (the ``kind`` argument; `ikml.types.IKProblem` documents them):
``0`` position (3,) [m]; ``1`` pose, (3, 4) [R | p] flattened to (12,); ``2`` position + tool
axis direction (6,): [p, a] with ``a`` the unit direction the flange axis ``axis_local`` must take.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ikml.kernels import run_chunks

__all__ = [
    "KIND_AXIS",
    "KIND_POS",
    "KIND_POSE",
    "chain_frames",
    "chain_pose",
    "check_rows",
    "clamp_checked",
    "position_error_m",
    "score_rows",
]

KIND_POS, KIND_POSE, KIND_AXIS = 0, 1, 2


# fdlibm's kernel polynomials (|r| <= π/4, error < 2^-58) and Cody-Waite constants for π/2
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
_PIO2_HI, _PIO2_LO = 1.57079632673412561417e00, 6.07710050650619224932e-11
_TWO_OVER_PI = 6.36619772367581382433e-01


@njit(cache=True, nogil=True, error_model="numpy")
def sincos(x):
    """(sin x, cos x) within 1 ulp for joint angles (|x| up to ~1e5 rad), in one pass.

    Two libm calls cost ~24 ns a joint, ~40 % of a Newton iteration; this reduces x by π/2
    (two-part constant: k·π/2 is exact for the k of any joint angle) and evaluates both
    polynomials on the remainder, ~10 ns, with the quadrant chosen by selects (no branches).
    """
    k = math.floor(x * _TWO_OVER_PI + 0.5)
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    z = r * r
    s = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    c = 1.0 - 0.5 * z + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))
    quadrant = int(k)
    odd = quadrant & 1
    s2 = c if odd else s
    c2 = s if odd else c
    s2 = -s2 if quadrant & 2 else s2
    c2 = -c2 if (quadrant + 1) & 2 else c2
    return s2, c2


@njit(cache=True, nogil=True)
def _mul_joint(t, p, c, s):
    """t <- t · Rz(q) · P for one joint; each row of t transforms independently (affine P)."""
    for r in range(3):
        x = t[r, 0]
        y = t[r, 1]
        z = t[r, 2]
        # columns of t · Rz(q): x' = c x + s y, y' = c y - s x
        x2 = c * x + s * y
        y2 = c * y - s * x
        t[r, 0] = x2 * p[0, 0] + y2 * p[1, 0] + z * p[2, 0]
        t[r, 1] = x2 * p[0, 1] + y2 * p[1, 1] + z * p[2, 1]
        t[r, 2] = x2 * p[0, 2] + y2 * p[1, 2] + z * p[2, 2]
        t[r, 3] = x2 * p[0, 3] + y2 * p[1, 3] + z * p[2, 3] + t[r, 3]


@njit(cache=True, nogil=True)
def chain_frames(q, pre, post, t, zs, ps):
    """FK plus the joint frames the geometric Jacobian needs.

    Args:
        q: (n,) [rad].
        pre, post: the chain, (3, 4) and (n, 3, 4).
        t: (3, 4) out: the flange pose [R | p] [m].
        zs, ps: (n, 3) out: joint i's axis and origin in the base frame (its Jacobian column is
            [z_i x (p - p_i); z_i]).
    """
    for r in range(3):
        for c in range(4):
            t[r, c] = pre[r, c]
    for i in range(q.shape[0]):
        for r in range(3):
            zs[i, r] = t[r, 2]
            ps[i, r] = t[r, 3]
        sin_q, cos_q = sincos(q[i])
        _mul_joint(t, post[i], cos_q, sin_q)


@njit(cache=True, nogil=True)
def chain_pose(q, pre, post, t):
    """FK only: q (n,) [rad] -> t (3, 4) [R | p] [m] (written in place)."""
    for r in range(3):
        for c in range(4):
            t[r, c] = pre[r, c]
    for i in range(q.shape[0]):
        sin_q, cos_q = sincos(q[i])
        _mul_joint(t, post[i], cos_q, sin_q)


@njit(cache=True, nogil=True)
def target_errors(kind, t, tgt, axis_local):
    """Position error [m] and rotation error [rad] of flange pose t (3, 4) against one target.

    The rotation error is the geodesic angle (pose) or the angle between the flange axis and the
    target direction (axis); 0 for position targets.
    """
    e0 = tgt[0] - t[0, 3] if kind != KIND_POSE else tgt[3] - t[0, 3]
    e1 = tgt[1] - t[1, 3] if kind != KIND_POSE else tgt[7] - t[1, 3]
    e2 = tgt[2] - t[2, 3] if kind != KIND_POSE else tgt[11] - t[2, 3]
    err = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    rot = 0.0
    if kind == KIND_POSE:
        tr = 0.0
        for r in range(3):
            for c in range(3):
                tr += tgt[4 * r + c] * t[r, c]
        rot = math.acos(min(1.0, max(-1.0, 0.5 * (tr - 1.0))))
    elif kind == KIND_AXIS:
        a0, a1, a2 = _axis(t, axis_local)
        c0 = a1 * tgt[5] - a2 * tgt[4]
        c1 = a2 * tgt[3] - a0 * tgt[5]
        c2 = a0 * tgt[4] - a1 * tgt[3]
        rot = math.atan2(
            math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), a0 * tgt[3] + a1 * tgt[4] + a2 * tgt[5]
        )
    return err, rot


@njit(cache=True, nogil=True)
def _axis(t, axis_local):
    """The flange axis ``R · axis_local`` in the base frame."""
    a0 = t[0, 0] * axis_local[0] + t[0, 1] * axis_local[1] + t[0, 2] * axis_local[2]
    a1 = t[1, 0] * axis_local[0] + t[1, 1] * axis_local[1] + t[1, 2] * axis_local[2]
    a2 = t[2, 0] * axis_local[0] + t[2, 1] * axis_local[1] + t[2, 2] * axis_local[2]
    return a0, a1, a2


@njit(cache=True, nogil=True)
def position_error_m(q, target, pre, post):
    """The flange-position error [m] of one joint vector q (n,) against target (3,) [m]: the
    objective of the one-target-at-a-time minimisers (scipy), a microsecond per call."""
    t = np.empty((3, 4), dtype=q.dtype)
    chain_pose(q, pre, post, t)
    e0, e1, e2 = target[0] - t[0, 3], target[1] - t[1, 3], target[2] - t[2, 3]
    return math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


@njit(cache=True, nogil=True)
def _score_range(lo, hi, kind, q, targets, axis_local, pre, post, err_m, rot_rad):
    t = np.empty((3, 4), dtype=q.dtype)
    for i in range(lo, hi):
        chain_pose(q[i], pre, post, t)
        err_m[i], rot_rad[i] = target_errors(kind, t, targets[i], axis_local)


@njit(cache=True, nogil=True)
def _check_range(
    lo, hi, kind, q, targets, axis_local, pre, post, limits, tol_m, rot_tol, err_m, rot_rad, ok
):
    """`_score_range` plus each row's success: converged (tol_m, rot_tol [rad]) and inside the
    limits (with 1e-9 rad of slack)."""
    _score_range(lo, hi, kind, q, targets, axis_local, pre, post, err_m, rot_rad)
    for i in range(lo, hi):
        good = err_m[i] < tol_m and (kind == KIND_POS or rot_rad[i] < rot_tol)
        for j in range(q.shape[1]):
            good = good and limits[j, 0] - 1e-9 <= q[i, j] <= limits[j, 1] + 1e-9
        ok[i] = good


def check_rows(kind, q, targets, axis_local, pre, post, limits, tol_m, rot_tol, n_threads: int = 1):
    """`score_rows` and the success of every row: err_m (N,), rot_rad (N,), success (N,)."""
    n_rows = q.shape[0]
    err_m = np.empty(n_rows, dtype=q.dtype)
    rot_rad = np.zeros(n_rows, dtype=q.dtype)
    ok = np.empty(n_rows, dtype=np.bool_)
    args = (kind, q, targets, axis_local, pre, post, limits, tol_m, rot_tol, err_m, rot_rad, ok)
    if n_threads <= 1:
        _check_range(0, n_rows, *args)
    else:
        run_chunks(lambda lo, hi: _check_range(lo, hi, *args), n_rows, n_threads)
    return err_m, rot_rad, ok


def score_rows(kind, q, targets, axis_local, pre, post, n_threads: int = 1):
    """Errors of N joint vectors against N targets, (N,) [m] and (N,) [rad].

    Args:
        kind: the target kind (`KIND_POS`, `KIND_POSE`, `KIND_AXIS`).
        q: (N, n) [rad]; targets: (N, 3), (N, 12) or (N, 6) as ``kind`` says.
        n_threads: 1 runs serially in the calling thread; more splits the rows into chunks.
    """
    n_rows = q.shape[0]
    err_m = np.empty(n_rows, dtype=q.dtype)
    rot_rad = np.zeros(n_rows, dtype=q.dtype)
    if n_threads <= 1:
        _score_range(0, n_rows, kind, q, targets, axis_local, pre, post, err_m, rot_rad)
        return err_m, rot_rad
    run_chunks(
        lambda lo, hi: _score_range(
            lo, hi, kind, q, targets, axis_local, pre, post, err_m, rot_rad
        ),
        n_rows,
        n_threads,
    )
    return err_m, rot_rad


@njit(cache=True, nogil=True)
def _clamp_checked(q, lo_tol, hi_tol, lo, hi, out):
    """out = q clamped into [lo, hi]; returns -1 if every row is finite and inside
    [lo_tol, hi_tol], else the first offending row (NaN is never inside)."""
    bad = -1
    for i in range(q.shape[0]):
        for j in range(q.shape[1]):
            x = q[i, j]
            if bad < 0 and not (lo_tol[j] <= x <= hi_tol[j]):
                bad = i
            out[i, j] = min(max(x, lo[j]), hi[j])
    return bad


def clamp_checked(q, lo_tol, hi_tol, lo, hi):
    """Joint vectors q (N, n) clamped into [lo, hi] (n,), and the first row outside
    [lo_tol, hi_tol] or non-finite (-1: none): the seed check of every solver, in one call."""
    out = np.empty_like(q)
    return out, _clamp_checked(q, lo_tol, hi_tol, lo, hi, out)

"""Compiled forward kinematics of the robot's chain ``T(q) = P_0 · Π_i J_i(q_i) · P_i`` (numba).

The chain arrives as arrays (`ikml.robot.Robot.kernel_chain`): ``pre (3, 4)`` = P_0's top rows,
``post (m, 4, 4)``: per physical joint i, rows 0-2 the top rows of P_i and row 3 the joint's
descriptor ``[kind, variable, multiplier, offset]`` (J_i is Rz for kind 0, revolute, and Tz for
kind 1, prismatic, of the value ``multiplier · q[variable] + offset``: mimic joints follow their
variable), and ``limits (n, 3)`` ``[lower, upper, period]`` per variable (period 2π for angles, 0
for lengths). Every function works on one joint vector q (n,) at a time with caller-owned
scratch, so the solver loops allocate nothing.

Target kinds (the ``kind`` argument; `ikml.problem.IKProblem` documents them):
``0`` position (3,) [m]; ``1`` pose, (3, 4) [R | p] flattened to (12,); ``2`` position + tool
axis direction (6,): [p, a] with ``a`` the unit direction the flange axis ``axis_local`` must take.

The Newton loop over this chain (`_solve_range`, called through `ikml.kernels.newton.solve_batch`)
is compiled here too: numba's disk cache invalidates a function's compiled code only when the
file that defines it changes, so a cached function that calls compiled code from another file
would keep running that file's old code after an edit or a ``git pull``. Compiled code that calls
compiled code therefore lives in one file (`tests/test_kernel.py` checks the rule).
"""

from __future__ import annotations

import math
import time

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from ikml.kernels import run_chunks
from ikml.kernels.codes import KIND_AXIS, KIND_POS, KIND_POSE
from ikml.kernels.codes import RIGID_TO_ROUNDING as _RIGID_TO_ROUNDING

__all__ = [
    "HAS_CLOCK",
    "KIND_AXIS",
    "KIND_POS",
    "KIND_POSE",
    "chain_frames",
    "chain_pose",
    "check_rows",
    "clamp_checked",
    "collision_rows",
    "min_distances",
    "monotonic_s",
    "nearest_rotations",
    "no_collisions",
    "pose_rows_check",
    "position_error_m",
    "score_rows",
]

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
def _mul_slide(t, p, d):
    """t <- t · Tz(d) · P for one prismatic joint: the origin moves d along t's z column."""
    for r in range(3):
        x = t[r, 0]
        y = t[r, 1]
        z = t[r, 2]
        o = t[r, 3] + d * z
        t[r, 0] = x * p[0, 0] + y * p[1, 0] + z * p[2, 0]
        t[r, 1] = x * p[0, 1] + y * p[1, 1] + z * p[2, 1]
        t[r, 2] = x * p[0, 2] + y * p[1, 2] + z * p[2, 2]
        t[r, 3] = x * p[0, 3] + y * p[1, 3] + z * p[2, 3] + o


@njit(cache=True, nogil=True)
def _joint_value(q, p):
    """The physical joint's value (its descriptor row p[3]: kind, variable, multiplier, offset):
    q[variable] itself for a joint of its own (no rounding), else multiplier · q + offset."""
    v = q[int(p[3, 1])]
    if p[3, 2] != 1.0 or p[3, 3] != 0.0:
        v = p[3, 2] * v + p[3, 3]
    return v


@njit(cache=True, nogil=True)
def chain_frames(q, pre, post, t, zs, ps):
    """FK plus the Jacobian columns of the variables.

    Args:
        q: (n,) [rad | m].
        pre, post: the chain, (3, 4) and (m, 4, 4).
        t: (3, 4) out: the flange pose [R | p] [m].
        zs, ps: (n, 3) out: the column of variable j is [zs_j x p - ps_j; zs_j] at flange
            position p: a revolute joint on axis z through o adds (z, z x o), a prismatic one
            (0, -z), each times its multiplier (mimic joints add into their variable's).
    """
    chain_frames_all(q, pre, post, t, zs, ps, np.empty((0, 3, 4), dtype=t.dtype))


@njit(cache=True, nogil=True)
def chain_frames_all(q, pre, post, t, zs, ps, fr):
    """`chain_frames`, keeping every compiled frame when fr is (m + 1, 3, 4) (none when it is
    (0, 3, 4)): fr[k] the pose after k physical joints (fr[0] = P_0, fr[m] = the flange);
    physical joint i moves along fr[i]'s z axis through its origin."""
    keep = fr.shape[0] > 0
    for j in range(zs.shape[0]):
        for r in range(3):
            zs[j, r] = 0.0
            ps[j, r] = 0.0
    for r in range(3):
        for c in range(4):
            t[r, c] = pre[r, c]
    for i in range(post.shape[0]):
        if keep:
            for r in range(3):
                for c in range(4):
                    fr[i, r, c] = t[r, c]
        p = post[i]
        j = int(p[3, 1])
        m = p[3, 2]
        v = _joint_value(q, p)
        z0, z1, z2 = t[0, 2], t[1, 2], t[2, 2]
        if p[3, 0] == 0.0:
            o0, o1, o2 = t[0, 3], t[1, 3], t[2, 3]
            zs[j, 0] += m * z0
            zs[j, 1] += m * z1
            zs[j, 2] += m * z2
            ps[j, 0] += m * (z1 * o2 - z2 * o1)
            ps[j, 1] += m * (z2 * o0 - z0 * o2)
            ps[j, 2] += m * (z0 * o1 - z1 * o0)
            sin_q, cos_q = sincos(v)
            _mul_joint(t, p, cos_q, sin_q)
        else:
            ps[j, 0] -= m * z0
            ps[j, 1] -= m * z1
            ps[j, 2] -= m * z2
            _mul_slide(t, p, v)
    if keep:
        for r in range(3):
            for c in range(4):
                fr[post.shape[0], r, c] = t[r, c]


@njit(cache=True, nogil=True)
def chain_pose(q, pre, post, t):
    """FK only: q (n,) [rad | m] -> t (3, 4) [R | p] [m] (written in place)."""
    for r in range(3):
        for c in range(4):
            t[r, c] = pre[r, c]
    for i in range(post.shape[0]):
        p = post[i]
        v = _joint_value(q, p)
        if p[3, 0] == 0.0:
            sin_q, cos_q = sincos(v)
            _mul_joint(t, p, cos_q, sin_q)
        else:
            _mul_slide(t, p, v)


@njit(cache=True, nogil=True)
def target_errors(kind, t, tgt, axis_local):
    """Position error [m] and rotation error [rad] of flange pose t (3, 4) against one target.

    The rotation error is the geodesic angle (pose) or the angle between the flange axis and the
    target direction (axis; inf for a zero or non-finite direction, which nothing meets); 0 for
    position targets.
    """
    e0 = tgt[0] - t[0, 3] if kind != KIND_POSE else tgt[3] - t[0, 3]
    e1 = tgt[1] - t[1, 3] if kind != KIND_POSE else tgt[7] - t[1, 3]
    e2 = tgt[2] - t[2, 3] if kind != KIND_POSE else tgt[11] - t[2, 3]
    err = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    rot = 0.0
    if kind == KIND_POSE:
        r0, r1, r2, tr = _rotation_gap(t, tgt)
        rot = _angle_of(r0, r1, r2, tr)
    elif kind == KIND_AXIS:
        a0, a1, a2 = _axis(t, axis_local)
        c0 = a1 * tgt[5] - a2 * tgt[4]
        c1 = a2 * tgt[3] - a0 * tgt[5]
        c2 = a0 * tgt[4] - a1 * tgt[3]
        rot = math.atan2(
            math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), a0 * tgt[3] + a1 * tgt[4] + a2 * tgt[5]
        )
        if not _direction_ok(tgt):
            rot = np.inf
    return err, rot


@njit(cache=True, nogil=True)
def _rotation_gap(t, tgt):
    """(r0, r1, r2, tr) of flange rotation R = t[:, :3] against target rotation R_t (the 3x3
    block of a (12,) pose target): r = Σ_c R[:, c] x R_t[:, c] = vee(R_t Rᵀ - R R_tᵀ), whose norm
    is 2 sin θ, and tr = tr(R_tᵀ R) = 1 + 2 cos θ, θ the angle between the two."""
    r0 = r1 = r2 = 0.0
    tr = 0.0
    for c in range(3):
        ax, ay, az = t[0, c], t[1, c], t[2, c]
        bx, by, bz = tgt[c], tgt[4 + c], tgt[8 + c]
        r0 += ay * bz - az * by
        r1 += az * bx - ax * bz
        r2 += ax * by - ay * bx
        tr += ax * bx + ay * by + az * bz
    return r0, r1, r2, tr


@njit(cache=True, nogil=True)
def _angle_of(r0, r1, r2, tr):
    """θ from `_rotation_gap`'s terms, atan2(2 sin θ, 2 cos θ): accurate at every angle, where
    acos((tr - 1) / 2) loses everything below ~1e-8 rad (cos θ rounds to 1) and has a floor
    near 1e-4 rad on rotations rigid only to float32 precision."""
    return math.atan2(math.sqrt(r0 * r0 + r1 * r1 + r2 * r2), tr - 1.0)


@njit(cache=True, nogil=True)
def _direction_ok(tgt):
    """Whether an axis target's direction tgt[3:6] is usable: not zero, finite (`IKProblem`
    normalises it; a zero one would make every angle 0 and pass)."""
    n2 = tgt[3] * tgt[3] + tgt[4] * tgt[4] + tgt[5] * tgt[5]
    return 0.0 < n2 < np.inf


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


# ------------------------------------------------------------------ the clock of max_time_ms
# POSIX clock_gettime's CLOCK_MONOTONIC, the clock `monotonic_s` reads on the host side too;
# None where there is none (Windows): the compiled clock then reads 0, and `HAS_CLOCK` tells
# the callers to set no deadline
_CLOCK_ID = getattr(time, "CLOCK_MONOTONIC", None)
HAS_CLOCK = _CLOCK_ID is not None


def monotonic_s() -> float:
    """The host side of the compiled loop's clock [s] (deadlines are on this clock)."""
    return time.clock_gettime(_CLOCK_ID) if _CLOCK_ID is not None else 0.0


@intrinsic
def _clock_s(typingctx):
    """CLOCK_MONOTONIC [s] from compiled code: one vDSO call, ~25 ns. The symbol is resolved by
    name when the code is linked, so the function caches on disk like any other (a ctypes
    function pointer would bake an address into the cache)."""

    def codegen(context, builder, signature, args):
        dbl = ir.DoubleType()
        if _CLOCK_ID is None:
            return ir.Constant(dbl, 0.0)
        i32, i64 = ir.IntType(32), ir.IntType(64)
        ts = cgutils.alloca_once(builder, ir.ArrayType(i64, 2))  # struct timespec (64-bit)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(i32, [i32, ts.type]), "clock_gettime"
        )
        builder.call(fn, [ir.Constant(i32, _CLOCK_ID), ts])
        zero, one = ir.Constant(i32, 0), ir.Constant(i32, 1)
        sec = builder.sitofp(builder.load(builder.gep(ts, [zero, zero])), dbl)
        nsec = builder.sitofp(builder.load(builder.gep(ts, [zero, one])), dbl)
        return builder.fadd(sec, builder.fmul(nsec, ir.Constant(dbl, 1e-9)))

    return types.float64(), codegen


# seed evaluations between two clock reads under a deadline: ~0.3-3 µs each, so the loop looks
# at the clock every few µs and pays ~1 % for it
_CLOCK_EVERY = 8


# ------------------------------------------------------------------ the Newton loop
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
        # [zs x p - ps] (`chain_frames`): z x (p - o) for one revolute joint
        jac[0, jj] = zs[j, 1] * pz - zs[j, 2] * py - ps[j, 0]
        jac[1, jj] = zs[j, 2] * px - zs[j, 0] * pz - ps[j, 1]
        jac[2, jj] = zs[j, 0] * py - zs[j, 1] * px - ps[j, 2]
    if kind == KIND_POS:
        return 3, err, 0.0
    if kind == KIND_POSE:
        # Siciliano's orientation error ½ Σ_c r_c x r*_c: the rotation vector to first order,
        # smooth everywhere; its rows and the angular Jacobian rows share the weight w, so the
        # step is Gauss-Newton on the weighted residual
        r0, r1, r2, tr = _rotation_gap(t, tgt)
        e[3] = 0.5 * w * r0
        e[4] = 0.5 * w * r1
        e[5] = 0.5 * w * r2
        for jj in range(refine.shape[0]):
            j = refine[jj]
            jac[3, jj] = w * zs[j, 0]
            jac[4, jj] = w * zs[j, 1]
            jac[5, jj] = w * zs[j, 2]
        return 6, err, _angle_of(r0, r1, r2, tr)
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
    if not _direction_ok(tgt):
        # no direction to meet: never converged, and no step towards it
        e[3] = 0.0
        e[4] = 0.0
        rot = np.inf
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
    if not _cholesky_solve(a, m, e, y):
        return False
    return _push_through(m, k, jac, y, max_step, dq)


@njit(cache=True, nogil=True, error_model="numpy")
def _cholesky_solve(a, m, b, x):
    """x (m,) = A⁻¹ b for the symmetric positive definite A whose lower triangle is a's first
    m rows, factored in place (x may be b itself); False if A is not positive definite."""
    for j in range(m):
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
        s = b[i]
        for c in range(i):
            s -= a[i, c] * x[c]
        x[i] = s / a[i, i]
    for i in range(m - 1, -1, -1):
        s = x[i]
        for c in range(i + 1, m):
            s -= a[c, i] * x[c]
        x[i] = s / a[i, i]
    return True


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
def _wrap(x, lo, hi, period):
    """The equivalent of x modulo ``period`` (2π; 0: none, a length) inside [lo, hi] when one
    exists, else x clamped."""
    if lo <= x <= hi:
        return x
    if period > 0.0:
        wrapped = lo + (x - lo) - period * math.floor((x - lo) / period)
        if wrapped <= hi:
            return wrapped
    return min(max(x, lo), hi)


# ------------------------------------------------------------------ collisions
# The scene arrives as one float64 array ``cgeo (R, 20)`` (`ikml.collision.pack`): row 0 the
# header [S, NB, K, margin_m, activation_m, weight, gate_m] (gate_m: the flange position error
# below which a candidate's collisions are evaluated; <= 0: always), then S sphere rows
# [frame, x, y, z, r] (centres in the compiled frame ``frame``: the chain's pose after that
# many physical joints), NB body rows [frame, bx, by, bz, br, first sphere, end sphere,
# world_exempt] (bx.. a bounding sphere of the body's spheres, for the broad phase), and K
# obstacle rows (`ikml.collision.world` documents their layout); ``cpairs (P, 2)`` int64 the
# body pairs checked against each other. Distances are raw signed distances [m]; a
# configuration is collision-free when every one is >= margin, and the hinge rows of the LM
# push each to margin + activation.
_WORLD_SPHERE, _WORLD_BOX, _WORLD_CAPSULE = 0, 1, 2
_PUSH_M = 1e-3  # how far past the margin a hinge row pushes [m]
CGEO_ROW = 20


def no_collisions() -> tuple[np.ndarray, np.ndarray]:
    """The (cgeo, cpairs) of a call without collision checks."""
    return np.zeros((1, CGEO_ROW)), np.zeros((0, 2), dtype=np.int64)


@njit(cache=True, nogil=True, error_model="numpy")
def _obstacle_distance(g, o, x, y, z):
    """Signed distance [m] of point (x, y, z) to the surface of obstacle row o of g (negative
    inside) and its unit gradient (gx, gy, gz)."""
    kind = int(g[o, 0])
    if kind == _WORLD_SPHERE:
        dx, dy, dz = x - g[o, 5], y - g[o, 6], z - g[o, 7]
        nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if nrm > 0.0:
            return nrm - g[o, 8], dx / nrm, dy / nrm, dz / nrm
        return nrm - g[o, 8], 0.0, 0.0, 1.0
    if kind == _WORLD_BOX:
        dx, dy, dz = x - g[o, 5], y - g[o, 6], z - g[o, 7]
        # local = Rᵀ (p - c): row-major R in columns 11..19
        lx = g[o, 11] * dx + g[o, 14] * dy + g[o, 17] * dz
        ly = g[o, 12] * dx + g[o, 15] * dy + g[o, 18] * dz
        lz = g[o, 13] * dx + g[o, 16] * dy + g[o, 19] * dz
        qx, qy, qz = abs(lx) - g[o, 8], abs(ly) - g[o, 9], abs(lz) - g[o, 10]
        sx = 1.0 if lx >= 0.0 else -1.0
        sy = 1.0 if ly >= 0.0 else -1.0
        sz = 1.0 if lz >= 0.0 else -1.0
        ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
        out = math.sqrt(ox * ox + oy * oy + oz * oz)
        if out > 0.0:
            gx, gy, gz = sx * ox / out, sy * oy / out, sz * oz / out
            d = out
        elif qx >= qy and qx >= qz:  # inside: the nearest face's normal
            gx, gy, gz, d = sx, 0.0, 0.0, qx
        elif qy >= qz:
            gx, gy, gz, d = 0.0, sy, 0.0, qy
        else:
            gx, gy, gz, d = 0.0, 0.0, sz, qz
        return (
            d,
            g[o, 11] * gx + g[o, 12] * gy + g[o, 13] * gz,
            g[o, 14] * gx + g[o, 15] * gy + g[o, 16] * gz,
            g[o, 17] * gx + g[o, 18] * gy + g[o, 19] * gz,
        )
    # capsule: the segment a-b
    ax, ay, az = g[o, 5], g[o, 6], g[o, 7]
    abx, aby, abz = g[o, 8] - ax, g[o, 9] - ay, g[o, 10] - az
    apx, apy, apz = x - ax, y - ay, z - az
    den = abx * abx + aby * aby + abz * abz
    u = 0.0 if den <= 0.0 else (apx * abx + apy * aby + apz * abz) / den
    u = min(max(u, 0.0), 1.0)
    dx, dy, dz = apx - u * abx, apy - u * aby, apz - u * abz
    nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
    if nrm > 0.0:
        return nrm - g[o, 11], dx / nrm, dy / nrm, dz / nrm
    return nrm - g[o, 11], 0.0, 0.0, 1.0


@njit(cache=True, nogil=True)
def _point_gradient(fr, post, k, cx, cy, cz, nx, ny, nz, sign, gvar):
    """gvar (n,) += sign · nᵀ ∂c/∂q for the point c riding on frame k: the joints before it
    move it (revolute: z x (c - o); prismatic: z; mimic ones into their variable)."""
    for i in range(k):
        j = int(post[i, 3, 1])
        z0, z1, z2 = fr[i, 0, 2], fr[i, 1, 2], fr[i, 2, 2]
        if post[i, 3, 0] == 0.0:
            d0, d1, d2 = cx - fr[i, 0, 3], cy - fr[i, 1, 3], cz - fr[i, 2, 3]
            v0 = z1 * d2 - z2 * d1
            v1 = z2 * d0 - z0 * d2
            v2 = z0 * d1 - z1 * d0
        else:
            v0, v1, v2 = z0, z1, z2
        gvar[j] += sign * post[i, 3, 2] * (nx * v0 + ny * v1 + nz * v2)


@njit(cache=True, nogil=True)
def _place(fr, g, row, slot, wsph, stamp, tick):
    """Write into wsph[slot] the base-frame centre of g's sphere or body bound ``row`` (columns
    [frame, x, y, z]), once per evaluation (stamp[slot] == tick)."""
    if stamp[slot] != tick:
        k = int(g[row, 0])
        x, y, z = g[row, 1], g[row, 2], g[row, 3]
        for r in range(3):
            wsph[slot, r] = fr[k, r, 0] * x + fr[k, r, 1] * y + fr[k, r, 2] * z + fr[k, r, 3]
        stamp[slot] = tick


@njit(cache=True, nogil=True)
def _gap(wsph, slot, x, y, z):
    """‖wsph[slot] - (x, y, z)‖."""
    dx, dy, dz = wsph[slot, 0] - x, wsph[slot, 1] - y, wsph[slot, 2] - z
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True, nogil=True, error_model="numpy")
def _collisions(fr, post, g, cpairs, col_of, hc, rc, gvar, wsph, stamp, tick, rows):
    """The collision scene g (cgeo) at the frames fr: returns (min raw distance [m] over the
    pairs within reach, Σ e² of the hinge rows, rows used). With ``rows`` True, every pair
    within the activation distance adds its hinge row e = w max(margin + 1 mm - d, 0),
    g = w ∂d/∂q to
    the normal equations of the refined joints: hc (k, k) += g gᵀ, rc (k,) += g e (col_of (n,)
    maps a variable to its refined column, -1 if fixed). wsph (S + NB, 3) is scratch for the
    spheres and body bounds placed this evaluation, stamp (S + NB,) marks which (== tick).

    The broad phase: a body's bounding sphere against an obstacle's (or the other body's),
    then each sphere against it; only what comes within reach is measured exactly. Without
    rows only the minimum matters, so the reach shrinks to the smallest distance found so far
    (branch and bound: the exact minimum, from few exact distances)."""
    n_s = int(g[0, 0])
    n_b = int(g[0, 1])
    n_w = int(g[0, 2])
    margin, act, w = g[0, 3], g[0, 4], g[0, 5]
    reach = margin + act
    # a row pushes out only below the margin (plus a hair, so an answer does not sit on it);
    # between that and the reach it holds the distance (e = 0: "do not come closer") without
    # pulling the pose away from its target
    push = margin + min(act, _PUSH_M)
    b0 = 1 + n_s
    w0 = 1 + n_s + n_b
    dmin = np.inf
    e2 = 0.0
    used = 0
    lim = reach  # the bound past which nothing is measured (rows: every pair within reach)
    for b in range(n_b if n_w > 0 else 0):
        rb = b0 + b
        if g[rb, 7] != 0.0:
            continue
        kf = int(g[rb, 0])
        _place(fr, g, rb, n_s + b, wsph, stamp, tick)
        for o in range(w0, w0 + n_w):
            if _gap(wsph, n_s + b, g[o, 1], g[o, 2], g[o, 3]) - g[rb, 4] - g[o, 4] > lim:
                continue  # no sphere of the body comes near the obstacle
            for s in range(int(g[rb, 5]), int(g[rb, 6])):
                _place(fr, g, 1 + s, s, wsph, stamp, tick)
                if _gap(wsph, s, g[o, 1], g[o, 2], g[o, 3]) - g[1 + s, 4] - g[o, 4] > lim:
                    continue
                cx, cy, cz = wsph[s, 0], wsph[s, 1], wsph[s, 2]
                d, nx, ny, nz = _obstacle_distance(g, o, cx, cy, cz)
                d -= g[1 + s, 4]
                if d < dmin:
                    dmin = d
                    if not rows:
                        lim = min(reach, dmin)
                if rows and d < reach:
                    e = w * max(push - d, 0.0)
                    gvar[:] = 0.0
                    _point_gradient(fr, post, kf, cx, cy, cz, nx, ny, nz, w, gvar)
                    _add_row(col_of, gvar, e, hc, rc)
                    e2 += e * e
                    used += 1
    for pi in range(cpairs.shape[0]):
        ia, ib = cpairs[pi, 0], cpairs[pi, 1]
        ra, rb = b0 + ia, b0 + ib
        _place(fr, g, ra, n_s + ia, wsph, stamp, tick)
        _place(fr, g, rb, n_s + ib, wsph, stamp, tick)
        bx, by, bz = wsph[n_s + ib, 0], wsph[n_s + ib, 1], wsph[n_s + ib, 2]
        if _gap(wsph, n_s + ia, bx, by, bz) - g[ra, 4] - g[rb, 4] > lim:
            continue
        ka, kb = int(g[ra, 0]), int(g[rb, 0])
        for s in range(int(g[ra, 5]), int(g[ra, 6])):
            _place(fr, g, 1 + s, s, wsph, stamp, tick)
            if _gap(wsph, s, bx, by, bz) - g[1 + s, 4] - g[rb, 4] > lim:
                continue
            ax, ay, az = wsph[s, 0], wsph[s, 1], wsph[s, 2]
            for u in range(int(g[rb, 5]), int(g[rb, 6])):
                _place(fr, g, 1 + u, u, wsph, stamp, tick)
                dx, dy, dz = ax - wsph[u, 0], ay - wsph[u, 1], az - wsph[u, 2]
                nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
                d = nrm - g[1 + s, 4] - g[1 + u, 4]
                if d < dmin:
                    dmin = d
                    if not rows:
                        lim = min(reach, dmin)
                if rows and d < reach:
                    nx, ny, nz = (dx / nrm, dy / nrm, dz / nrm) if nrm > 0.0 else (0.0, 0.0, 1.0)
                    e = w * max(push - d, 0.0)
                    gvar[:] = 0.0
                    _point_gradient(fr, post, ka, ax, ay, az, nx, ny, nz, w, gvar)
                    _point_gradient(fr, post, kb, wsph[u, 0], wsph[u, 1], wsph[u, 2], nx, ny, nz,
                                    -w, gvar)  # fmt: skip
                    _add_row(col_of, gvar, e, hc, rc)
                    e2 += e * e
                    used += 1
    return dmin, e2, used


@njit(cache=True, nogil=True)
def _add_row(col_of, gvar, e, hc, rc):
    """hc += g gᵀ, rc += g e for the row g = gvar restricted to the refined joints."""
    for a in range(gvar.shape[0]):
        ca = col_of[a]
        if ca < 0 or gvar[a] == 0.0:
            continue
        rc[ca] += gvar[a] * e
        for b in range(gvar.shape[0]):
            cb = col_of[b]
            if cb >= 0:
                hc[ca, cb] += gvar[a] * gvar[b]


@njit(cache=True, nogil=True, error_model="numpy")
def _step_normal(m, k, e, jac, hc, rc, lam, eps_floor, max_step, a, dq):
    """dq (k,) = (Jᵀ J + H_c + λ' I)⁻¹ (Jᵀ e + r_c): the damped step with the collision rows'
    normal equations (hc, rc) added; the same step as `_step` when they are zero (the
    push-through identity), in joint space because their number varies. False if the system
    breaks down. a: (k, k) scratch."""
    tr = 0.0
    for i in range(k):
        for j in range(i + 1):
            s = hc[i, j]
            for r in range(m):
                s += jac[r, i] * jac[r, j]
            a[i, j] = s
        tr += a[i, i]
        s = rc[i]
        for r in range(m):
            s += jac[r, i] * e[r]
        dq[i] = s
    damp = lam + eps_floor * tr
    for i in range(k):
        a[i, i] += damp
    if not _cholesky_solve(a, k, dq, dq):
        return False
    norm2 = 0.0
    for i in range(k):
        norm2 += dq[i] * dq[i]
    if max_step > 0.0 and norm2 > max_step * max_step:
        f = max_step / math.sqrt(norm2)
        for c in range(k):
            dq[c] *= f
    return True


@njit(cache=True, nogil=True)
def _min_distance_range(lo, hi, q, pre, post, cgeo, cpairs, out):
    """out[i] = the raw minimum distance [m] of configuration q[i] over the whole scene (no
    hinge rows): the check of an answer."""
    n = q.shape[1]
    m = post.shape[0]
    t = np.empty((3, 4))
    zs = np.empty((n, 3))
    ps = np.empty((n, 3))
    fr = np.empty((m + 1, 3, 4))
    n_s = max(int(cgeo[0, 0] + cgeo[0, 1]), 1)
    wsph = np.empty((n_s, 3))
    stamp = np.zeros(n_s, dtype=np.int64)
    hc = np.empty((1, 1))
    rc = np.empty(1)
    gvar = np.empty(n)
    col_of = np.full(n, -1, dtype=np.int64)
    # the broad phase must not skip anything here: an infinite activation distance
    geo = cgeo.copy()
    geo[0, 4] = np.inf
    for i in range(lo, hi):
        chain_frames_all(q[i], pre, post, t, zs, ps, fr)
        out[i] = _collisions(fr, post, geo, cpairs, col_of, hc, rc, gvar, wsph, stamp, i + 1,
                             False)[0]  # fmt: skip


def collision_rows(q, pre, post, cgeo, cpairs):
    """The hinge rows of one configuration q (n,), every variable refined: (raw minimum
    distance over the pairs within reach [m], rows used, H (n, n) = Σ g gᵀ, r (n,) = Σ g e)
    as the LM loop adds them (for tests and diagnostics)."""
    n = q.shape[0]
    t, zs, ps = np.empty((3, 4)), np.empty((n, 3)), np.empty((n, 3))
    fr = np.empty((post.shape[0] + 1, 3, 4))
    chain_frames_all(q, pre, post, t, zs, ps, fr)
    n_s = max(int(cgeo[0, 0] + cgeo[0, 1]), 1)
    hc, rc = np.zeros((n, n)), np.zeros(n)
    scratch = (np.empty(n), np.empty((n_s, 3)), np.zeros(n_s, dtype=np.int64))
    dmin, _, used = _collisions(fr, post, cgeo, cpairs, np.arange(n), hc, rc, *scratch, 1, True)
    return dmin, used, hc, rc


def min_distances(q, pre, post, cgeo, cpairs, n_threads: int = 1) -> np.ndarray:
    """(B,) raw minimum distance [m] over the scene of each configuration q (B, n) (float64),
    inf where the scene is empty; negative where something penetrates."""
    out = np.empty(q.shape[0])
    if n_threads <= 1:
        _min_distance_range(0, q.shape[0], q, pre, post, cgeo, cpairs, out)
    else:
        run_chunks(lambda lo, hi: _min_distance_range(lo, hi, q, pre, post, cgeo, cpairs, out),
                   q.shape[0], n_threads)  # fmt: skip
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _solve_range(
    lo_b, hi_b, kind, targets, axis_local, seeds, seeds_row0, n_draw, group, group_iters, pre,
    post, limits, refine, max_iters, retries, fparams, rng_seed, index_offset, deadline_s,
    cgeo, cpairs, q_out, f_out, i_out, success_out, hist,
):  # fmt: skip
    """Solve targets lo_b..hi_b-1 into the output arrays (see `solve_batch`): q_out (B, n),
    f_out (3, B) [err_m, rot_rad, min_distance_m], i_out (2, B) [steps, evaluations],
    success_out (B,).

    With a collision scene (cgeo, cpairs: `_collisions`), a candidate converges only when it
    also keeps every distance >= the margin; the pairs within the activation distance add
    hinge rows to its step, and candidates are ranked collision-free first. Without one the
    arithmetic is the collision-free loop's, bit for bit (min_distance_m inf).

    Given seeds (S > 0; target b's are row b - seeds_row0 of ``seeds``) run ``group`` at a time
    (0: all S at once), in order, one round each of ``group_iters`` steps (<= 0: max_iters)
    while the target is unsolved, before the restart rounds. With a contraction ρ =
    fparams[7] > 0 such a round goes on past ``group_iters`` steps, up to max_iters, while each
    step multiplies its best pose score (err + w·rot over its seeds) by less than ρ: a seed in
    Newton's basin finishes, one that stalls hands over after ``group_iters``.

    Past ``deadline_s`` (`monotonic_s`; inf: none) a target stops at its best so far, and the
    targets after it only evaluate their first seeds: every target has a true answer."""
    n = limits.shape[0]
    k = refine.shape[0]
    n_given = seeds.shape[1]
    if group <= 0 or group >= n_given:
        group = n_given
    n_groups = 1 if n_given == 0 else (n_given + group - 1) // group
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
    rho = fparams[7]
    first, best_q, dq, e, y = vecs[0], vecs[1], vecs[2], vecs[3], vecs[4]
    record = hist.shape[0] > 0
    collide = cgeo[0, 1] > 0
    n_sph = max(int(cgeo[0, 0] + cgeo[0, 1]), 1)
    fr = np.empty((post.shape[0] + 1 if collide else 0, 3, 4), dtype=dt)
    wsph = np.empty((n_sph, 3))
    stamp = np.zeros(n_sph, dtype=np.int64)
    tick_c = 0
    engaged = np.zeros(s_max, dtype=np.bool_)
    took = np.zeros(s_max, dtype=np.bool_)  # the deferred steps (see ``defer``)
    dqs = np.empty((s_max, max(k, 1)), dtype=dt)
    hc = np.empty((k, k))
    rc = np.empty(k)
    gvar = np.empty(n)
    col_of = np.full(n, -1, dtype=np.int64)
    for jj in range(k):
        col_of[refine[jj]] = jj
    margin = cgeo[0, 3]
    gate = cgeo[0, 6] if cgeo[0, 6] > 0.0 else np.inf
    # the answer's distance is measured without the broad phase (an infinite activation)
    exact = cgeo.copy()
    exact[0, 4] = np.inf
    timed = deadline_s < np.inf
    late = False  # past the deadline, which stays past
    tick = 0
    for b in range(lo_b, hi_b):
        tgt = targets[b]
        state[0] = (rng_seed + np.uint64(index_offset + b) * _STREAM) ^ _GOLDEN
        # the best candidate so far: converged beats unconverged, then the lower score
        best_conv = False
        best_score = np.inf
        best_err = np.inf
        best_rot = 0.0
        best_dmin = np.inf
        steps = 0
        evals = 0
        if timed and not late:
            late = _clock_s() > deadline_s
        for rnd in range(n_groups + retries.shape[0]):
            if rnd > 0 and (best_conv or late):
                break
            given = rnd < n_groups and n_given > 0
            cap = max_iters
            soft = max_iters + 1  # from this evaluation on, steps only while contracting
            if given:
                s0 = rnd * group
                n_seeds = min(group, n_given - s0)
                if group_iters > 0:
                    cap = group_iters
                    if rho > 0.0 and max_iters > group_iters:
                        cap, soft = max_iters, group_iters
            else:
                s0 = 0
                n_seeds = n_draw if rnd == 0 else retries[rnd - n_groups]
            if late:
                cap = 0
            for s in range(n_seeds):
                for j in range(n):
                    if given:
                        work[s, j] = seeds[b - seeds_row0, s0 + s, j]
                    elif rnd == 0 or _moves(refine, j):
                        work[s, j] = limits[j, 0] + _uniform(state) * (limits[j, 1] - limits[j, 0])
                    else:
                        # only the refined joints restart; the others keep the first seed's
                        work[s, j] = first[j]
            if rnd == 0:
                for j in range(n):
                    first[j] = work[0, j]
            for s in range(n_seeds):
                engaged[s] = False
            m_prev = np.inf
            for it in range(cap + 1):
                any_conv = False
                # past the soft cap the steps wait until every seed is scored: they are taken
                # only if the round's best pose score contracted (the same arithmetic, later)
                defer = it >= soft
                m_now = np.inf
                for s in range(n_seeds):
                    q = work[s]
                    chain_frames_all(q, pre, post, t, zs, ps, fr)
                    m, err, rot = _residual(kind, t, zs, ps, tgt, axis_local, w, refine, e, jac)
                    conv = err < tol_m and (kind == KIND_POS or rot < rot_tol)
                    score = err + w * rot
                    m_now = min(m_now, score)
                    dmin = np.inf
                    used = 0
                    ce2 = 0.0
                    if collide and (engaged[s] or err < gate or conv):
                        # far from the target the pose rows dominate the step: the scene
                        # enters once the flange is within the gate (and always at the end),
                        # and stays for the seed (a gate that let go would chatter: rows push
                        # it out, the pose pulls it back in)
                        engaged[s] = True
                        for a0 in range(k):
                            rc[a0] = 0.0
                            for a1 in range(k):
                                hc[a0, a1] = 0.0
                        tick_c += 1
                        dmin, ce2, used = _collisions(fr, post, cgeo, cpairs, col_of, hc, rc,
                                                      gvar, wsph, stamp, tick_c,
                                                      it < cap)  # fmt: skip
                        if dmin < margin:
                            # colliding candidates rank after every free one, deeper ones last
                            conv = False
                            score += 1.0 + (margin - dmin)
                    # (the first candidate is taken whatever its score: an infinite rotation
                    # error, a degenerate axis target, is never lower than the initial inf)
                    if (
                        (conv and not best_conv)
                        or (conv == best_conv and score < best_score)
                        or best_err == np.inf
                    ):
                        best_conv, best_score, best_err, best_rot = conv, score, err, rot
                        best_dmin = dmin
                        for j in range(n):
                            best_q[j] = q[j]
                    if conv:
                        any_conv = True
                    elif it < cap:
                        # a step from seed s is never evaluated if another seed converged now
                        e2 = ce2
                        for i in range(m):
                            e2 += e[i] * e[i]
                        lam = lam0 + lam_k * 0.5 * e2
                        # (hc doubles as the Cholesky scratch: it is rebuilt every evaluation)
                        stepped = (
                            _step_normal(m, k, e, jac, hc, rc, lam, eps_floor, max_step, hc, dq)
                            if used > 0
                            else _step(m, k, e, jac, lam, eps_floor, max_step, a, y, dq)
                        )
                        if defer:
                            took[s] = stepped
                            for jj in range(k):
                                dqs[s, jj] = dq[jj]
                        elif stepped:
                            for jj in range(k):
                                j = refine[jj]
                                q[j] = _wrap(q[j] + dq[jj], limits[j, 0], limits[j, 1],
                                             limits[j, 2])
                    if timed:
                        tick += 1
                        if tick >= _CLOCK_EVERY:
                            tick = 0
                            if _clock_s() > deadline_s:
                                late = True
                                break
                if record:
                    hist[evals, b] = best_err
                evals += 1
                if defer and not (any_conv or it == cap or late):
                    if not m_now < rho * m_prev:
                        break  # stalled: the next seeds' turn
                    for s in range(n_seeds):
                        if took[s]:
                            for jj in range(k):
                                j = refine[jj]
                                work[s, j] = _wrap(work[s, j] + dqs[s, jj], limits[j, 0],
                                                   limits[j, 1], limits[j, 2])  # fmt: skip
                m_prev = m_now
                if any_conv or it == cap or late:
                    break
                steps += 1
        inside = True
        for j in range(n):
            q_out[b, j] = best_q[j]
            inside = inside and limits[j, 0] - 1e-9 <= best_q[j] <= limits[j, 1] + 1e-9
        f_out[0, b] = best_err
        f_out[1, b] = best_rot
        f_out[2, b] = best_dmin
        if collide:
            chain_frames_all(best_q, pre, post, t, zs, ps, fr)
            tick_c += 1
            f_out[2, b] = _collisions(fr, post, exact, cpairs, col_of, hc, rc, gvar, wsph,
                                      stamp, tick_c, False)[0]  # fmt: skip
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




@njit(cache=True, nogil=True)
def _gram_deviation(p, b, g):
    """max |RᵀR - I| of the rotation block R of pose p[b] (4, 4); g (3, 3) out: RᵀR - I."""
    dev = 0.0
    for i in range(3):
        for j in range(i, 3):
            s = p[b, 0, i] * p[b, 0, j] + p[b, 1, i] * p[b, 1, j] + p[b, 2, i] * p[b, 2, j]
            if i == j:
                s -= 1.0
            g[i, j] = s
            g[j, i] = s
            dev = max(dev, abs(s))
    return dev


@njit(cache=True, nogil=True)
def _rigid_to_rounding(poses):
    g = np.empty((3, 3))
    for b in range(poses.shape[0]):
        if _gram_deviation(poses, b, g) > _RIGID_TO_ROUNDING:
            return False
    return True


@njit(cache=True, nogil=True)
def _project_rotations(poses):
    """Each rotation block, in place, onto its polar factor: see `nearest_rotations`."""
    g = np.empty((3, 3))
    for b in range(poses.shape[0]):
        for _ in range(6):
            if _gram_deviation(poses, b, g) <= _RIGID_TO_ROUNDING:
                break
            for r in range(3):  # row r of R - ½ R g needs only row r of R
                x0, x1, x2 = poses[b, r, 0], poses[b, r, 1], poses[b, r, 2]
                for c in range(3):
                    poses[b, r, c] -= 0.5 * (x0 * g[0, c] + x1 * g[1, c] + x2 * g[2, c])


def nearest_rotations(poses: np.ndarray) -> np.ndarray | None:
    """Poses (B, 4, 4) float64 with each rotation block replaced by the nearest rotation, or
    None where every block is a rotation to rounding already (|RᵀR - I| <= 1e-13).

    Newton-Schulz steps toward the polar factor, ``R <- R (I - ½ (RᵀR - I))``: quadratic from
    the deviations the input check lets through (1e-5 -> 1e-10 -> 1e-20). The polar factor is
    the orthogonal matrix nearest R in the Frobenius norm; det stays +1 this close to a rotation.
    ~0.1 µs a pose, where numpy's batched products take ~15 µs for a single one.
    """
    poses = np.ascontiguousarray(poses, dtype=np.float64)
    if _rigid_to_rounding(poses):
        return None
    out = poses.copy()
    _project_rotations(out)
    return out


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


# ------------------------------------------------------------------ checking pose targets
@njit(cache=True, nogil=True)
def pose_rows_check(t, bound):
    """Poses t (B, 4, 4): (ok, worst |bottom row - [0 0 0 1]|, worst |RᵀR - I|, worst
    |det R - 1|), ok = every entry finite and every position within ±bound [m]: the pose
    check of `ikml.inputs.check_targets` (which names the bad rows when it fails) in one
    compiled pass."""
    ok = True
    w_bottom = 0.0
    w_ortho = 0.0
    w_det = 0.0
    for k in range(t.shape[0]):
        for r in range(4):
            for c in range(4):
                if not math.isfinite(t[k, r, c]):
                    ok = False
        for r in range(3):
            if not (-bound <= t[k, r, 3] <= bound):
                ok = False
        a, b, c = t[k, 0, 0], t[k, 0, 1], t[k, 0, 2]
        d, e, f = t[k, 1, 0], t[k, 1, 1], t[k, 1, 2]
        g, h, i = t[k, 2, 0], t[k, 2, 1], t[k, 2, 2]
        ortho = max(
            abs(a * a + d * d + g * g - 1.0),
            abs(b * b + e * e + h * h - 1.0),
            abs(c * c + f * f + i * i - 1.0),
            abs(a * b + d * e + g * h),
            abs(a * c + d * f + g * i),
            abs(b * c + e * f + h * i),
        )
        det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
        bottom = max(abs(t[k, 3, 0]), abs(t[k, 3, 1]), abs(t[k, 3, 2]), abs(t[k, 3, 3] - 1.0))
        w_bottom = max(w_bottom, bottom)
        w_ortho = max(w_ortho, ortho)
        w_det = max(w_det, abs(det - 1.0))
    return ok, w_bottom, w_ortho, w_det


# ------------------------------------------------------------------ ranking candidates
@njit(cache=True, nogil=True)
def _stable_order(key, k, idx):
    """idx[:k] = the order of key[:k], lowest first, ties in index order (numpy's stable
    argsort): an insertion sort, as K is a handful."""
    for j in range(k):
        idx[j] = j
    for j in range(1, k):
        x = idx[j]
        i = j - 1
        while i >= 0 and key[idx[i]] > key[x]:
            idx[i + 1] = idx[i]
            i -= 1
        idx[i + 1] = x


@njit(cache=True, nogil=True)
def _rank_range(lo, hi, row0, kind, q, targets, axis_local, pre, post, limits, tol_m, rot_tol,
                weight, cgeo, cpairs, out, err_m, rot_rad, ok):  # fmt: skip
    """For targets lo..hi: their K candidates q (B, K, n) clamped into the limits and sorted
    (stable) by the ranking rule, converged first, then the lower err + weight * rot. Target
    b's rows of q and of the outputs are b - row0 (a chunk's own scratch). With a collision
    scene (cgeo, cpairs: `_collisions`) a candidate converges only when collision-free, and a
    colliding one ranks after every free one (then by depth): seeds free of contact first."""
    k, n = q.shape[1], q.shape[2]
    collide = cgeo[0, 1] > 0
    margin = cgeo[0, 3]
    fr = np.empty((post.shape[0] + 1 if collide else 0, 3, 4), dtype=q.dtype)
    zs = np.empty((n, 3), dtype=q.dtype)
    ps = np.empty((n, 3), dtype=q.dtype)
    n_sph = max(int(cgeo[0, 0] + cgeo[0, 1]), 1)
    wsph = np.empty((n_sph, 3))
    stamp = np.zeros(n_sph, dtype=np.int64)
    tick = 0
    hc = np.empty((1, 1))
    rc = np.empty(1)
    gvar = np.empty(n)
    col_of = np.full(n, -1, dtype=np.int64)
    t = np.empty((3, 4), dtype=q.dtype)
    cand = np.empty((k, n), dtype=q.dtype)
    key = np.empty(k)
    e = np.empty(k)
    r = np.empty(k)
    good = np.empty(k, dtype=np.bool_)
    idx = np.empty(k, dtype=np.int64)
    for b in range(lo, hi):
        for j in range(k):
            for c in range(n):
                cand[j, c] = min(max(q[b - row0, j, c], limits[c, 0]), limits[c, 1])
            pen = 0.0
            if collide:
                chain_frames_all(cand[j], pre, post, t, zs, ps, fr)
                tick += 1
                d = _collisions(fr, post, cgeo, cpairs, col_of, hc, rc, gvar, wsph, stamp,
                                tick, False)[0]  # fmt: skip
                if d < margin:
                    # after every free candidate whatever its error (pose scores are < 1e6)
                    pen = 1e6 + (margin - d)
            else:
                chain_pose(cand[j], pre, post, t)
            e[j], r[j] = target_errors(kind, t, targets[b], axis_local)
            good[j] = e[j] < tol_m and (kind == KIND_POS or r[j] < rot_tol) and pen == 0.0
            key[j] = e[j] + weight * r[j] + pen + (0.0 if good[j] else 1e12)
        _stable_order(key, k, idx)
        for j in range(k):
            s = idx[j]
            for c in range(n):
                out[b - row0, j, c] = cand[s, c]
            err_m[b - row0, j], rot_rad[b - row0, j], ok[b - row0, j] = e[s], r[s], good[s]


def rank_candidates(kind, q, targets, axis_local, pre, post, limits, tol_m, rot_tol, weight,
                    n_threads: int = 1, collisions=None):  # fmt: skip
    """K candidates per target q (B, K, n) clamped into the limits and sorted per target by
    the ranking rule (converged first, then the lower err_m + weight * rot_rad; stable), with
    their err_m, rot_rad and converged flags (B, K): a predictor's hypotheses ranked in one
    call. The limits are those of `check_rows` (candidates are clamped into them). With a
    collision scene (cgeo, cpairs), collision-free candidates first (`_rank_range`)."""
    b, k = q.shape[0], q.shape[1]
    out = np.empty_like(q)
    err_m = np.empty((b, k), dtype=q.dtype)
    rot_rad = np.zeros((b, k), dtype=q.dtype)
    ok = np.empty((b, k), dtype=np.bool_)
    cgeo, cpairs = collisions if collisions is not None else no_collisions()
    args = (kind, q, targets, axis_local, pre, post, limits, tol_m, rot_tol, float(weight), cgeo,
            cpairs, out, err_m, rot_rad, ok)  # fmt: skip
    if n_threads <= 1:
        _rank_range(0, b, 0, *args)
    else:
        run_chunks(lambda lo, hi: _rank_range(lo, hi, 0, *args), b, n_threads)
    return out, err_m, rot_rad, ok


# ------------------------------------------------------------------ the MLP forward pass
# (`ikml.kernels.mlp` packs the nets and documents the layout of ``params``)
_PAD = 8  # weight rows padded with zeros to a multiple of 8 floats: no scalar tail loops
_LOG2E_F = np.float32(1.4426950408889634)
# Cephes exp2f: 2^f = 1 + f P(f) on [-1/2, 1/2], P's coefficients highest power first
_E2_0, _E2_1, _E2_2 = np.float32(1.535336188319500e-4), np.float32(1.339887440266574e-3), \
    np.float32(9.618437357674640e-3)
_E2_3, _E2_4, _E2_5 = np.float32(5.550332471162809e-2), np.float32(2.402264791363012e-1), \
    np.float32(6.931472028550421e-1)


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _affine(h, params, off, n_in, n_out, g):
    """g[:n_out] = W h[:n_in] + b, W (n_out, n_in) and b at ``params[off:]`` (n_in: the padded
    row length, `pack`).

    Four outputs per pass: each input is loaded once for four weight rows. The rows are slices,
    so the inner index is the loop's own (a computed index defeats SIMD here)."""
    bias = off + n_in * n_out
    o = 0
    while o + 4 <= n_out:
        w0 = params[off + o * n_in : off + (o + 1) * n_in]
        w1 = params[off + (o + 1) * n_in : off + (o + 2) * n_in]
        w2 = params[off + (o + 2) * n_in : off + (o + 3) * n_in]
        w3 = params[off + (o + 3) * n_in : off + (o + 4) * n_in]
        s0 = s1 = s2 = s3 = np.float32(0.0)
        for i in range(n_in):
            hi = h[i]
            s0 += w0[i] * hi
            s1 += w1[i] * hi
            s2 += w2[i] * hi
            s3 += w3[i] * hi
        g[o] = s0 + params[bias + o]
        g[o + 1] = s1 + params[bias + o + 1]
        g[o + 2] = s2 + params[bias + o + 2]
        g[o + 3] = s3 + params[bias + o + 3]
        o += 4
    while o < n_out:
        w0 = params[off + o * n_in : off + (o + 1) * n_in]
        s0 = np.float32(0.0)
        for i in range(n_in):
            s0 += w0[i] * h[i]
        g[o] = s0 + params[bias + o]
        o += 1


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _affine4(h, params, off, n_in, n_out, g):
    """`_affine` of four rows at once: g[r, :n_out] = W h[r, :n_in] + b for r < 4, h and g
    (4, width).

    A net's weights do not fit in L1 (3 x 128 hidden: 170 kB), so one row at a time streams
    them from L2 per row; four rows share each load, two outputs per pass (8 sums)."""
    bias = off + n_in * n_out
    h0, h1, h2, h3 = h[0], h[1], h[2], h[3]
    o = 0
    while o + 2 <= n_out:
        w0 = params[off + o * n_in : off + (o + 1) * n_in]
        w1 = params[off + (o + 1) * n_in : off + (o + 2) * n_in]
        a0 = a1 = a2 = a3 = b0 = b1 = b2 = b3 = np.float32(0.0)
        for i in range(n_in):
            u, v = w0[i], w1[i]
            x0, x1, x2, x3 = h0[i], h1[i], h2[i], h3[i]
            a0 += u * x0
            a1 += u * x1
            a2 += u * x2
            a3 += u * x3
            b0 += v * x0
            b1 += v * x1
            b2 += v * x2
            b3 += v * x3
        c0, c1 = params[bias + o], params[bias + o + 1]
        g[0, o], g[1, o], g[2, o], g[3, o] = a0 + c0, a1 + c0, a2 + c0, a3 + c0
        g[0, o + 1], g[1, o + 1], g[2, o + 1], g[3, o + 1] = b0 + c1, b1 + c1, b2 + c1, b3 + c1
        o += 2
    while o < n_out:
        w0 = params[off + o * n_in : off + (o + 1) * n_in]
        a0 = a1 = a2 = a3 = np.float32(0.0)
        for i in range(n_in):
            u = w0[i]
            a0 += u * h0[i]
            a1 += u * h1[i]
            a2 += u * h2[i]
            a3 += u * h3[i]
        c0 = params[bias + o]
        g[0, o], g[1, o], g[2, o], g[3, o] = a0 + c0, a1 + c0, a2 + c0, a3 + c0
        o += 1


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _predict(x, spec, norm, params, out):
    """out (B, K) float64 = decode(net(encode(x[:, cols]))).

    x (B, C) float64 rows; spec (2 + L + 1 + D,) int64: the activation code, L, dims (L + 1,),
    then cols (D,), the columns of x that are the net's D = dims[0] inputs; norm (2 D + 2 K,)
    float64: input mean, input std, output mean, output std (K = dims[L]). Few arguments: each
    array argument costs a share of the call's fixed cost, which is much of a one-row call.
    Rows go four at a time (`_affine4`), the last B mod 4 one at a time; the two sum in other
    orders, so a row's outputs can differ in the last float32 bits with its place in a batch.
    """
    act, n_layers = spec[0], spec[1]
    dims = spec[2 : 3 + n_layers]
    cols = spec[3 + n_layers :]
    d_in, k_out = dims[0], dims[n_layers]
    width = 0
    for layer in range(n_layers + 1):
        width = max(width, _padded(dims[layer]))
    h = np.zeros((4, width), dtype=np.float32)  # the padding stays 0: padded columns meet 0
    g = np.zeros((4, width), dtype=np.float32)
    e = np.zeros(width, dtype=np.float32)  # SiLU: 2^f, and the bits of 2^k beside it
    k_bits = np.zeros(width, dtype=np.int32)
    k_pow = k_bits.view(np.float32)
    one = np.float32(1.0)
    m0, s0_ = 2 * d_in, 2 * d_in + k_out
    b = 0
    while b < x.shape[0]:
        rows = 4 if x.shape[0] - b >= 4 else 1
        for r in range(rows):
            for d in range(d_in):
                h[r, d] = np.float32((x[b + r, cols[d]] - norm[d]) / norm[d_in + d])
        off = 0
        for layer in range(n_layers):
            n_in, n_out = _padded(dims[layer]), dims[layer + 1]
            if rows == 4:
                _affine4(h, params, off, n_in, n_out, g)
            else:
                _affine(h[0], params, off, n_in, n_out, g[0])
            off += n_in * n_out + n_out
            # the activation writes the next layer's input: one pass, and a branch per layer,
            # not per element
            for r in range(rows):
                hr, gr = h[r], g[r]
                if layer == n_layers - 1:
                    for o in range(n_out):
                        hr[o] = gr[o]
                elif act == 0:
                    # s / (1 + exp(-s)) with exp(-s) = 2^k 2^f: numba's exp is a scalar libm
                    # call (without Intel's SVML) and was a third of the forward pass; these
                    # two loops vectorise. 2^f on [-1/2, 1/2] by Cephes' exp2f polynomial
                    # (~2e-7 relative)
                    for o in range(n_out):
                        t = min(max(-gr[o] * _LOG2E_F, np.float32(-126.0)), np.float32(126.0))
                        kf = np.floor(t + np.float32(0.5))
                        f = t - kf
                        e[o] = one + f * (_E2_5 + f * (_E2_4 + f * (_E2_3 + f * (_E2_2 + f * (
                            _E2_1 + f * _E2_0)))))  # fmt: skip
                        k_bits[o] = (np.int32(kf) + np.int32(127)) << np.int32(23)
                    for o in range(n_out):
                        hr[o] = gr[o] / (one + e[o] * k_pow[o])
                elif act == 1:
                    for o in range(n_out):
                        hr[o] = max(gr[o], np.float32(0.0))
                else:
                    for o in range(n_out):
                        hr[o] = np.tanh(gr[o])
                for o in range(n_out, _padded(n_out)):  # a wider layer's values, met by 0s
                    hr[o] = 0.0
        for r in range(rows):
            for o in range(k_out):
                out[b + r, o] = np.float64(h[r, o]) * norm[s0_ + o] + norm[m0 + o]
        b += rows


@njit(cache=True, nogil=True)
def _padded(n):
    """A weight row's stored length: n rounded up to a multiple of `_PAD`."""
    return (n + _PAD - 1) // _PAD * _PAD


# ------------------------------------------------------------------ predict, rank, refine
@njit(cache=True, nogil=True)
def _seeded_range(
    lo_b, hi_b, x, spec, norm, params, ints, q_bounds, rank_weight, targets, axis_local, pre,
    post, limits, refine, retries, fparams, rng_seed, deadline_s, cgeo, cpairs, q_out, f_out,
    i_out, success_out,
):  # fmt: skip
    """Targets lo_b..hi_b-1: a net's heads as seeds of the Newton loop, in one compiled call.

    The net (`_predict`, ``spec``/``norm``/``params``) maps rows x (B, C) to n_heads heads of
    n joints per target; the first n_use heads are clamped into q_bounds (2, n) [lo, hi],
    ranked (when n_use > 1) by the net's own scores (outputs score_at + h, lower first, stable)
    where score_at >= 0, else by `_rank_range`, and the best hand_on of them refine as given
    seeds (`_solve_range`, which documents the rest). ints: [kind, n_use, hand_on, max_iters,
    group, group_iters, score_at]. The same arithmetic as predicting, ranking and refining in three
    calls, without the Python between them (most of a one-target call); few arguments, as
    each one costs a share of a one-target call."""
    kind, n_use, hand_on, max_iters = ints[0], ints[1], ints[2], ints[3]
    group, group_iters, score_at = ints[4], ints[5], ints[6]
    n = limits.shape[0]
    nb = hi_b - lo_b
    # the chunk's own scratch, its row i target lo_b + i
    heads = np.empty((nb, spec[2 + spec[1]]))
    cands = np.empty((nb, n_use, n))
    ranked = np.empty((nb, n_use, n))
    rank_f = np.empty((2, nb, n_use))
    rank_ok = np.empty((nb, n_use), dtype=np.bool_)
    seeds = np.empty((nb, hand_on, n))
    _predict(x[lo_b:hi_b], spec, norm, params, heads)
    for i in range(nb):
        for h in range(n_use):
            for j in range(n):
                cands[i, h, j] = min(max(heads[i, h * n + j], q_bounds[0, j]), q_bounds[1, j])
    src = cands
    if n_use > 1 and score_at >= 0:
        # the net's ranking head: an insertion sort of its scores (stable, as numpy's)
        key = np.empty(n_use)
        idx = np.empty(n_use, dtype=np.int64)
        for i in range(nb):
            for h in range(n_use):
                key[h] = heads[i, score_at + h]
            _stable_order(key, n_use, idx)
            for h in range(n_use):
                for j in range(n):
                    ranked[i, h, j] = cands[i, idx[h], j]
        src = ranked
    elif n_use > 1:
        _rank_range(lo_b, hi_b, lo_b, kind, cands, targets, axis_local, pre, post, limits,
                    fparams[0], fparams[1], rank_weight, cgeo, cpairs, ranked, rank_f[0],
                    rank_f[1], rank_ok)  # fmt: skip
        src = ranked
    for i in range(nb):
        for h in range(hand_on):
            for j in range(n):
                seeds[i, h, j] = src[i, h, j]
    hist = np.empty((0, 0), dtype=q_out.dtype)
    _solve_range(lo_b, hi_b, kind, targets, axis_local, seeds, lo_b, 0, group, group_iters,
                 pre, post, limits, refine, max_iters, retries, fparams, rng_seed, 0, deadline_s,
                 cgeo, cpairs, q_out, f_out, i_out, success_out, hist)  # fmt: skip


# ------------------------------------------------------------------ a tree's walk, and refine
@njit(cache=True, nogil=True)
def _tree_predict(x, left, right, feature, threshold, value, in_norm, out_norm, max_depth, out):
    """A fitted tree's prediction (`ikml.kernels.tree`): out (B, n) = value of the leaf of each
    standardised row of x (B, D), destandardised; ValueError for a walk longer than
    ``max_depth`` steps."""
    n_out = value.shape[1]
    xf = np.empty(x.shape[1], dtype=np.float32)  # the row standardised, as the tree was fitted
    for b in range(x.shape[0]):
        for f in range(x.shape[1]):
            xf[f] = np.float32((x[b, f] - in_norm[0, f]) / in_norm[1, f])
        node = 0
        depth = 0
        while left[node] >= 0:  # a leaf has no children (-1)
            if depth == max_depth:
                raise ValueError("decision tree walk exceeds the tree's max_depth (a cycle?)")
            node = left[node] if xf[feature[node]] <= threshold[node] else right[node]
            depth += 1
        for j in range(n_out):
            out[b, j] = value[node, j] * out_norm[1, j] + out_norm[0, j]


@njit(cache=True, nogil=True)
def _tree_seeded_range(
    lo_b, hi_b, x, left, right, feature, threshold, value, in_norm, out_norm, max_depth,
    q_bounds, ints, targets, axis_local, pre, post, limits, refine, retries, fparams, rng_seed,
    deadline_s, cgeo, cpairs, q_out, f_out, i_out, success_out,
):  # fmt: skip
    """Targets lo_b..hi_b-1: the tree's prediction of each (`_predict` on its position rows x),
    clamped into q_bounds (2, n), as the one given seed of the Newton loop (`_solve_range`), in
    one compiled call. ints: [kind, max_iters, group, group_iters]. The arithmetic of
    predicting and refining in two calls, without the Python between them."""
    kind, max_iters, group, group_iters = ints[0], ints[1], ints[2], ints[3]
    n = limits.shape[0]
    nb = hi_b - lo_b
    pred = np.empty((nb, value.shape[1]))
    _tree_predict(x[lo_b:hi_b], left, right, feature, threshold, value, in_norm, out_norm,
                  max_depth, pred)  # fmt: skip
    seeds = np.empty((nb, 1, n))
    for i in range(nb):
        for j in range(n):
            seeds[i, 0, j] = max(min(pred[i, j], q_bounds[1, j]), q_bounds[0, j])
    hist = np.empty((0, 0), dtype=q_out.dtype)
    _solve_range(lo_b, hi_b, kind, targets, axis_local, seeds, lo_b, 0, group, group_iters,
                 pre, post, limits, refine, max_iters, retries, fparams, rng_seed, 0, deadline_s,
                 cgeo, cpairs, q_out, f_out, i_out, success_out, hist)  # fmt: skip

"""The robot model: a pytorch-kinematics chain compiled into a fast batched kernel.

pytorch-kinematics (pk) is the source of truth for the kinematic structure: every `Robot` holds a
float64 ``pk.SerialChain``. Its generic tree FK is slow for the hot loops of IK (many small ops per
frame), so the chain is compiled once into a product of fixed transforms and z-axis rotations,

    T(q) = P_0 · Rz(q_1) · P_1 · Rz(q_2) · ... · Rz(q_n) · P_n,

where every joint axis is rotated onto z by folding a constant rotation into its neighbours. Each
factor ``Rz(q_i) · P_i`` is linear in (cos q_i, sin q_i). Small batches take the product as n
batched 4x4 matrix products (few ops: per-op overhead dominates); large ones on the transform's
columns laid out (4, 3, N), one GEMM per joint, in cache-sized chunks (memory traffic dominates).
The tests hold both paths to pk to 1e-12 m.

Building a robot (DH tables, URDF files, configs by name) is `ikml.robot.build`.

Units: metres and radians throughout; millimetres and degrees only in the builders' arguments
(configs) and in reports.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pytorch_kinematics as pk
import torch
from torch import Tensor

from ikml.robot.transforms import axis_to_z_frame, homogeneous

__all__ = ["Robot"]

_F64 = torch.float64
_TORCH_OF = {np.dtype(np.float32): torch.float32, np.dtype(np.float64): torch.float64}


class _Consts(NamedTuple):
    """The compiled chain in one dtype and on one device (cached per (dtype, device))."""

    pre: Tensor  # (4, 4) P_0
    mc: Tensor  # (n, 4, 4) Cz · P_i: the cos q_i part of Rz(q_i) · P_i
    ms: Tensor  # (n, 4, 4) Sz · P_i: the sin q_i part
    m0: Tensor  # (n, 4, 4) Ez · P_i: the constant part
    post_t: Tensor  # (n, 4, 4) P_i^T, for the column layout
    pre_cols: Tensor  # (4, 3, 1) the columns of P_0's top rows
    sign: Tensor  # (2, 1, 1) [1, -1]: the column layout's xy rotation
    limits: Tensor  # (n, 2) [rad]


class Robot:
    """A serial arm of revolute joints: FK, poses and geometric Jacobians, batched.

    Build one with `ikml.robot.load_robot`, `ikml.robot.from_dh` or `ikml.robot.from_urdf`.
    All methods take joint vectors ``q (..., n) [rad]`` of any float dtype and device and return
    results in the same dtype and on the same device. The public methods validate their input;
    the ``*_unchecked`` kernels skip validation (no host sync) and are what solvers call inside
    their loops.

    Args:
        chain: the pytorch-kinematics serial chain (float64), the source of truth.
        name: short identifier used in artefact paths (``datasets/<name>/...``).
        limits_rad: (n, 2) joint limits [rad]; infinite limits become [-pi, pi].
        source: a JSON-able description of where the robot came from (hashed into ``hash``).
    """

    def __init__(
        self,
        chain: pk.SerialChain,
        name: str,
        limits_rad: Tensor | np.ndarray | Sequence[Sequence[float]],
        source: dict | None = None,
    ) -> None:
        self.chain = chain
        self.name = str(name)
        self.source = dict(source or {})
        pre, post = self._compile(chain)
        self.dof = len(post)
        limits = torch.as_tensor(np.asarray(limits_rad, dtype=np.float64), dtype=_F64)
        if limits.shape != (self.dof, 2):
            raise ValueError(
                f"robot {name!r}: limits must be ({self.dof}, 2) for {self.dof} joints, "
                f"got {tuple(limits.shape)}"
            )
        if torch.isnan(limits).any() or (limits[:, 0] >= limits[:, 1]).any():
            raise ValueError(
                f"robot {name!r}: every joint needs lower < upper, got {limits.tolist()}"
            )
        self.limits = torch.where(
            torch.isfinite(limits), limits, torch.tensor([-math.pi, math.pi], dtype=_F64)
        )
        self._pre = torch.as_tensor(pre, dtype=_F64)  # (4, 4) P_0
        post_t = torch.as_tensor(np.stack(post), dtype=_F64)  # (n, 4, 4) P_1..P_n
        # Rz(q) · P = cos q · (Cz P) + sin q · (Sz P) + (Ez P): linear in (cos q, sin q)
        cz = torch.diag(torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=_F64))
        ez = torch.diag(torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=_F64))
        sz = torch.zeros(4, 4, dtype=_F64)
        sz[0, 1], sz[1, 0] = -1.0, 1.0
        self._mc, self._ms, self._m0 = cz @ post_t, sz @ post_t, ez @ post_t
        self._cache: dict[tuple[torch.dtype, torch.device], _Consts] = {}
        self._kernel_cache: dict[np.dtype, tuple[np.ndarray, ...]] = {}
        self._bounds_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._hash: str | None = None

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _compile(chain: pk.SerialChain) -> tuple[np.ndarray, list[np.ndarray]]:
        """Fold pk's frames into P_0 and [P_1..P_n] around z-axis joint rotations."""
        acc = np.eye(4)
        pre: np.ndarray | None = None
        post: list[np.ndarray] = []
        for frame in chain._serial_frames:
            for offset in (frame.link.offset, frame.joint.offset):
                if offset is not None:
                    acc = acc @ offset.get_matrix()[0].detach().cpu().numpy().astype(np.float64)
            jtype = frame.joint.joint_type
            if jtype == "fixed":
                continue
            if jtype != "revolute":
                raise ValueError(
                    f"joint {frame.joint.name!r} is {jtype}; ikml supports revolute joints only"
                )
            a = homogeneous(axis_to_z_frame(frame.joint.axis.detach().cpu().numpy()))
            acc = acc @ a
            if pre is None:
                pre = acc
            else:
                post.append(acc)
            acc = a.T.copy()
        if pre is None:
            raise ValueError("the chain has no revolute joint")
        post.append(acc)
        return pre, post

    # ------------------------------------------------------------------ properties
    @property
    def hash(self) -> str:
        """Short digest of the kinematic parameters and limits: changes iff the robot does."""
        if self._hash is None:
            h = hashlib.sha256()
            for t in (self._pre, self._mc, self._ms, self._m0, self.limits):
                h.update(np.round(t.numpy(), 12).tobytes())
            self._hash = h.hexdigest()[:16]
        return self._hash

    @property
    def shoulder_m(self) -> Tensor:
        """(3,) [m] origin of the second joint's frame at q = 0: the workspace sphere's centre."""
        q0 = torch.zeros(1, self.dof, dtype=_F64)
        frames = self._frames_mat(q0)
        return frames[1][0, :3, 3] if self.dof > 1 else self._pre[:3, 3]

    @property
    def reach_m(self) -> float:
        """Upper bound on the shoulder-to-flange distance [m] (d3 + d5 + d7 for the iiwa)."""
        post = self._m0 + self._mc  # P_i at q = 0
        return float(torch.linalg.norm(post[1:, :3, 3], dim=-1).sum())

    def fk_factors(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The compiled chain, float64: P_0 (4, 4) and Mc, Ms, M0 (n, 4, 4) with
        ``T(q) = P_0 · Π_i (cos q_i · Mc_i + sin q_i · Ms_i + M0_i)``. For FK outside torch."""
        return self._pre.clone(), self._mc.clone(), self._ms.clone(), self._m0.clone()

    def kernel_chain(self, dtype: np.dtype | type = np.float64) -> tuple[np.ndarray, ...]:
        """The chain for the compiled kernels (`ikml.kernels`): C-contiguous numpy arrays
        ``pre (3, 4)`` = P_0, ``post (n, 3, 4)`` = P_1..P_n (top rows of the affine transforms)
        and ``limits (n, 2)`` [rad], in ``dtype``. Cached; treat as read-only."""
        key = np.dtype(dtype)
        hit = self._kernel_cache.get(key)
        if hit is None:
            post = (self._mc + self._m0)[:, :3, :]  # Cz + Ez = I: P_i itself
            hit = tuple(
                np.ascontiguousarray(t.numpy(), dtype=key)
                for t in (self._pre[:3], post, self.limits_in(_TORCH_OF.get(key, _F64)))
            )
            for arr in hit:
                arr.setflags(write=False)
            self._kernel_cache[key] = hit
        return hit

    def limits_in(self, dtype: torch.dtype, device: torch.device | str | None = None) -> Tensor:
        """The limits (n, 2) [rad] in ``dtype``, rounded inward where the cast rounds: a joint
        clamped into them in a lower precision is still inside the float64 limits."""
        lim = self.limits if device is None else self.limits.to(device)
        if dtype == _F64:
            return lim
        cast = lim.to(dtype)
        back = cast.to(_F64)
        lo = torch.where(
            back[:, 0] < lim[:, 0], torch.nextafter(cast[:, 0], cast[:, 1]), cast[:, 0]
        )
        hi = torch.where(
            back[:, 1] > lim[:, 1], torch.nextafter(cast[:, 1], cast[:, 0]), cast[:, 1]
        )
        return torch.stack([lo, hi], dim=1)

    def limit_bounds(self, dtype: np.dtype | type = np.float64, tol_rad: float = 0.0):
        """(lo - tol, hi + tol) as contiguous numpy (n,) arrays [rad], cached per (dtype, tol):
        the small-batch checks run on them without building arrays per call."""
        key = (np.dtype(dtype), float(tol_rad))
        hit = self._bounds_cache.get(key)
        if hit is None:
            lim = self.kernel_chain(dtype)[2]
            hit = (
                np.ascontiguousarray(lim[:, 0] - tol_rad),
                np.ascontiguousarray(lim[:, 1] + tol_rad),
            )
            self._bounds_cache[key] = hit
        return hit

    def __repr__(self) -> str:
        return f"Robot(name={self.name!r}, dof={self.dof}, hash={self.hash})"

    # ------------------------------------------------------------------ validation
    def check_q(self, q: Tensor, what: str = "q") -> Tensor:
        """Validate joint vectors: a float tensor (..., n), all finite. Returns ``q``."""
        if not isinstance(q, Tensor):
            raise TypeError(f"{what} must be a torch.Tensor, got {type(q).__name__}")
        if not q.is_floating_point():
            raise ValueError(f"{what} must be a float tensor, got dtype {q.dtype}")
        if q.ndim < 1 or q.shape[-1] != self.dof:
            raise ValueError(f"{what} must have shape (..., {self.dof}), got {tuple(q.shape)}")
        if not bool(torch.isfinite(q).all()):
            bad = (~torch.isfinite(q)).nonzero()[0].tolist()
            raise ValueError(f"{what} has non-finite values (first at index {bad})")
        return q

    def within_limits(self, q: Tensor, tol_rad: float = 1e-9) -> Tensor:
        """q (..., n) [rad] -> (...,) bool: every joint inside its limits (with slack tol_rad)."""
        host = _small_host_array(q)
        if host is not None:
            lo, hi = self.limit_bounds(host.dtype, tol_rad)
            inside = (host >= lo) & (host <= hi)
            return torch.from_numpy(np.asarray(inside.all(axis=-1)))
        lim = self.limits_in(q.dtype, q.device)
        return ((q >= lim[:, 0] - tol_rad) & (q <= lim[:, 1] + tol_rad)).all(dim=-1)

    def clamp(self, q: Tensor) -> Tensor:
        """q (..., n) [rad] -> q clamped into the joint limits."""
        host = _small_host_array(q)
        if host is not None:
            lo, hi = self.limit_bounds(host.dtype)
            # minimum/maximum: np.clip's dispatch costs more than the work on small arrays
            return torch.from_numpy(np.maximum(np.minimum(host, hi), lo))
        lim = self.limits_in(q.dtype, q.device)
        return torch.maximum(torch.minimum(q, lim[:, 1]), lim[:, 0])

    def wrap(self, q: Tensor, dim: int = -1) -> Tensor:
        """Map each angle to its 2π-equivalent inside the limits when one exists, else clamp.

        q (..., n) [rad] -> (..., n) [rad] (joints along ``dim``; ``dim=0`` for (n, N) columns). A
        Newton step that carries a joint past +π lands on the same physical pose at -π instead of
        sticking at the limit.
        """
        lim = self._consts(q.dtype, q.device).limits
        shape = [1] * q.ndim
        shape[dim] = self.dof
        lo, hi = lim[:, 0].reshape(shape), lim[:, 1].reshape(shape)
        wrapped = lo + torch.remainder(q - lo, 2 * math.pi)
        inside = (q >= lo) & (q <= hi)
        q = torch.where(inside | (wrapped > hi), q, wrapped)
        return torch.maximum(torch.minimum(q, hi), lo)

    # ------------------------------------------------------------------ sampling
    def sample_q(
        self,
        n: int,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = _F64,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """n joint vectors uniform within the limits: (n, dof) [rad]."""
        if int(n) < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        device = (
            torch.device(device)
            if device is not None
            else (generator.device if generator is not None else torch.device("cpu"))
        )
        u = torch.rand(int(n), self.dof, generator=generator, dtype=dtype, device=device)
        lim = self.limits.to(device=device, dtype=dtype)
        return lim[:, 0] + u * (lim[:, 1] - lim[:, 0])

    # ------------------------------------------------------------------ kernels
    # Two layouts of the same product, both held to pytorch-kinematics by the tests: small batches
    # are bound by per-op overhead, so they take few ops on (N, 4, 4) matrices; large batches are
    # bound by memory traffic, where batched 4x4 products are slow, so they run on columns laid out
    # (4, 3, N) (each column of the 3x4 transform a contiguous (3, N) block, the fixed factor one
    # GEMM), in chunks that stay in cache.
    SMALL_N = 512
    CHUNK_N = 65536

    def _consts(self, dtype: torch.dtype, device: torch.device) -> _Consts:
        key = (dtype, device)
        hit = self._cache.get(key)
        if hit is None:
            pre, mc, ms, m0 = (
                t.to(device=device, dtype=dtype) for t in (self._pre, self._mc, self._ms, self._m0)
            )
            post_t = (mc + m0).transpose(1, 2).contiguous()  # (n, 4, 4) P_i^T
            pre_cols = pre[:3].T.reshape(4, 3, 1).contiguous()  # (4, 3, 1) columns of P_0
            sign = torch.tensor([1.0, -1.0], dtype=dtype, device=device)[:, None, None]
            limits = self.limits_in(dtype, device)
            hit = _Consts(pre, mc, ms, m0, post_t, pre_cols, sign, limits)
            self._cache[key] = hit
        return hit

    def _frames_mat(self, q: Tensor) -> list[Tensor]:
        """q (N, n) -> n + 1 transforms (N, 4, 4): frame k is the pose just before joint k+1's
        rotation (its z column is that joint's axis); frame n is the flange."""
        k = self._consts(q.dtype, q.device)
        pre, mc, ms, m0 = k.pre, k.mc, k.ms, k.m0
        c, s = _cos_sin(q)
        c, s = c[..., None, None], s[..., None, None]
        a = (c * mc + s * ms + m0).unbind(1)  # n x (N, 4, 4): Rz(q_i) · P_i
        t = pre.expand(q.shape[0], 4, 4)
        frames = [t]
        for a_i in a:
            t = torch.bmm(t, a_i)  # bmm skips matmul's broadcasting logic: tiny batches
            frames.append(t)
        return frames

    def _chain_cols(self, qt: Tensor, keep_frames: bool) -> tuple[Tensor, list[Tensor]]:
        """qt (n, N) -> flange columns (4, 3, N), and the pre-joint columns (4, 3, N) of every
        joint when keep_frames (column 2 = joint axis, column 3 = joint origin)."""
        n_rows = qt.shape[1]
        k = self._consts(qt.dtype, qt.device)
        post_t, cols, sign = k.post_t, k.pre_cols, k.sign
        c, s = _cos_sin(qt)
        c, s = c[:, None, None], s[:, None, None]  # (n, 1, 1, N)
        t = cols.expand(4, 3, n_rows)
        frames = []
        for i in range(self.dof):
            if keep_frames:
                frames.append(t)
            xy = t[:2]
            # columns of T · Rz(q): [x', y'] = c [x, y] + s [y, -x]; z and p unchanged
            u = torch.cat([c[i] * xy + s[i] * (xy.flip(0) * sign), t[2:].expand(2, 3, n_rows)])
            t = (post_t[i] @ u.reshape(4, 3 * n_rows)).reshape(4, 3, n_rows)
        return t, frames

    def fk_jacobian_cols(self, qt: Tensor) -> tuple[Tensor, Tensor]:
        """Structure-of-arrays FK + Jacobian for solver loops, no validation.

        Args:
            qt: (n, N) [rad] joint vectors as columns.

        Returns:
            flange (4, 3, N): the columns x, y, z (rotation) and p (position [m]) of each pose;
            jac (6, n, N): the geometric Jacobian [v; ω], batch last.
        """
        if qt.shape[1] <= self.SMALL_N:
            # few rows: per-op overhead dominates, and the matrix path has a quarter of the ops
            pose, jac = self.fk_jacobian_unchecked(qt.T)
            return pose[:, :3, :].permute(2, 1, 0), jac.permute(1, 2, 0)
        t, frames = self._chain_cols(qt, True)
        z = torch.stack([f[2] for f in frames], dim=1)  # (3, n, N) joint axes
        d = t[3][:, None] - torch.stack([f[3] for f in frames], dim=1)  # (3, n, N) joint->flange
        return t, torch.cat([_cross(z, d, dim=0), z])

    def _chunked(self, fn, q: Tensor):
        if q.shape[0] <= self.CHUNK_N:
            return fn(q)
        parts = [fn(chunk) for chunk in q.split(self.CHUNK_N)]
        if isinstance(parts[0], tuple):
            return tuple(torch.cat(p) for p in zip(*parts))
        return torch.cat(parts)

    @staticmethod
    def _cols_to_pose(t: Tensor) -> Tensor:
        """(4, 3, N) columns -> (N, 4, 4) homogeneous transforms."""
        top = t.permute(2, 1, 0)  # (N, 3, 4)
        bottom = torch.zeros_like(top[:, :1])
        bottom[..., 3] = 1.0
        return torch.cat([top, bottom], dim=1)

    def fk_unchecked(self, q: Tensor) -> Tensor:
        """q (N, n) [rad] -> (N, 3) [m], no validation."""
        if q.shape[0] <= self.SMALL_N:
            return self._frames_mat(q)[-1][:, :3, 3]
        return self._chunked(lambda x: self._chain_cols(x.T, False)[0][3].T, q)

    def fk_pose_unchecked(self, q: Tensor) -> Tensor:
        """q (N, n) [rad] -> (N, 4, 4) flange poses, no validation."""
        if q.shape[0] <= self.SMALL_N:
            return self._frames_mat(q)[-1]
        return self._chunked(lambda x: self._cols_to_pose(self._chain_cols(x.T, False)[0]), q)

    def fk_jacobian_unchecked(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """q (N, n) [rad] -> pose (N, 4, 4), geometric Jacobian (N, 6, n) [v; ω] in the base
        frame, no validation. Column i is [z_i x (p_ee - p_i); z_i]."""
        if q.shape[0] <= self.SMALL_N:
            frames = self._frames_mat(q)
            stacked = torch.stack(frames[:-1], dim=1)  # (N, n, 4, 4)
            z, p = stacked[:, :, :3, 2], stacked[:, :, :3, 3]  # (N, n, 3) axes, origins
            pose = frames[-1]
            jv = torch.linalg.cross(z, pose[:, None, :3, 3] - p, dim=-1)
            return pose, torch.cat([jv, z], dim=-1).transpose(1, 2)
        return self._chunked(self._fk_jacobian_batch_first, q)

    def _fk_jacobian_batch_first(self, q: Tensor) -> tuple[Tensor, Tensor]:
        t, jac = self.fk_jacobian_cols(q.T)
        return self._cols_to_pose(t), jac.permute(2, 0, 1)

    # ------------------------------------------------------------------ public API
    def _flat(self, q: Tensor) -> tuple[Tensor, tuple[int, ...]]:
        self.check_q(q)
        return q.reshape(-1, self.dof), q.shape[:-1]

    def fk(self, q: Tensor) -> Tensor:
        """Flange positions. q (..., n) [rad] -> (..., 3) [m]."""
        flat, batch = self._flat(q)
        return self.fk_unchecked(flat).reshape(*batch, 3)

    def fk_pose(self, q: Tensor) -> Tensor:
        """Flange poses. q (..., n) [rad] -> (..., 4, 4) homogeneous transforms [m]."""
        flat, batch = self._flat(q)
        return self.fk_pose_unchecked(flat).reshape(*batch, 4, 4)

    def frames(self, q: Tensor) -> Tensor:
        """Every joint frame and the flange: q (..., n) [rad] -> (..., n + 1, 4, 4).

        Frame k < n is the pose just before joint k+1's rotation (its z column is that joint's
        axis, its origin a point on it); frame n is the flange. For drawing the arm.
        """
        flat, batch = self._flat(q)
        return torch.stack(self._frames_mat(flat), dim=1).reshape(*batch, self.dof + 1, 4, 4)

    def jacobian(self, q: Tensor, part: str = "full") -> Tensor:
        """Geometric Jacobian of the flange in the base frame.

        Args:
            q: (..., n) [rad].
            part: ``"full"`` -> (..., 6, n) rows [v; ω]; ``"pos"`` -> (..., 3, n) [m/rad];
                ``"rot"`` -> (..., 3, n) [rad/rad].
        """
        rows = {"full": slice(0, 6), "pos": slice(0, 3), "rot": slice(3, 6)}
        if part not in rows:
            raise ValueError(f"part must be one of {sorted(rows)}, got {part!r}")
        flat, batch = self._flat(q)
        jac = self.fk_jacobian_unchecked(flat)[1][:, rows[part]]
        return jac.reshape(*batch, jac.shape[1], self.dof)

    def fk_pk(self, q: Tensor) -> Tensor:
        """Flange poses through pytorch-kinematics (slow: the oracle). q (N, n) -> (N, 4, 4)."""
        self.check_q(q)
        chain = self.chain
        if chain.dtype != q.dtype or torch.device(chain.device) != q.device:
            chain = self.chain.to(dtype=q.dtype, device=q.device)
        return chain.forward_kinematics(q.reshape(-1, self.dof)).get_matrix()


def _small_host_array(t: Tensor, max_numel: int = 65536) -> np.ndarray | None:
    """A numpy view of a small float CPU tensor off the autograd graph, else None.

    Small-batch bookkeeping (limit checks, clamps) costs a few numpy calls instead of torch ops,
    whose fixed cost of microseconds each dominates a one-target solve.
    """
    if (
        t.device.type == "cpu"
        and t.dtype in (torch.float64, torch.float32)
        and not t.requires_grad
        and t.numel() <= max_numel
    ):
        return t.numpy()
    return None


def _cross(a: Tensor, b: Tensor, dim: int) -> Tensor:
    """Cross product along ``dim`` (size 3) by slicing: cheaper than linalg.cross on strided
    batch-last layouts."""
    a0, a1, a2 = a.unbind(dim)
    b0, b1, b2 = b.unbind(dim)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=dim)


def _cos_sin(x: Tensor) -> tuple[Tensor, Tensor]:
    """cos and sin of joint angles x. Float64 on the CPU off the autograd graph goes through
    numpy's libm: torch's multi-threaded float64 cos was seen off by up to 1e-8 in some
    processes (about one in fifteen, depending on how its threads started), where FK must hold
    pytorch-kinematics to 1e-12 m."""
    if x.dtype == torch.float64 and x.device.type == "cpu" and not x.requires_grad:
        a = x.numpy()
        return torch.from_numpy(np.cos(a)), torch.from_numpy(np.sin(a))
    return torch.cos(x), torch.sin(x)

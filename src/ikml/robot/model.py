"""The robot model: a pytorch-kinematics chain compiled into a fast batched kernel.

pytorch-kinematics (pk) is the source of truth for the kinematic structure: every `Robot` holds a
float64 ``pk.SerialChain``. Its generic tree FK is slow for the hot loops of IK (many small ops per
frame), so the chain is compiled once into a product of fixed transforms and z-axis rotations,

    T(q) = P_0 · J_1(q_1) · P_1 · J_2(q_2) · ... · J_n(q_n) · P_n,

where every joint axis is rotated onto z by folding a constant rotation into its neighbours, and
J_i is Rz(q_i) for a revolute (or continuous) joint and Tz(q_i) for a prismatic one. Each factor
``J_i(q_i) · P_i`` is linear in a pair (c_i, s_i): (cos q_i, sin q_i) for a revolute joint, (1,
q_i) for a prismatic one (``Tz(q) · P = P + q · Dz · P``), so one product serves both kinds. A
mimic joint is not a variable: its value is ``multiplier · q_source + offset``, and its Jacobian
column adds into its source's. Small batches take the product as n
batched 4x4 matrix products (few ops: per-op overhead dominates); large ones on the transform's
columns laid out (4, 3, N), one GEMM per joint, in cache-sized chunks (memory traffic dominates).
The tests hold both paths to pk to 1e-12 m.

Folding the chain into the product is `ikml.robot.compile`; the torch kernels of both layouts
are `ikml.robot.kinematics` (bound as `Robot`'s methods). Building a robot (DH tables, URDF
files, configs by name) is `ikml.robot.build`.

Units: metres and radians throughout; millimetres and degrees only in the builders' arguments
(configs) and in reports.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence

import numpy as np
import pytorch_kinematics as pk
import torch
from torch import Tensor

from ikml.robot import kinematics as _kin
from ikml.robot.compile import (
    PRISMATIC,
    REVOLUTE,
    compile_chain,
    factor_matrices,
    serial_copy,
    t3d,
)
from ikml.robot.kinematics import Consts, small_host_array

__all__ = ["PRISMATIC", "REVOLUTE", "Robot"]

_F64 = torch.float64
_TORCH_OF = {np.dtype(np.float32): torch.float32, np.dtype(np.float64): torch.float64}



class Robot:
    """A serial arm of revolute, continuous and prismatic joints: FK, poses and geometric
    Jacobians, batched.

    Build one with `ikml.robot.load_robot`, `ikml.robot.from_dh` or `ikml.robot.from_urdf`.
    All methods take joint vectors ``q (..., n)`` of any float dtype and device ([rad] for
    revolute joints, [m] for prismatic ones: `is_prismatic`) and return results in the same dtype
    and on the same device. ``n`` = `dof` counts the variables: a mimic joint follows its source
    and is not one. The public methods validate their input; the ``*_unchecked`` kernels skip
    validation (no host sync) and are what solvers call inside their loops.

    Args:
        chain: the pytorch-kinematics serial chain (float64), the source of truth.
        name: short identifier used in artefact paths (``datasets/<name>/...``).
        limits_rad: (n, 2) limits of the variables [rad | m]; infinite limits of a revolute
            joint become [-pi, pi] (a prismatic joint needs finite ones).
        source: a JSON-able description of where the robot came from (hashed into ``hash``).
        mimic: ``{joint: (source_joint, multiplier, offset)}``: chain joints driven by another
            chain joint, ``q_joint = multiplier · q_source + offset`` (offset [rad | m]).
        continuous: names of continuous joints: angles that wrap (their distances in
            `joint_delta` take the short way round); their limits are usually [-pi, pi].
    """

    def __init__(
        self,
        chain: pk.SerialChain,
        name: str,
        limits_rad: Tensor | np.ndarray | Sequence[Sequence[float]],
        source: dict | None = None,
        *,
        mimic: Mapping[str, tuple[str, float, float]] | None = None,
        continuous: Sequence[str] = (),
    ) -> None:
        self.chain = chain
        self.name = str(name)
        self.source = dict(source or {})
        pre, post, kinds, names = compile_chain(chain)
        self._link_mimic(names, kinds, dict(mimic or {}))
        unknown = sorted(set(continuous) - set(self.joint_names))
        if unknown:
            raise ValueError(
                f"robot {name!r}: continuous joints {unknown} are not variables of the chain "
                f"{self.joint_names}"
            )
        self.is_prismatic = np.array(
            [kinds[i] == PRISMATIC for i in self._active], dtype=bool
        )
        self.is_prismatic.setflags(write=False)
        self.is_continuous = np.array([j in set(continuous) for j in self.joint_names], bool)
        self.is_continuous.setflags(write=False)
        limits = torch.as_tensor(np.asarray(limits_rad, dtype=np.float64), dtype=_F64)
        if limits.shape != (self.dof, 2):
            raise ValueError(
                f"robot {name!r}: limits must be ({self.dof}, 2) for {self.dof} joints "
                f"{self.joint_names}, got {tuple(limits.shape)}"
            )
        bad = [
            f"{j}: {lim}"
            for j, lim, pris in zip(self.joint_names, limits.tolist(), self.is_prismatic)
            if math.isnan(lim[0]) or math.isnan(lim[1]) or lim[0] >= lim[1]
            or (pris and not (math.isfinite(lim[0]) and math.isfinite(lim[1])))
        ]  # fmt: skip
        if bad:
            raise ValueError(
                f"robot {name!r}: every joint needs finite-or-infinite lower < upper (prismatic "
                f"joints finite ones, in m), got {'; '.join(bad)}"
            )
        self.limits = torch.where(
            torch.isfinite(limits), limits, torch.tensor([-math.pi, math.pi], dtype=_F64)
        )
        self._pre = torch.as_tensor(pre, dtype=_F64)  # (4, 4) P_0
        post_t = torch.as_tensor(np.stack(post), dtype=_F64)  # (m, 4, 4) P_1..P_m
        self._kinds = np.asarray(kinds, dtype=np.int64)
        # the masks as tensors once: the hot paths move them to a device, nothing more
        self._slides_t = torch.from_numpy(self._kinds == PRISMATIC)  # (m,) physical joints
        self._pris_t = torch.from_numpy(self.is_prismatic.copy())  # (n,) variables
        self._cont_t = torch.from_numpy(self.is_continuous.copy())  # (n,)
        self._mc, self._ms, self._m0 = factor_matrices(post_t, self._slides_t)
        self._cache: dict[tuple[torch.dtype, torch.device], Consts] = {}
        self._kernel_cache: dict[np.dtype, tuple[np.ndarray, ...]] = {}
        self._bounds_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._derived: dict[tuple, Robot] = {}
        self._hash: str | None = None
        #: the hash of the robot this one is a limits-only copy of (`with_limits`), else None:
        #: the same chain, so a learned model of that robot predicts for this one too
        self.limits_of: str | None = None

    # ------------------------------------------------------------------ construction
    def _link_mimic(
        self, names: list[str], kinds: list[int], mimic: dict[str, tuple[str, float, float]]
    ) -> None:
        """The variables (the chain's joints that mimic none) and, per physical joint, the
        variable it follows, with multiplier and offset."""
        for joint, spec in mimic.items():
            if joint not in names:
                raise ValueError(
                    f"robot {self.name!r}: mimic joint {joint!r} is not a movable joint of the "
                    f"chain {names}"
                )
            src = spec[0]
            if src not in names or src in mimic:
                raise ValueError(
                    f"robot {self.name!r}: joint {joint!r} mimics {src!r}, which is not a "
                    f"variable of the chain (a joint of the chain that mimics no other); fix it "
                    f"with robot.fixed_joints={{{joint}: value}} or end the chain before it"
                )
            if kinds[names.index(src)] != kinds[names.index(joint)]:
                raise ValueError(
                    f"robot {self.name!r}: mimic joint {joint!r} and its source {src!r} are of "
                    f"different kinds (revolute / prismatic)"
                )
        self._active = [i for i, j in enumerate(names) if j not in mimic]
        self.dof = len(self._active)
        self.joint_names = [names[i] for i in self._active]
        self.physical_joint_names = list(names)
        col = {names[i]: c for c, i in enumerate(self._active)}
        src = np.empty(len(names), dtype=np.int64)
        mult = np.ones(len(names), dtype=np.float64)
        off = np.zeros(len(names), dtype=np.float64)
        for i, j in enumerate(names):
            if j in mimic:
                s, m, o = mimic[j]
                src[i], mult[i], off[i] = col[s], float(m), float(o)
                if not (math.isfinite(mult[i]) and math.isfinite(off[i])):
                    raise ValueError(
                        f"robot {self.name!r}: mimic joint {j!r} has a non-finite multiplier "
                        f"or offset: {m}, {o}"
                    )
            else:
                src[i] = col[j]
        self._src, self._mult, self._off = src, mult, off
        self.mimic = {j: (mimic[j][0], float(mimic[j][1]), float(mimic[j][2])) for j in mimic}
        self._identity = not mimic
        self._src_t = torch.as_tensor(src)

    # ------------------------------------------------------------------ properties
    @property
    def hash(self) -> str:
        """Short digest of the kinematic parameters, joint kinds, couplings and limits: changes
        iff the robot does."""
        if self._hash is None:
            h = hashlib.sha256()
            for t in (self._pre, self._mc, self._ms, self._m0, self.limits):
                h.update(np.round(t.numpy(), 12).tobytes())
            if not self._identity or self.is_continuous.any():
                # revolute-only arms without couplings keep the digest they always had
                # (their datasets and checkpoints stay valid)
                for arr in (self._src, np.round(self._mult, 12), np.round(self._off, 12),
                            self.is_continuous):  # fmt: skip
                    h.update(np.ascontiguousarray(arr).tobytes())
            self._hash = h.hexdigest()[:16]
        return self._hash

    @property
    def joint_kinds(self) -> list[str]:
        """Per variable: ``"revolute"``, ``"continuous"`` or ``"prismatic"``."""
        return [
            "prismatic" if p else ("continuous" if c else "revolute")
            for p, c in zip(self.is_prismatic, self.is_continuous)
        ]

    @property
    def shoulder_m(self) -> Tensor:
        """(3,) [m] origin of the second joint's frame at q = 0: the workspace sphere's centre."""
        q0 = torch.zeros(1, self.dof, dtype=_F64)
        frames = self._frames_mat(q0)
        return frames[1][0, :3, 3] if len(frames) > 2 else self._pre[:3, 3]

    @property
    def reach_m(self) -> float:
        """Upper bound on the shoulder-to-flange distance [m] (d3 + d5 + d7 for the iiwa): the
        links' lengths plus the longest travel of every prismatic joint after the first."""
        post = torch.where(
            self._slides_t[:, None, None], self._mc, self._m0 + self._mc
        )  # P_i
        links = float(torch.linalg.norm(post[1:, :3, 3], dim=-1).sum())
        travel = 0.0
        for i in range(1, len(self._kinds)):
            if self._kinds[i] == PRISMATIC:
                lo, hi = self.limits[self._src[i]].tolist()
                m, o = self._mult[i], self._off[i]
                travel += max(abs(m * lo + o), abs(m * hi + o))
        return links + travel

    def fk_factors(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The compiled chain, float64: P_0 (4, 4) and Mc, Ms, M0 (m, 4, 4) with
        ``T(q) = P_0 · Π_i (c_i · Mc_i + s_i · Ms_i + M0_i)`` over the physical joints, where
        (c_i, s_i) = (cos q_i, sin q_i) for revolute joints and (1, q_i) for prismatic ones.
        For FK outside torch."""
        return self._pre.clone(), self._mc.clone(), self._ms.clone(), self._m0.clone()

    def kernel_chain(self, dtype: np.dtype | type = np.float64) -> tuple[np.ndarray, ...]:
        """The chain for the compiled kernels (`ikml.kernels`): C-contiguous numpy arrays in
        ``dtype``, cached, read-only:

        - ``pre (3, 4)``: P_0's top rows;
        - ``post (m, 4, 4)``: per physical joint i, rows 0-2 the top rows of P_i, row 3 the
          joint's descriptor ``[kind, variable, multiplier, offset]`` (kind `REVOLUTE` or
          `PRISMATIC`; the joint's value is ``multiplier · q[variable] + offset``);
        - ``limits (n, 3)``: per variable ``[lower, upper, period]`` [rad | m], period 2π for
          angles (a step past a limit lands on the 2π twin inside when there is one) and 0 for
          prismatic joints (clamped).
        """
        key = np.dtype(dtype)
        hit = self._kernel_cache.get(key)
        if hit is None:
            p_i = torch.where(
                self._slides_t[:, None, None],
                self._mc,
                self._mc + self._m0,
            )  # Cz + Ez = I: P_i itself
            post = p_i.clone()
            post[:, 3, 0] = torch.as_tensor(self._kinds, dtype=_F64)
            post[:, 3, 1] = torch.as_tensor(self._src, dtype=_F64)
            post[:, 3, 2] = torch.as_tensor(self._mult)
            post[:, 3, 3] = torch.as_tensor(self._off)
            lim = self.limits_in(_TORCH_OF.get(key, _F64)).to(_F64)
            period = torch.as_tensor(np.where(self.is_prismatic, 0.0, 2 * math.pi))
            hit = tuple(
                np.ascontiguousarray(t.numpy(), dtype=key)
                for t in (self._pre[:3], post, torch.cat([lim, period[:, None]], dim=1))
            )
            for arr in hit:
                arr.setflags(write=False)
            self._kernel_cache[key] = hit
        return hit

    # ------------------------------------------------------------------ derived robots
    def with_limits(self, limits_rad: Tensor | np.ndarray | Sequence[Sequence[float]]) -> Robot:
        """This robot with other limits (n, 2) [rad | m] (e.g. shrunk by a margin): same chain,
        its own hash. Cached per limits."""
        lim = np.asarray(limits_rad, dtype=np.float64)
        key = ("limits", lim.tobytes(), lim.shape)
        hit = self._derived.get(key)
        if hit is None:
            hit = self._derive(self.chain, lim, self.name, {"limits_rad": lim.tolist()})
            hit.limits_of = self.limits_of or self.hash
            self._derived[key] = hit
        return hit

    def with_tool(self, tool_offset: Tensor | np.ndarray) -> Robot:
        """This robot whose flange is a tool frame ``tool_offset`` (4, 4) [m] after the end link
        (a fixed frame appended to the chain). Cached per matrix; named ``<name>+tool<digest>``
        so its artefacts never mix with the bare arm's."""
        t = np.asarray(tool_offset.detach().cpu() if isinstance(tool_offset, Tensor)
                       else tool_offset, dtype=np.float64)  # fmt: skip
        if t.shape != (4, 4) or not np.isfinite(t).all():
            raise ValueError(f"tool_offset must be a finite (4, 4) transform, got {t.shape}")
        key = ("tool", t.tobytes())
        hit = self._derived.get(key)
        if hit is None:
            digest = hashlib.sha256(np.round(t, 12).tobytes()).hexdigest()[:8]
            end = self.chain._serial_frames[-1]
            tool = pk.Frame(
                f"{end.name}_tool", joint=pk.Joint(f"{end.name}_tool_fixed", offset=t3d(t))
            )
            frames = [*self.chain._serial_frames, tool]
            chain = serial_copy(self.chain, frames)
            hit = self._derive(
                chain, self.limits.numpy(), f"{self.name}+tool{digest}",
                {"tool_offset": t.tolist()},
            )  # fmt: skip
            self._derived[key] = hit
        return hit

    def _derive(self, chain, limits: np.ndarray, name: str, change: dict) -> Robot:
        src = {**self.source, "derived_from": self.name, **change}
        return Robot(
            chain, name, limits, src, mimic=self.mimic,
            continuous=[j for j, c in zip(self.joint_names, self.is_continuous) if c],
        )  # fmt: skip

    def full_q(self, q: Tensor) -> Tensor:
        """The variables q (..., n) -> every physical joint's value (..., m) (mimic joints
        follow their sources): what pytorch-kinematics' chain takes."""
        if self._identity:
            return q
        mult = torch.as_tensor(self._mult, dtype=q.dtype, device=q.device)
        off = torch.as_tensor(self._off, dtype=q.dtype, device=q.device)
        return q[..., self._src_t.to(q.device)] * mult + off

    def joint_delta(self, q: Tensor | np.ndarray, q_ref: Tensor | np.ndarray):
        """q - q_ref (..., n), the short way round on continuous joints (in [-π, π)): the
        joint-space difference every distance (closest, paths, distinct solutions) is taken
        on. Numpy in, numpy out; tensors in, a tensor out."""
        d = q - q_ref
        if not self.is_continuous.any():
            return d
        if isinstance(d, Tensor):
            mask = self._cont_t.to(d.device)
            return torch.where(mask, torch.remainder(d + math.pi, 2 * math.pi) - math.pi, d)
        return np.where(self.is_continuous, np.remainder(d + math.pi, 2 * math.pi) - math.pi, d)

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
        host = small_host_array(q)
        if host is not None:
            lo, hi = self.limit_bounds(host.dtype, tol_rad)
            inside = (host >= lo) & (host <= hi)
            return torch.from_numpy(np.asarray(inside.all(axis=-1)))
        lim = self.limits_in(q.dtype, q.device)
        return ((q >= lim[:, 0] - tol_rad) & (q <= lim[:, 1] + tol_rad)).all(dim=-1)

    def clamp(self, q: Tensor) -> Tensor:
        """q (..., n) [rad] -> q clamped into the joint limits."""
        host = small_host_array(q)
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
        sticking at the limit. Prismatic joints [m] are clamped.
        """
        lim = self._consts(q.dtype, q.device).limits
        shape = [1] * q.ndim
        shape[dim] = self.dof
        lo, hi = lim[:, 0].reshape(shape), lim[:, 1].reshape(shape)
        wrapped = lo + torch.remainder(q - lo, 2 * math.pi)
        inside = (q >= lo) & (q <= hi)
        keep = inside | (wrapped > hi)
        if self.is_prismatic.any():  # lengths have no 2π twin
            keep = keep | self._pris_t.to(q.device).reshape(shape)
        q = torch.where(keep, q, wrapped)
        return torch.maximum(torch.minimum(q, hi), lo)

    # ------------------------------------------------------------------ sampling
    def sample_q(
        self,
        n: int,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = _F64,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """n joint vectors uniform within the limits: (n, dof) [rad | m]."""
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
    # Two layouts of the same product (`ikml.robot.kinematics`): (N, 4, 4) matrices up to SMALL_N
    # rows, where per-op overhead dominates; columns (4, 3, N) above, in chunks of CHUNK_N rows.
    SMALL_N = 512
    CHUNK_N = 65536

    # the kernels (`ikml.robot.kinematics`), bound as methods
    _consts = _kin.consts
    _motion = _kin.motion
    _to_variables = _kin.to_variables
    _columns = _kin.columns
    _frames_mat = _kin.frames_mat
    _chain_cols = _kin.chain_cols
    _cols_to_pose = staticmethod(_kin.cols_to_pose)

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
        z = torch.stack([f[2] for f in frames], dim=1)  # (3, m, N) joint axes
        p = torch.stack([f[3] for f in frames], dim=1)  # (3, m, N) joint origins
        return t, self._to_variables(self._columns(z, p, t[3][:, None], dim=0, joint_dim=1), dim=1)

    def _chunked(self, fn, q: Tensor):
        if q.shape[0] <= self.CHUNK_N:
            return fn(q)
        parts = [fn(chunk) for chunk in q.split(self.CHUNK_N)]
        if isinstance(parts[0], tuple):
            return tuple(torch.cat(p) for p in zip(*parts))
        return torch.cat(parts)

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
        frame, no validation. Column i is [z_i x (p_ee - p_i); z_i] (revolute) or [z_i; 0]
        (prismatic), a mimic joint's column (times its multiplier) added to its source's."""
        if q.shape[0] <= self.SMALL_N:
            frames = self._frames_mat(q)
            stacked = torch.stack(frames[:-1], dim=1)  # (N, n, 4, 4)
            z, p = stacked[:, :, :3, 2], stacked[:, :, :3, 3]  # (N, m, 3) axes, origins
            pose = frames[-1]
            cols = self._columns(z, p, pose[:, None, :3, 3], dim=-1, joint_dim=1)  # (N, m, 6)
            return pose, self._to_variables(cols.transpose(1, 2), dim=2)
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
        """Every joint frame and the flange: q (..., n) -> (..., m + 1, 4, 4), m physical joints
        (m = n unless some joints mimic others).

        Frame k < m is the pose just before physical joint k+1's motion (its z column is that
        joint's axis, its origin a point on it); frame m is the flange. For drawing the arm.
        """
        flat, batch = self._flat(q)
        m = len(self._kinds)
        return torch.stack(self._frames_mat(flat), dim=1).reshape(*batch, m + 1, 4, 4)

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
        """Flange poses through pytorch-kinematics (slow: the oracle). q (N, n) -> (N, 4, 4);
        mimic joints get their values from `full_q`."""
        self.check_q(q)
        chain = self.chain
        if chain.dtype != q.dtype or torch.device(chain.device) != q.device:
            chain = self.chain.to(dtype=q.dtype, device=q.device)
        return chain.forward_kinematics(self.full_q(q.reshape(-1, self.dof))).get_matrix()



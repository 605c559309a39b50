"""The FFNN's training losses (``model.loss``), on the standardised network output z.

- ``mse``: joint-space mean squared error of the standardised joint vector, the paper's choice.
  For a redundant arm one position has a continuum of joint solutions, so the MSE optimum is their
  mean, which is generally not a solution at all.
- ``fk``: the flange position error of FK(predicted q) [m], by `ikml.scoring.pose_errors` (its torch
  path: differentiable, in the network's float32), plus a penalty for leaving the joint limits.
  Any one solution is optimal, so the net is free to pick a consistent branch instead of
  averaging branches. A pose net (``inputs="pose"``) adds ``rot_weight`` times the geodesic
  rotation error [rad] of FK(predicted q) against the target orientation (`geodesic_rad`).
- ``refined``: the pose error *after* ``refine_steps`` unrolled LM steps from the prediction
  (`ikml.lsq.unrolled_lm`, on the autograd graph), so the net only has to land in a basin of
  attraction of the refiner, not on a solution. With ``hypotheses = M > 1`` heads, the loss is
  the minimum over the heads (winner takes all), so the heads spread over the arm's branches;
  ``mean_weight`` x the mean over all heads keeps every head trained. Plus ``seed_weight`` x the
  winning seed's own error and the limit penalty of every head. Optionally (issue 24)
  ``self_collision_weight`` x the mean over the heads of relu(``self_collision_margin_m`` -
  d_self(q_head)) [m], d_self the minimum signed distance over the robot's self-collision pairs
  of its sphere model (`SelfCollisionHinge`): heads that land in collision-free basins. Off
  (weight 0) the loss is the one without it, bit for bit: the term is not computed.

Each loss is ``loss(host, z_pred, q_true, x) -> scalar``: ``host`` is what a loss reads of the
module that trains (`LossHost`; `ikml.models.training.FFNNModule` is one), z_pred (B, M n) the
net's output, q_true (B, n) [rad], ``x`` (B, D) the input features (positions, or pose features
that `ikml.models.base.pose_from_features` turns back into the target poses).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from ikml.cache import KeyedCache
from ikml.lsq import unrolled_lm
from ikml.models.base import pose_from_features
from ikml.options import option_float, option_int
from ikml.robot import Robot
from ikml.scoring import pose_errors

__all__ = [
    "LOSSES",
    "LossHost",
    "LossOptions",
    "SelfCollisionHinge",
    "fk_loss",
    "geodesic_rad",
    "limit_penalty",
    "mse_loss",
    "pose_error_m",
    "refined_loss",
    "self_collision_hinge",
    "self_collision_penalty",
]

_NORM_EPS_M2 = 1e-14  # (0.1 µm)^2: the position error's square root stays differentiable at 0


class LossHost(Protocol):
    """What a loss reads of the module that trains (`ikml.models.training.FFNNModule`)."""

    robot: Robot | None
    inputs: str  # "position" or "pose"
    rot_weight: float  # the loss's current metres per radian (warm-up included)
    limits: Tensor  # (n, 2) [rad]
    hparams: Any  # limit_weight, hypotheses, refine_steps, seed_weight, self_collision_weight, ...

    def encode_q(self, q: Tensor) -> Tensor: ...

    def decode_q(self, z: Tensor) -> Tensor: ...

    def heads(self, z: Tensor) -> Tensor: ...

    def rank_scores(self, z: Tensor) -> Tensor: ...


def limit_penalty(q: Tensor, limits: Tensor) -> Tensor:
    """Mean squared excursion outside the limits [rad^2]; q (B, n), limits (n, 2)."""
    over = torch.relu(q - limits[:, 1]) + torch.relu(limits[:, 0] - q)
    return (over**2).sum(dim=-1).mean()


def geodesic_rad(r: Tensor, r_target: Tensor, eps: float = 1e-12) -> Tensor:
    """The geodesic angle between rotations r, r_target (B, 3, 3) [rad], in a form whose
    gradient stays finite at 0 and π.

    The angle `ikml.scoring.pose_errors` reports, acos((tr(R_tᵀR) - 1) / 2), has an infinite
    derivative where the error vanishes, and in float32 the cosine rounds to exactly 1 below
    ~3e-4 rad, so one well-predicted row would make a NaN gradient. Here the angle is
    atan2(sin, cos), with sin from the skew part of R_tᵀR (smoothed by ``eps``).
    """
    rel = r_target.transpose(1, 2) @ r  # (B, 3, 3)
    cos = 0.5 * (rel.diagonal(dim1=1, dim2=2).sum(dim=1) - 1.0)
    skew = torch.stack(
        [rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]],
        dim=1,
    )
    sin = 0.5 * torch.sqrt((skew * skew).sum(dim=1) + eps)
    return torch.atan2(sin, cos)


def pose_error_m(robot: Robot, q: Tensor, targets: Tensor, rot_weight: float) -> Tensor:
    """The training error of q (N, n) [rad] at targets (N, 3) [m] or (N, 4, 4): the position
    error [m] (+ ``rot_weight`` x `geodesic_rad` for poses), (N,), with finite gradients at 0."""
    if targets.ndim == 2:
        d = robot.fk_unchecked(q) - targets
        return torch.sqrt((d * d).sum(dim=-1) + _NORM_EPS_M2)
    pose = robot.fk_pose_unchecked(q)
    d = pose[:, :3, 3] - targets[:, :3, 3]
    err_m = torch.sqrt((d * d).sum(dim=-1) + _NORM_EPS_M2)
    return err_m + rot_weight * geodesic_rad(pose[:, :3, :3], targets[:, :3, :3])


def _robot(host: LossHost, loss: str) -> Robot:
    if host.robot is None:
        raise ValueError(f"model.loss={loss} needs the robot; pass robot= to FFNNModule")
    return host.robot


def mse_loss(host: LossHost, z_pred: Tensor, q_true: Tensor, x: Tensor) -> Tensor:
    """Joint-space MSE in standardised units (the paper's loss)."""
    return torch.mean((z_pred - host.encode_q(q_true)) ** 2)


def fk_loss(host: LossHost, z_pred: Tensor, q_true: Tensor, x: Tensor) -> Tensor:
    """Mean flange position error of FK(q_pred) [m] (pose nets: + rot_weight x the mean
    geodesic rotation error [rad]) + limit_weight x limit excursion [rad^2]."""
    robot = _robot(host, "fk")
    q_pred = host.decode_q(z_pred)
    penalty = host.hparams.limit_weight * limit_penalty(q_pred, host.limits)
    if host.inputs == "position":
        return pose_errors(robot, q_pred, x)[0].mean() + penalty
    target = pose_from_features(x)
    pose = robot.fk_pose_unchecked(q_pred)
    err_m = torch.linalg.norm(pose[:, :3, 3] - target[:, :3, 3], dim=-1)
    rot_rad = geodesic_rad(pose[:, :3, :3], target[:, :3, :3])
    return err_m.mean() + host.rot_weight * rot_rad.mean() + penalty


def refined_errors(host: LossHost, z_pred: Tensor, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(seed error (B, M), error after K LM steps (B, M), seeds (B, M, n) [rad]) of every head,
    errors by `pose_error_m` at the loss's current rotation weight. The seeds are clamped into
    the limits before the steps, as a predictor solver hands them to its refiner; the LM
    residual weighs rotation by the full ``rot_weight`` (the refiner's, not the warm-up's)."""
    robot = _robot(host, "refined")
    hp = host.hparams
    q_seed = host.heads(z_pred)  # (B, M, n)
    b, m, n = q_seed.shape
    targets = x if host.inputs == "position" else pose_from_features(x)
    rep = targets.repeat_interleave(m, dim=0) if m > 1 else targets
    lim = host.limits
    q0 = torch.maximum(torch.minimum(q_seed, lim[:, 1]), lim[:, 0]).reshape(b * m, n)
    q_k = unrolled_lm(robot, q0, rep, hp.refine_steps, hp.refine_k, hp.refine_lambda_min,
                      float(hp.rot_weight))  # fmt: skip
    w = host.rot_weight
    err_0 = pose_error_m(robot, q0, rep, w).reshape(b, m)
    err_k = pose_error_m(robot, q_k, rep, w).reshape(b, m)
    return err_0, err_k, q_seed


def refined_loss(host: LossHost, z_pred: Tensor, q_true: Tensor, x: Tensor) -> Tensor:
    """Mean over targets of the winning head's error after K LM steps [m] (+ mean_weight x the
    mean over all heads, + seed_weight x the winner's seed error) + limit_weight x the limit
    excursion of every head [rad^2] (+ self_collision_weight x `self_collision_penalty` of every
    head [m], where that weight is > 0)."""
    hp = host.hparams
    err_0, err_k, q_seed = refined_errors(host, z_pred, x)
    win = err_k.detach().argmin(dim=1, keepdim=True)  # (B, 1)
    loss = err_k.gather(1, win).mean() + hp.seed_weight * err_0.gather(1, win).mean()
    if err_k.shape[1] > 1 and hp.mean_weight > 0:
        loss = loss + hp.mean_weight * err_k.mean()
    n = q_seed.shape[-1]
    loss = loss + hp.limit_weight * limit_penalty(q_seed.reshape(-1, n), host.limits)
    weight = float(getattr(hp, "self_collision_weight", 0.0))
    if weight > 0:  # off: not computed at all, so the loss is the one without it bit for bit
        margin = float(getattr(hp, "self_collision_margin_m", 0.01))
        loss = loss + weight * self_collision_penalty(host, q_seed, margin)
    rank_w = float(getattr(hp, "rank_weight", 0.0))
    if rank_w > 0:  # each head's predicted log error against its refined error (no gradient)
        scores = host.rank_scores(z_pred)
        loss = loss + rank_w * torch.mean((scores - rank_target(err_k.detach())) ** 2)
    return loss


_RANK_FLOOR_M = 1e-5  # (10 µm) the ranking head's target stops rewarding errors below this


def rank_target(err_m: Tensor) -> Tensor:
    """What the ranking head learns for heads of refined error err_m (B, M) [m]: log(err_m +
    10 µm), the order of the errors, without the converged ones' noise."""
    return torch.log(err_m + _RANK_FLOOR_M)


# ----------------------------------------------------------------------------- self-collision
class SelfCollisionHinge:
    """relu(margin - d_self(q)) [m] of a robot's sphere model (`ikml.collision`), fast enough to
    sit in a training loss, exact wherever it is nonzero.

    d_self(q) is the minimum signed distance over the model's self-collision pairs, what
    `ikml.collision.model.CollisionModel.self_distances` and the self-collision `Scene`'s
    ``min_distances`` report (negative: penetration). Both measure every sphere pair of every
    robot pair on the autograd graph; the hinge is zero (and so is its gradient) wherever d >=
    margin, and within it the hinge depends on the nearest sphere pair only. So everything is
    found off the graph: a broad phase (each body's bounding sphere covers its spheres, so a
    pair's bound gap is <= each of its sphere distances) picks the (row, pair)s that can come
    within the margin, their sphere pairs are measured, and for each row whose minimum is below
    the margin its nearest sphere pair is measured again on the graph: the same value and the
    same gradient (at an exact tie between sphere pairs the oracle's amin splits the gradient,
    this takes the first), at a fraction of the cost (Panda, 4096 configurations, forward and
    backward on one core: ~4x faster than the self-collision `Scene`'s ``min_distances``,
    itself ~2.5x faster than `CollisionModel.self_distances`). The frames are the compiled
    chain's torch FK (`Robot.frames`), in float64; q of any float dtype, the result in q's.
    """

    def __init__(self, robot: Robot) -> None:
        from ikml.collision.pack import collision_scene

        scene = collision_scene(robot, robot, None, True, 0.0)  # raises without a model
        cgeo, pairs = scene.kernel()
        n_s, n_b = int(cgeo[0, 0]), int(cgeo[0, 1])
        sph = cgeo[1 : 1 + n_s]
        bodies = cgeo[1 + n_s : 1 + n_s + n_b]
        f64 = torch.float64
        self.robot = robot
        self.n_pairs = len(pairs)
        self._s_frame = torch.as_tensor(sph[:, 0].astype(np.int64))
        self._s_local = torch.tensor(sph[:, 1:4], dtype=f64)
        self._s_radius = torch.tensor(sph[:, 4], dtype=f64)
        self._b_frame = torch.as_tensor(bodies[:, 0].astype(np.int64))
        self._b_mid = torch.tensor(bodies[:, 1:4], dtype=f64)
        self._b_reach = torch.tensor(bodies[:, 4], dtype=f64)
        self._pa = torch.as_tensor(pairs[:, 0].astype(np.int64))
        self._pb = torch.as_tensor(pairs[:, 1].astype(np.int64))
        # per pair, its sphere pairs (a's sphere, b's sphere), flattened
        span = [(int(b[5]), int(b[6])) for b in bodies]
        self._sphere_pairs = []
        for a, b in pairs.tolist():
            sa, sb = torch.arange(*span[a]), torch.arange(*span[b])
            self._sphere_pairs.append((sa.repeat_interleave(sb.numel()), sb.repeat(sa.numel())))

    @staticmethod
    def _place(frames: Tensor, frame: Tensor, local: Tensor) -> Tensor:
        """Points ``local`` (K, 3) riding on compiled frames ``frame`` (K,) -> (N, K, 3)."""
        f = frames[:, frame]  # (N, K, 4, 4)
        return (f[..., :3, :3] @ local[:, :, None])[..., 0] + f[..., :3, 3]

    def __call__(self, q: Tensor, margin_m: float) -> Tensor:
        """q (N, n) [rad] -> (N,) relu(margin_m - d_self(q)) [m], differentiable in q."""
        if q.ndim != 2:
            raise ValueError(f"q must be (N, n), got {tuple(q.shape)}")
        n = q.shape[0]
        q64 = q.to(torch.float64)
        out = q64.new_zeros(n)
        if self.n_pairs == 0 or n == 0:
            return out.to(q.dtype)
        dev = q.device
        s_frame, s_local = self._s_frame.to(dev), self._s_local.to(dev)
        radius = self._s_radius.to(dev)
        with torch.no_grad():  # which sphere pair is each row's nearest, off the graph
            frames = self.robot.frames(q64)
            # the broad phase: the bodies' bounding spheres
            bc = self._place(frames, self._b_frame.to(dev), self._b_mid.to(dev))
            reach = self._b_reach.to(dev)
            pa, pb = self._pa.to(dev), self._pb.to(dev)
            gap = (bc[:, pa] - bc[:, pb]).norm(dim=-1) - reach[pa] - reach[pb]  # (N, P)
            near = gap < margin_m
            rows = near.any(dim=1).nonzero()[:, 0]
            if rows.numel() == 0:
                return out.to(q.dtype)
            near = near[rows]
            # every (row, sphere a, sphere b) of the near pairs, in one gather
            r_idx, a_idx, b_idx = [], [], []
            for p, (sa, sb) in enumerate(self._sphere_pairs):
                sel = near[:, p].nonzero()[:, 0]
                if sel.numel() == 0 or sa.numel() == 0:
                    continue
                r_idx.append(sel.repeat_interleave(sa.numel()))
                a_idx.append(sa.to(dev).repeat(sel.numel()))
                b_idx.append(sb.to(dev).repeat(sel.numel()))
            if not r_idx:
                return out.to(q.dtype)
            r_idx, a_idx, b_idx = torch.cat(r_idx), torch.cat(a_idx), torch.cat(b_idx)
            centres = self._place(frames[rows], s_frame, s_local)  # (R, S, 3)
            dist = self._distances(centres, r_idx, a_idx, b_idx, radius)
            d_min = torch.full((rows.numel(),), math.inf, dtype=dist.dtype, device=dev)
            d_min = d_min.scatter_reduce(0, r_idx, dist, reduce="amin", include_self=True)
            # each row's first entry at its minimum: the one sphere pair its hinge depends on
            at_min = (dist == d_min[r_idx]).nonzero()[:, 0]
            first = torch.full((rows.numel(),), dist.numel(), dtype=torch.long, device=dev)
            first = first.scatter_reduce(0, r_idx[at_min], at_min, reduce="amin")
            hit = (d_min < margin_m).nonzero()[:, 0]
            if hit.numel() == 0:
                return out.to(q.dtype)
            entry = first[hit]
            rows, sa, sb = rows[hit], a_idx[entry], b_idx[entry]
        # on the graph: those rows' frames and their one sphere pair each
        frames = self.robot.frames(q64[rows])  # (K, m + 1, 4, 4)
        k = torch.arange(rows.numel(), device=dev)
        ca = self._place_one(frames, k, s_frame[sa], s_local[sa])
        cb = self._place_one(frames, k, s_frame[sb], s_local[sb])
        diff = ca - cb
        d = (diff * diff).sum(-1).clamp_min(1e-300).sqrt() - radius[sa] - radius[sb]
        return out.scatter(0, rows, torch.relu(margin_m - d)).to(q.dtype)

    @staticmethod
    def _place_one(frames: Tensor, k: Tensor, frame: Tensor, local: Tensor) -> Tensor:
        """One point per row: ``local`` (K, 3) on frame ``frame`` (K,) of row k -> (K, 3)."""
        f = frames[k, frame]  # (K, 4, 4)
        return (f[:, :3, :3] @ local[:, :, None])[..., 0] + f[:, :3, 3]

    @staticmethod
    def _distances(centres: Tensor, r: Tensor, a: Tensor, b: Tensor, radius: Tensor) -> Tensor:
        """Signed distances of sphere pairs (a, b) of rows r of centres (R, S, 3) [m], (E,)."""
        diff = centres[r, a] - centres[r, b]
        return (diff * diff).sum(-1).clamp_min(1e-300).sqrt() - radius[a] - radius[b]


# hinges per robot (the packing and the index arrays are built once per robot in a process)
_HINGES: KeyedCache = KeyedCache(16)


def self_collision_hinge(robot: Robot) -> SelfCollisionHinge:
    """The robot's `SelfCollisionHinge` (cached per robot); ValueError where the robot has no
    collision model (a DH robot without ``conf/collision/<name>.yaml``)."""
    key = (id(robot), robot.hash, robot.source.get("urdf_sha256"))
    return _HINGES.get(key, SelfCollisionHinge, robot)


def self_collision_penalty(host: LossHost, q_seed: Tensor, margin_m: float) -> Tensor:
    """The mean over every head of every target of relu(margin_m - d_self(q)) [m], q the
    head's seed clamped into the limits (what the refiner starts from), q_seed (B, M, n)
    [rad]; a scalar in q_seed's dtype (float64 distances, cast back)."""
    robot = _robot(host, "refined")
    lim = host.limits
    n = q_seed.shape[-1]
    q0 = torch.maximum(torch.minimum(q_seed, lim[:, 1]), lim[:, 0]).reshape(-1, n)
    return self_collision_hinge(robot)(q0, margin_m).mean()


LOSSES: dict[str, Callable[..., Tensor]] = {
    "mse": mse_loss,
    "fk": fk_loss,
    "refined": refined_loss,
}


_MAX_REFINE_STEPS = 64
_MAX_WARMUP_EPOCHS = 1 << 20
SELF_MARGIN_RANGE_M = (-0.05, 1.0)  # self_collision_margin_m, as ikml.solve's collision_margin_m


@dataclass(frozen=True)
class LossOptions:
    """The FFNN's loss options (``conf/model/ffnn*.yaml``), validated once: the predictor, the
    LightningModule and a checkpoint's hyper-parameters all read them from here.

    Attributes:
        loss: a key of `LOSSES`: ``"mse"`` (paper), ``"fk"`` (position error through FK; pose
            nets: + the weighted geodesic rotation error) or ``"refined"`` (that error after
            ``refine_steps`` unrolled LM steps).
        limit_weight: weight of the limit penalty of the ``fk`` and ``refined`` losses
            [1/rad^2 in m], >= 0.
        rot_weight: metres of loss per radian of rotation error (pose nets), >= 0.
        rot_warmup_epochs: pose nets: epochs over which that weight grows from 0 (0: from the
            start; `ikml.models.training.FFNNModule`).
        refine_steps: K, the LM steps the ``refined`` loss unrolls (`ikml.lsq.unrolled_lm`),
            in [0, 64].
        seed_weight: ``refined``: weight of the winning seed's own error, >= 0.
        mean_weight: ``refined`` with M > 1 heads: weight of the mean error over all heads.
        refine_k, refine_lambda_min: ``refined``: the unrolled LM's damping, as the refiner's
            (``conf/solver/lm.yaml``), >= 0.
        self_collision_weight: ``refined``: weight of the mean over every head of
            relu(``self_collision_margin_m`` - d_self(seed)) [m] (`self_collision_penalty`);
            0: off, the loss without it bit for bit. > 0 needs the ``refined`` loss.
        self_collision_margin_m: the clearance [m] that term asks of every head, in
            [-0.05, 1] (as ``collision_margin_m`` of `ikml.solve`).
        rank_weight: ``refined`` with M > 1 heads: > 0 gives the net a ranking head, M more
            outputs trained (this weight x their mean squared error) to predict each head's
            log refined error (`rank_target`), so a solver can rank the heads without their
            FK (``rank: learned`` of `ikml.solvers.predictor.PredictorSolver`); 0: no such
            head, the net and its loss bit for bit as without the option.
    """

    loss: str = "mse"
    limit_weight: float = 1.0
    rot_weight: float = 0.5
    rot_warmup_epochs: int = 0
    refine_steps: int = 2
    seed_weight: float = 0.1
    mean_weight: float = 0.05
    refine_k: float = 0.1
    refine_lambda_min: float = 1e-9
    self_collision_weight: float = 0.0
    self_collision_margin_m: float = 0.01
    rank_weight: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.loss, str) or self.loss not in LOSSES:
            raise ValueError(f"unknown loss {self.loss!r}; choose one of {sorted(LOSSES)}")
        checked: dict[str, Any] = {
            "rot_warmup_epochs": option_int(
                "rot_warmup_epochs", self.rot_warmup_epochs, 0, _MAX_WARMUP_EPOCHS
            ),
            "refine_steps": option_int("refine_steps", self.refine_steps, 0, _MAX_REFINE_STEPS),
            "self_collision_margin_m": option_float(
                "self_collision_margin_m", self.self_collision_margin_m, *SELF_MARGIN_RANGE_M
            ),
        }
        for name in ("limit_weight", "rot_weight", "seed_weight", "mean_weight", "refine_k",
                     "refine_lambda_min", "self_collision_weight", "rank_weight"):  # fmt: skip
            checked[name] = option_float(name, getattr(self, name), 0.0)
        for name, value in checked.items():  # plain ints and floats, whatever came in
            object.__setattr__(self, name, value)
        if self.self_collision_weight > 0 and self.loss != "refined":
            raise ValueError(
                f"self_collision_weight={self.self_collision_weight:g} needs loss='refined', "
                f"got {self.loss!r}"
            )

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The option names, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def pick(cls, record: Mapping[str, Any]) -> LossOptions:
        """The options of a mapping that may hold other keys too (a checkpoint's
        hyper-parameters); a missing option takes its default (older checkpoints)."""
        return cls(**{name: record[name] for name in cls.names() if name in record})

    def as_dict(self) -> dict[str, Any]:
        """Every option by name (a checkpoint's hyper-parameters, meta.json's init)."""
        return dataclasses.asdict(self)

    def check_heads(self, hypotheses: int) -> None:
        """ValueError unless ``hypotheses`` heads can train with this loss: M > 1 needs
        ``refined`` (winner takes all)."""
        if hypotheses > 1 and self.loss != "refined":
            raise ValueError(
                f"hypotheses={hypotheses} needs loss='refined' (winner takes all), "
                f"got {self.loss!r}"
            )
        if self.rank_weight > 0 and (hypotheses < 2 or self.loss != "refined"):
            raise ValueError(
                f"rank_weight={self.rank_weight:g} (a ranking head) needs loss='refined' and "
                f"hypotheses > 1, got {self.loss!r} with {hypotheses}"
            )

    def rank_outputs(self, hypotheses: int) -> int:
        """The ranking head's outputs: one per head with ``rank_weight`` > 0, else none."""
        return hypotheses if self.rank_weight > 0 else 0

"""A learned predictor behind the `Solver` protocol: one-shot prediction, zero iterations."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ikml import kernels
from ikml.cache import LastProblem
from ikml.inputs import check_kind
from ikml.models.base import Predictor, check_robot, input_kind, load_predictor
from ikml.options import option_float, option_int
from ikml.problem import DEFAULT_ROT_WEIGHT, IKProblem
from ikml.result import Outcome
from ikml.rows import KIND_CODES, position_of_rows
from ikml.solvers.protocol import Call, SeedNet, SolverBase

__all__ = ["PredictorSolver", "SeedNet"]



_RANKS = ("auto", "fk", "learned")
# target kinds a predictor of each input kind can predict (position ones use the position of any)
_KINDS_OF_INPUT = {"position": ("position", "pose", "axis"), "pose": ("pose",)}


def _stamp(meta_json: str) -> tuple:
    """(size, mtime, inode) of the checkpoint's ``meta.json``: a save commits by replacing it
    atomically (`ikml.models.base.save_checkpoint`), so it changes whenever the model does. One
    stat per solve; a missing file stamps as empty (loading then raises the usual clear error)."""
    try:
        st = os.stat(meta_json)
    except OSError:
        return ()
    return st.st_size, st.st_mtime_ns, st.st_ino


class PredictorSolver(SolverBase):
    """Predict q for every target; optionally rank several candidates, keep the best, hand them on.

    The predictor is loaded from its checkpoint folder on first use, so building the solver
    from a config is cheap and a missing checkpoint surfaces as a ValueError from ``solve``; it
    is loaded again whenever the checkpoint's files change on disk (a retrained model).

    Args:
        predictor: a fitted `Predictor`, or the path of its checkpoint folder.
        name: shown in tables (``"tree"``).
        n_samples: candidates per target, ranked by `IKProblem.best_of`'s rule (converged
            first, then the lower score); the best is returned. With ``jitter_rad > 0`` they are
            the prediction plus ``n_samples - 1`` Gaussian perturbations of it; with
            ``jitter_rad = 0`` the predictor's own hypotheses (``predict_many``: a k-NN model's
            n_samples nearest rows).
        jitter_rad: standard deviation of those perturbations [rad].
        hand_on: how many of the ranked candidates seed the next stage of a `Pipeline`
            (`IKResult.candidates`), at most ``n_samples``; 1 = the best only.
        rot_weight: metres per radian of the candidates' ranking score (pose and axis targets).
        rank: how the predictor's own hypotheses (``jitter_rad = 0``) are ranked: ``"fk"`` by
            the FK pose error of each (the rule above; colliding ones last in a scene),
            ``"learned"`` by the predictor's own scores (a net trained with a ranking head,
            ``model.rank_weight > 0``; ValueError for one without), lower first, stable: no
            FK at all, and no scene; ``"auto"``: learned where the predictor ranks and the
            problem has no collision scene, else fk.

    ``solve`` reports ``iterations = 0`` and returns q (B, n) float64, clamped to the joint
    limits, on the targets' device. A position predictor predicts every target kind from its
    position; a pose predictor (``inputs = "pose"``, `ikml.models.base.input_kind`) takes pose
    targets (B, 4, 4) and refuses the others by a ValueError naming their kind. Seeds
    (validated like every solver's) do not change the prediction, but where the best given seed
    already solves its target, that seed is returned instead (``uses_seeds`` is False: it does
    not start from them, so a `Pipeline` also hands them on to its next stage).
    """

    uses_seeds = False
    tracks_seeds = False  # a prediction ignores where the arm is
    #: a one-shot stage: zero iterations (a `Pipeline` adds nothing for it)
    one_shot = True

    def __init__(
        self,
        predictor: Predictor | str | os.PathLike,
        name: str = "predictor",
        n_samples: int = 1,
        jitter_rad: float = 0.0,
        hand_on: int = 1,
        rot_weight: float = DEFAULT_ROT_WEIGHT,
        rank: str = "auto",
    ) -> None:
        self.rot_weight = option_float("rot_weight", rot_weight, 0.0, low_open=True)
        if rank not in _RANKS:
            raise ValueError(f"rank must be one of {list(_RANKS)}, got {rank!r}")
        self.rank = rank
        self.n_samples = option_int("n_samples", n_samples, 1)
        self.jitter_rad = option_float("jitter_rad", jitter_rad, 0.0)
        self.hand_on = option_int("hand_on", hand_on, 1)
        if self.hand_on > self.n_samples:
            raise ValueError(f"hand_on must be <= n_samples = {n_samples}, got {hand_on}")
        # the predictor's own scores rank its own hypotheses only
        if rank == "learned" and self.jitter_rad > 0:
            raise ValueError("rank='learned' ranks the predictor's own hypotheses: it needs "
                             f"jitter_rad = 0, got {jitter_rad}")  # fmt: skip
        if not isinstance(predictor, str | os.PathLike | Predictor):
            raise TypeError(
                f"predictor must be a checkpoint folder or a Predictor (subclass "
                f"ikml.models.base.PredictorBase), got {type(predictor).__name__}"
            )
        self._path = None if isinstance(predictor, Predictor) else Path(predictor)
        self._meta_json = None if self._path is None else str(self._path / "meta.json")
        self._predictor = predictor if self._path is None else None
        self._stamp: tuple | None = None
        self._check_key: tuple | None = None
        self._check_value: tuple = ()
        self._check_last: LastProblem[tuple] = LastProblem()
        self._q_bounds: tuple = (None, None)
        self._seeds_last: LastProblem[SeedNet] = LastProblem()
        self.name = str(name)

    @property
    def predictor(self) -> Predictor:
        """The predictor, (re)loaded from its checkpoint folder when its files changed."""
        if self._path is not None:
            stamp = _stamp(self._meta_json)
            if self._predictor is None or stamp != self._stamp:
                self._predictor = load_predictor(self._path)
                self._stamp = stamp
        return self._predictor  # type: ignore[return-value]

    def __repr__(self) -> str:
        shown = self._path if self._predictor is None else self._predictor
        return f"PredictorSolver(name={self.name!r}, predictor={shown!r})"

    def run(self, call: Call) -> Outcome:
        problem = call.problem
        predictor, inputs, host, lo, hi, learned = self._checked(problem)
        robot = problem.robot
        start = time.perf_counter()
        own = self.n_samples > 1 and self.jitter_rad == 0.0  # the predictor's own hypotheses
        if host is not None and call.host:
            rows = call.np_targets()
            if inputs == "pose":
                x = rows.reshape(-1, 3, 4)  # the pose rows [R | p]
            else:
                x = position_of_rows(rows, problem.kind)
            q = np.minimum(host(x), hi)  # a new array: never the predictor's own
            np.maximum(q, lo, out=q)
        else:
            tp = call.torch_problem()
            x = tp.positions if inputs == "position" else tp.targets
            x = x if x.dtype == torch.float64 else x.to(torch.float64)
            q = self._many(predictor, x, learned) if own else predictor.predict(x)
            if q.device != tp.targets.device or q.dtype != torch.float64:
                q = q.to(device=tp.targets.device, dtype=torch.float64)
            q = robot.clamp(q)
            if call.host:
                q = q.detach().numpy()
        if q.shape[0] != call.batch_size or q.shape[-1] != robot.dof or q.ndim != 2 + own:
            shape = (call.batch_size, *((self.n_samples,) if own else ()), robot.dof)
            raise ValueError(f"predictor {self.name!r} returned {tuple(q.shape)}, expected {shape}")
        times = {"predict": time.perf_counter() - start}
        candidates = None
        if self.n_samples > 1:
            start = time.perf_counter()
            cands = q if own else self._jittered(call, q)
            # (learned: the prediction came ranked, and clamped)
            ranked = cands if learned else self._ranked(call, cands)
            q = ranked[:, 0]
            if self.hand_on > 1:
                candidates = ranked[:, : self.hand_on]
            times["candidates"] = time.perf_counter() - start
        if call.seeds is not None:
            start = time.perf_counter()
            seeds = call.np_seeds() if isinstance(q, np.ndarray) else call.torch_seeds()
            q = _keep_solving_seeds(call, q, seeds)
            times["seeds"] = time.perf_counter() - start
            if candidates is not None:
                # a given seed that already solves its target replaced q: it leads the hand-on
                swapped = (candidates[:, 0] != q).any(1)[:, None, None]
                where = np.where if isinstance(q, np.ndarray) else torch.where
                candidates = where(swapped, q[:, None], candidates)
        if isinstance(q, np.ndarray):
            iterations = np.zeros(call.batch_size, dtype=np.int64)
        else:
            iterations = torch.zeros(call.batch_size, dtype=torch.long, device=q.device)
        if not call.scored:  # a refiner that keeps its best seed follows: no scoring needed
            return Outcome(q, None, None, None, iterations, times, candidates)
        return call.outcome(q, iterations, times, candidates=candidates)

    def compiled_seeds(self, call: Call) -> SeedNet | None:
        """What a refiner needs to run this stage inside its own compiled call (the hook
        `LeastSquaresRefiner.run_from_compiled`): the predictor's compiled net and the
        candidate rule, or None where `run` must (a tensor or seeded call, jitter, a
        predictor without a compiled net). Raises what `run` raises for a predictor that does
        not fit the problem. Up to 64 targets the result is `run`'s bit for bit; above, `run`
        predicts on torch, whose float32 sums round differently (seeds equal to ~1e-6 rad)."""
        if not call.host or call.seeds is not None:
            return None
        problem = call.problem
        predictor, inputs, host, lo, hi, learned = self._checked(problem)
        last = self._seeds_last.get(problem, predictor)
        if last is not None:
            return last
        own = self.n_samples > 1 and self.jitter_rad == 0.0
        if host is None or not (own or self.n_samples == 1):
            return None
        if inputs == "position" and problem.kind != "position":
            return None
        net = predictor.kernel_net()
        if net is None:
            return None
        bounds = self._q_bounds
        if bounds[0] is not lo:  # the robot's cached bounds: stacked once per robot
            bounds = self._q_bounds = (lo, np.stack([lo, hi]))
        offset = predictor.hypotheses * problem.robot.dof if learned else -1
        seeds = SeedNet(net, self.n_samples, self.hand_on, bounds[1], self.rot_weight, offset)
        self._seeds_last.put(problem, seeds, predictor)
        return seeds

    def _checked(self, problem: IKProblem):
        """(predictor, its input kind, its host prediction or None, lo, hi, whether its own
        scores rank its hypotheses), the predictor checked against the problem's robot and
        target kind; the check is kept until either changes."""
        predictor = self.predictor
        value = self._check_last.get(problem, predictor)
        if value is not None:
            return value  # the same problem as the last call (`ikml.IK`'s stand-in)
        value = self._check_value
        scene = problem.scene is not None and not problem.scene.empty
        key = (id(predictor), id(problem.robot), problem.robot.hash, problem.kind, scene)
        if self._check_key == key:
            self._check_last.put(problem, value, predictor)
            return value
        meta: dict[str, Any] = predictor.meta or {}
        if "robot_hash" in meta:
            check_robot(meta, problem.robot, f"of solver {self.name!r}")
        inputs = input_kind(predictor)
        check_kind(problem.kind, _KINDS_OF_INPUT[inputs], f"{self.name} (a {inputs} predictor)")
        own = self.n_samples > 1 and self.jitter_rad == 0.0
        ranks = bool(predictor.ranks)
        if self.rank == "learned" and not ranks:
            raise ValueError(
                f"solver {self.name!r}: rank='learned' needs a predictor that ranks its own "
                f"hypotheses (a net trained with model.rank_weight > 0); {predictor.name!r} "
                "does not: use rank='fk' or retrain it"
            )
        # ranked by the predictor's own scores: its own hypotheses, where it scores them (auto:
        # and no scene, whose FK ranking puts colliding hypotheses last)
        learned = own and ranks and (self.rank == "learned" or (self.rank == "auto" and not scene))
        lo, hi = problem.robot.limit_bounds(np.float64)
        fast = self._host_predict(predictor, self.n_samples if own else None, learned)
        value = predictor, inputs, fast, lo, hi, learned
        self._check_key, self._check_value = key, value
        self._check_last.put(problem, value, predictor)
        return value

    @staticmethod
    def _host_predict(predictor: Predictor, many: int | None, learned: bool = False):
        """The predictor's numpy prediction ``x -> q`` ((B, n), or (B, many, n)):
        ``host_predict(x)`` (positions (B, 3) -> (B, n)) or ``host_predict_many(x, k)``
        (positions (B, 3), or pose rows (B, 3, 4) for a pose predictor -> its first k
        hypotheses (B, k, n): a net's heads, a k-NN model's nearest rows)."""
        if many is None and input_kind(predictor) == "position":
            return predictor.host_predict
        if learned and many is not None:
            scored = predictor.host_predict_scored

            def ranked(x: np.ndarray) -> np.ndarray:
                heads, scores = scored(x)
                order = np.argsort(scores[:, :many], axis=1, kind="stable")
                return np.take_along_axis(heads[:, :many], order[:, :, None], axis=1)

            return ranked
        fast = predictor.host_predict_many
        if many is None:
            return lambda x: fast(x, 1)[:, 0]
        return lambda x: fast(x, many)

    def _many(self, predictor: Predictor, x: Tensor, learned: bool) -> Tensor:
        """The predictor's n_samples hypotheses per target (B, S, n) (learned: in its own
        ranking's order)."""
        if not learned:
            return predictor.predict_many(x, self.n_samples)
        heads, scores = predictor.predict_scored(x)
        order = torch.argsort(scores[:, : self.n_samples], dim=1, stable=True)
        heads = heads[:, : self.n_samples]
        return heads.gather(1, order[..., None].expand(-1, -1, heads.shape[2]))

    def _jittered(self, call: Call, q):
        """q (B, n) -> q and S - 1 Gaussian perturbations of it (B, S, n), unclamped, in q's
        form (drawn from the call's torch generator)."""
        qt = torch.from_numpy(q) if isinstance(q, np.ndarray) else q
        b, n, s = qt.shape[0], qt.shape[1], self.n_samples
        gen = call.torch_generator()
        noise = torch.randn(b, s - 1, n, generator=gen, dtype=qt.dtype, device=qt.device)
        out = torch.cat([qt[:, None], qt[:, None] + noise * self.jitter_rad], dim=1)
        return out.numpy() if isinstance(q, np.ndarray) else out

    def _ranked(self, call: Call, cands):
        """Candidates (B, S, n), clamped into the limits and sorted per target by the ranking
        rule (`IKProblem.order`: converged first, then the lower score); on the host in one
        compiled call (`ikml.kernels.chain.rank_candidates`, the same rule)."""
        problem = call.problem
        robot = problem.robot
        if isinstance(cands, np.ndarray) and kernels.available():
            from ikml.kernels.chain import rank_candidates  # numba loads on first use

            pre, post, limits = robot.kernel_chain(np.float64)
            scene = problem.scene
            ranked = rank_candidates(
                KIND_CODES[problem.kind], np.ascontiguousarray(cands), call.np_targets(),
                problem.axis_array(), pre, post, limits, problem.tol_m, problem.rot_tol_rad,
                self.rot_weight, kernels.threads_for(cands.shape[0]),
                None if scene is None or scene.empty else scene.kernel(),
            )[0]  # fmt: skip
            return ranked
        if isinstance(cands, np.ndarray):
            lo, hi = robot.limit_bounds(np.float64)
            cands = np.maximum(np.minimum(cands, hi), lo)
        else:
            cands = robot.clamp(cands)
        err_m, rot = call.errors(cands)
        if problem.scene is not None:  # colliding hypotheses after every free one (the kernel's)
            err_m = err_m + problem.collision_penalty(cands, 1e6)
        order = problem.order(err_m, rot, self.rot_weight)
        if isinstance(cands, np.ndarray):
            return cands[np.arange(cands.shape[0])[:, None], order]
        return cands.gather(1, order[..., None].expand(-1, -1, cands.shape[2]))


def _keep_solving_seeds(call: Call, q, seeds):
    """q (B, n) with each target's best seed (B, S, n) put in where that seed already solves
    it, in q's form."""
    err_m, rot = call.errors(seeds)
    problem = call.problem
    pick = problem.best_of(err_m, rot)
    solved = problem.converged(err_m, rot).any(1)[:, None]
    if isinstance(q, np.ndarray):
        best_seed = np.take_along_axis(seeds, pick[:, None, None], axis=1)[:, 0]
        return np.where(solved, best_seed, q)
    best_seed = seeds[torch.arange(seeds.shape[0], device=seeds.device), pick]
    return torch.where(solved, best_seed, q)

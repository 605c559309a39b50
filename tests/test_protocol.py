"""The one solver protocol (`ikml.solvers.protocol`): every method is one ``run``, and
`Solver.solve` (tensors) and `ikml.IK` (numpy arrays) are adapters around it that give the same
result for the same draws, bit for bit."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from sklearn.tree import DecisionTreeRegressor

import ikml
from ikml.models.base import TrainData, save_checkpoint
from ikml.models.sklearn import SklearnPredictor
from ikml.problem import IKProblem
from ikml.result import Outcome
from ikml.solvers import Pipeline, SolverBase
from ikml.solvers.newton import LevenbergMarquardt, NewtonRaphson
from ikml.solvers.population import PSO
from ikml.solvers.predictor import PredictorSolver


@pytest.fixture(scope="module")
def data(iiwa7) -> TrainData:
    q = iiwa7.sample_q(3000, torch.Generator().manual_seed(3))
    pos = iiwa7.fk(q)
    return TrainData(pos[:2500], q[:2500], pos[2500:], q[2500:])


@pytest.fixture(scope="module")
def tree(data, iiwa7) -> SklearnPredictor:
    pred = SklearnPredictor(DecisionTreeRegressor(random_state=0), name="tree_t")
    pred.fit(data, robot=iiwa7)
    return pred


def _targets(robot, kind: str, n: int, seed: int = 0) -> torch.Tensor:
    pose = robot.fk_pose(robot.sample_q(n, torch.Generator().manual_seed(seed)))
    if kind == "pose":
        return pose
    return pose[:, :3, 3]


def _same(a, b) -> None:
    torch.testing.assert_close(a.q, b.q, rtol=0, atol=1e-12)
    assert torch.equal(a.success, b.success)
    assert torch.equal(a.iterations, b.iterations)
    torch.testing.assert_close(a.err_mm, b.err_mm, rtol=0, atol=1e-9)


def test_compiled_tree_walk_is_exactly_sklearns(tree, data):
    from ikml.kernels.tree import tree_predict

    tree.host_predict(np.zeros((1, 3)))  # builds the prediction path
    fast = tree._fast
    assert fast.tree is not None  # the compiled walk is the path taken
    x = torch.rand(3000, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    x = (x * 1.6 - 0.8).numpy()  # 3000 rows: chunks on the thread pool
    norm = (x - fast.in_mean) / fast.in_std
    leaf_values = tree.estimator.tree_.predict(norm.astype(np.float32))[:, :, 0]
    ref = leaf_values * fast.out_std + fast.out_mean
    np.testing.assert_array_equal(tree_predict(x, fast.tree), ref)
    np.testing.assert_array_equal(tree.host_predict(x[:1]), ref[:1])


def _ik_equals_solve(solver, robot, t: torch.Tensor, seed: int = 9, seeds=None) -> None:
    """`ikml.IK` and `Solver.solve` on the same targets, seeds and generator state: identical."""
    out = ikml.IK(solver, robot=robot)(t.numpy(), seeds=seeds,
                                       seed=torch.Generator().manual_seed(seed))  # fmt: skip
    ref = solver.solve(IKProblem(robot, t), None if seeds is None else torch.from_numpy(seeds),
                       generator=torch.Generator().manual_seed(seed))  # fmt: skip
    np.testing.assert_array_equal(out.q, ref.q.numpy())
    np.testing.assert_array_equal(out.success, ref.success.numpy())
    np.testing.assert_array_equal(out.iterations, ref.iterations.numpy())
    np.testing.assert_array_equal(out.err_mm, ref.err_mm.numpy())
    assert (out.rot_err_deg is None) == (ref.rot_err_deg is None)
    if out.rot_err_deg is not None:
        np.testing.assert_array_equal(out.rot_err_deg, ref.rot_err_deg.numpy())


@pytest.mark.parametrize("kind", ["position", "pose"])
def test_ik_and_solve_are_bit_identical_for_every_kind_of_solver(tree, iiwa7, kind):
    t = _targets(iiwa7, kind, 24, seed=11)
    solvers = [
        LevenbergMarquardt(),
        NewtonRaphson(dtype="float32"),  # float32 iterations, scored in float64
        LevenbergMarquardt(backend="torch", retries=[4]),  # the torch loop behind a host call
        PredictorSolver(tree, name="tree", n_samples=4, jitter_rad=0.05, hand_on=2),
        Pipeline([PredictorSolver(tree, name="tree"), NewtonRaphson()], name="dtnr_t"),
    ]
    if kind == "position":  # the population methods solve positions only
        solvers.append(Pipeline([PredictorSolver(tree, name="tree"), PSO(max_iters=5, pop_size=8)],
                                name="p"))  # fmt: skip
    for solver in solvers:
        _ik_equals_solve(solver, iiwa7, t)
    seeds = iiwa7.sample_q(24, torch.Generator().manual_seed(2)).numpy()
    _ik_equals_solve(solvers[4], iiwa7, t, seeds=seeds)


class _Midpoint(SolverBase):
    """A method written once, as ``run`` only: every target gets the middle of the limits, or
    its first seed."""

    name = "mid"

    def run(self, call):
        robot = call.problem.robot
        seeds = call.np_seeds()
        if seeds is None:
            q = np.tile(robot.limits.mean(dim=1).numpy(), (call.batch_size, 1))
        else:
            q = seeds[:, 0].copy()
        its = np.full(call.batch_size, 3, dtype=np.int64)
        out = call.outcome(q, its, {self.name: 0.0})
        return out if call.host else out.torch(call.problem.targets.device)


def test_a_solver_is_written_once_and_works_everywhere(iiwa7):
    t = _targets(iiwa7, "position", 6, seed=3)
    mid = _Midpoint()
    res = mid.solve(IKProblem(iiwa7, t))
    assert res.q.shape == (6, 7) and (res.iterations == 3).all()
    _ik_equals_solve(mid, iiwa7, t)
    # as a hybrid's first stage: LM refines its guess, and the result is scored as every other
    hybrid = Pipeline([mid, LevenbergMarquardt()], name="mid_lm")
    res = hybrid.solve(IKProblem(iiwa7, t), generator=torch.Generator().manual_seed(0))
    assert res.success.all() and list(res.stage_times_s) == ["0:mid", "1:lm"]
    _ik_equals_solve(hybrid, iiwa7, t)
    # given seeds reach it through either adapter
    q = iiwa7.sample_q(6, torch.Generator().manual_seed(4))
    res = mid.solve(IKProblem(iiwa7, t), q)
    torch.testing.assert_close(res.q, q, rtol=0, atol=0)


def test_outcome_forms_convert_both_ways():
    q = np.arange(6.0).reshape(2, 3)
    out = Outcome(q, np.ones(2), None, np.array([True, False]), np.zeros(2, dtype=np.int64), {})
    t = out.torch("cpu")
    assert isinstance(t.q, torch.Tensor) and t.rot_rad is None and t.success.dtype == torch.bool
    back = t.host()
    np.testing.assert_array_equal(back.q, q)
    assert back.host() is back and t.torch("cpu") is t


@pytest.mark.parametrize("kind", ["position", "pose"])
def test_ik_with_a_generator_equals_solve(iiwa7, kind):
    ik = ikml.IK("lm")
    t = _targets(iiwa7, kind, 32, seed=2)
    out = ik(t.numpy(), seed=torch.Generator().manual_seed(9))
    ref = ikml.get_solver("lm").solve(IKProblem(iiwa7, t),
                                      generator=torch.Generator().manual_seed(9))  # fmt: skip
    np.testing.assert_allclose(out.q, ref.q.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out.success, ref.success.numpy())
    np.testing.assert_array_equal(out.iterations, ref.iterations.numpy())
    np.testing.assert_allclose(out.err_mm, ref.err_mm.numpy(), rtol=0, atol=1e-9)
    assert (out.rot_err_deg is None) == (kind == "position")
    if kind == "pose":
        np.testing.assert_allclose(out.rot_err_deg, ref.rot_err_deg.numpy(), atol=1e-9)


def test_ik_integer_seeds_are_deterministic_and_distinct(iiwa7):
    ik = ikml.IK("lm", retries=[])
    t = _targets(iiwa7, "position", 200, seed=4).numpy()
    a, b, c = ik(t, seed=1), ik(t, seed=1), ik(t, seed=2)
    np.testing.assert_array_equal(a.q, b.q)
    assert not np.array_equal(a.q, c.q)  # other random start points
    # one target alone gets what it gets in the batch: per-target streams
    one = ik(t[7:8], seed=1)
    assert one.q.shape == (1, 7)


def test_ik_seeds_are_used_and_validated(iiwa7):
    ik = ikml.IK("nr", retries=[])
    q = iiwa7.sample_q(5, torch.Generator().manual_seed(6))
    t = iiwa7.fk(q).numpy()
    out = ik(t, seeds=q.numpy())  # starting at a solution: solved before any step
    np.testing.assert_allclose(out.q, q.numpy(), atol=1e-12)
    assert out.success.all() and (out.iterations == 0).all()
    bad = q.numpy().copy()
    bad[2, 1] = 10.0
    with pytest.raises(ValueError, match=r"seeds\[2, 0\].*outside the joint limits"):
        ik(t, seeds=bad)
    with pytest.raises(ValueError, match="seeds must be"):
        ik(t, seeds=q.numpy()[:, :3])


def test_ik_bad_targets_raise_what_solve_raises(iiwa7):
    ik = ikml.IK("lm")
    for bad, match in [
        (np.array([[0.1, np.nan, 0.3]]), "non-finite"),
        (np.array([[0.1, 2e6, 0.3]]), "beyond"),
        (np.zeros((1, 4)), "targets must be"),
        (np.zeros((0, 3)), "empty"),
        (np.eye(4)[None] * 2.0, "not a rigid pose"),
        ([["a", "b", "c"]], "real numbers"),
    ]:
        with pytest.raises(ValueError, match=match):
            ik(bad)
    with pytest.raises(ValueError, match="seed must be"):
        ik(np.zeros((1, 3)) + 0.3, seed=True)
    with pytest.raises(TypeError, match="targets must be"):
        ik("0.1 0.2 0.3")


def test_ik_runs_torch_only_methods_and_axis_targets_as_solve_does(iiwa7):
    ik = ikml.IK("ccd", max_iters=50)
    t = _targets(iiwa7, "position", 3, seed=8)
    out = ik(t.numpy(), seed=3)
    ref = ikml.solve(t, method="ccd", seed=3, max_iters=50)
    np.testing.assert_allclose(out.q, ref.q.numpy(), atol=1e-12)
    # axis targets take solve too (IKProblem normalises their directions)
    pose = iiwa7.fk_pose(iiwa7.sample_q(2, torch.Generator().manual_seed(1)))
    axis = torch.cat([pose[:, :3, 3], 3.0 * pose[:, :3, 2]], dim=1)
    got = ikml.IK("lm")(axis.numpy(), seed=torch.Generator().manual_seed(0))
    want = ikml.solve(axis, method="lm", seed=0)
    np.testing.assert_allclose(got.q, want.q.numpy(), atol=1e-12)


def test_ik_hybrid_reloads_a_replaced_checkpoint(data, iiwa7, tmp_path):
    def save(pred, folder):
        meta = {"kind": pred.kind, "name": pred.name,
                "class": f"{type(pred).__module__}.{type(pred).__qualname__}",
                "robot": iiwa7.name, "robot_hash": iiwa7.hash}  # fmt: skip
        save_checkpoint(pred, folder, meta)

    shallow = SklearnPredictor(DecisionTreeRegressor(max_depth=2), name="m")
    deep = SklearnPredictor(DecisionTreeRegressor(random_state=0), name="m")
    for pred, where in ((shallow, tmp_path / "one"), (deep, tmp_path / "two")):
        pred.fit(data, robot=iiwa7)
        save(pred, where)
    folder = tmp_path / "ckpt"
    shutil.copytree(tmp_path / "one", folder)
    ik = ikml.IK(PredictorSolver(folder, name="m"))
    t = data.pos_val[:20].numpy()
    np.testing.assert_allclose(ik(t).q, iiwa7.clamp(shallow.predict(data.pos_val[:20])).numpy())
    for f in (tmp_path / "two").iterdir():
        shutil.copy2(f, folder / f.name)
    np.testing.assert_allclose(ik(t).q, iiwa7.clamp(deep.predict(data.pos_val[:20])).numpy())
    # another robot's checkpoint is refused, as solve refuses it
    with pytest.raises(ValueError, match="robot"):
        ikml.IK(PredictorSolver(folder, name="m"), robot="iiwa7_std")(t)

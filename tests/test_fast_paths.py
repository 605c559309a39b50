"""The one-call API's cache and the predictors' small-batch paths: same answers, fresh results."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from sklearn.linear_model import LinearRegression
from sklearn.neighbors import KNeighborsRegressor
from sklearn.tree import DecisionTreeRegressor

import ikml
from ikml import api
from ikml.models.base import TrainData, load_predictor, save_checkpoint
from ikml.models.sklearn import PolynomialPredictor, SklearnPredictor
from ikml.problem import IKProblem
from ikml.solvers.predictor import PredictorSolver


@pytest.fixture(scope="module")
def data(iiwa7) -> TrainData:
    q = iiwa7.sample_q(3000, torch.Generator().manual_seed(3))
    pos = iiwa7.fk(q)
    return TrainData(pos[:2500], q[:2500], pos[2500:], q[2500:])


ESTIMATORS = {
    "tree": lambda: DecisionTreeRegressor(random_state=0),
    "linear": LinearRegression,
    "knn1": lambda: KNeighborsRegressor(n_neighbors=1),
    "knn5": lambda: KNeighborsRegressor(n_neighbors=5),
    "knn5d": lambda: KNeighborsRegressor(n_neighbors=5, weights="distance"),
}


@pytest.mark.parametrize("kind", sorted(ESTIMATORS))
def test_fast_prediction_equals_sklearn(kind, data, iiwa7):
    normalize = not kind.startswith("knn")
    pred = SklearnPredictor(ESTIMATORS[kind](), name=kind, normalize_inputs=normalize,
                            normalize_outputs=normalize)  # fmt: skip
    pred.fit(data, robot=iiwa7)
    pos = data.pos_val[:300]
    # the reference: scikit-learn's own predict on the same normalised input
    x = pred.in_norm.encode(pos).numpy()
    ref = pred.out_norm.decode(torch.from_numpy(
        np.asarray(pred.estimator.predict(x.astype(np.float32) if kind == "tree" else x),
                   dtype=np.float64).reshape(300, -1)))  # fmt: skip
    torch.testing.assert_close(pred.predict(pos), ref, atol=1e-9, rtol=0)
    # one row at a time: the same rows
    one = torch.cat([pred.predict(pos[i : i + 1]) for i in range(20)])
    torch.testing.assert_close(one, ref[:20], atol=1e-9, rtol=0)
    if kind == "knn5d":  # an exact training row takes all the weight
        exact = pred.predict(data.pos_train[:3])
        torch.testing.assert_close(exact, data.q_train[:3], atol=1e-9, rtol=0)


def test_other_estimators_fall_back_to_their_predict(data, iiwa7):
    pred = PolynomialPredictor(degree=3)
    pred.fit(data, robot=iiwa7)
    x = pred.in_norm.encode(data.pos_val[:50]).numpy()
    ref = pred.out_norm.decode(torch.from_numpy(pred.estimator.predict(x)))
    torch.testing.assert_close(pred.predict(data.pos_val[:50]), ref, atol=1e-9, rtol=0)


def test_compiled_ffnn_forward_matches_torch(data, iiwa7):
    import lightning as L

    from ikml.models.ffnn import FFNNPredictor

    pred = FFNNPredictor(name="ffnn_t", hidden=[16] * 12, batch_size=256, loss="fk")
    trainer = L.Trainer(accelerator="cpu", max_epochs=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False)  # fmt: skip
    pred.fit(data, robot=iiwa7, trainer=trainer)
    pos = data.pos_val[:40]
    small = pred.predict(pos)  # <= 64 rows: the compiled path
    with torch.no_grad():
        ref = pred.module(pos.float()).double()
    torch.testing.assert_close(small, ref, atol=1e-5, rtol=1e-5)
    big = pred.predict(data.pos_val)  # > 64 rows: torch
    torch.testing.assert_close(big[:40], small, atol=1e-5, rtol=1e-5)


def test_solver_cache_returns_the_same_solver_and_fresh_results(iiwa7):
    api.clear_cache()
    a = ikml.get_solver("lm", max_iters=12)
    assert ikml.get_solver("lm", max_iters=12) is a
    assert ikml.get_solver("lm", max_iters=13) is not a
    assert ikml.get_solver("lm", retries=[2]) is ikml.get_solver("lm", retries=[2])
    targets = iiwa7.fk(iiwa7.sample_q(4, torch.Generator().manual_seed(0)))
    r1 = ikml.solve(targets, method="lm", seed=1)
    r1.q.zero_()  # a caller that writes into its result must not touch the next one
    r2 = ikml.solve(targets, method="lm", seed=1)
    assert r2.q is not r1.q and bool((r2.q != 0).any()) and r2.success_rate == 1.0
    api.clear_cache()
    assert ikml.get_solver("lm", max_iters=12) is not a


def test_cache_follows_the_artefact_root(iiwa7, tmp_path, monkeypatch):
    api.clear_cache()
    monkeypatch.setenv("IKML_ROOT", str(tmp_path / "a"))
    a = ikml.get_solver("tree")
    monkeypatch.setenv("IKML_ROOT", str(tmp_path / "b"))
    b = ikml.get_solver("tree")
    assert a is not b and str(tmp_path / "b") in repr(b) and str(tmp_path / "a") in repr(a)


def _save_checkpoint(pred, folder, robot) -> None:
    meta = {"kind": pred.kind, "name": pred.name,
            "class": f"{type(pred).__module__}.{type(pred).__qualname__}",
            "robot": robot.name, "robot_hash": robot.hash}  # fmt: skip
    save_checkpoint(pred, folder, meta)


def test_a_replaced_checkpoint_is_reloaded(data, iiwa7, tmp_path):
    first = SklearnPredictor(DecisionTreeRegressor(max_depth=2), name="m")
    second = SklearnPredictor(DecisionTreeRegressor(random_state=0), name="m")
    folder = tmp_path / "ckpt"
    for pred, where in ((first, tmp_path / "one"), (second, tmp_path / "two")):
        pred.fit(data, robot=iiwa7)
        _save_checkpoint(pred, where, iiwa7)
    shutil.copytree(tmp_path / "one", folder)
    solver = PredictorSolver(folder, name="m")
    problem = IKProblem(iiwa7, data.pos_val[:30])
    before = solver.solve(problem).q
    torch.testing.assert_close(before, iiwa7.clamp(first.predict(data.pos_val[:30])))
    again = solver.solve(problem).q
    torch.testing.assert_close(again, before, rtol=0, atol=0)
    # retrained in place: the next solve sees the new model
    for f in (tmp_path / "two").iterdir():
        shutil.copy2(f, folder / f.name)
    after = solver.solve(problem).q
    torch.testing.assert_close(after, iiwa7.clamp(second.predict(data.pos_val[:30])))
    assert not torch.equal(after, before)
    assert load_predictor(folder).estimator.get_depth() > 2

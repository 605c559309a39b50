"""Full-pose learned seeds: pose features, pose predictors (k-NN and the FK-pose-loss net), their
checkpoints (and those from before pose inputs), ranked candidates handed on to the refiner, and
the stages on pose targets (Table 4 rotation columns, ``eval.targets=pose|axis``)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import open_dict
from sklearn.neighbors import KNeighborsRegressor

from ikml.models.base import (
    TrainData,
    content_sha256,
    input_kind,
    load_predictor,
    pose_features,
    pose_from_features,
    read_meta,
    save_checkpoint,
)
from ikml.models.losses import geodesic_rad
from ikml.models.sklearn import SklearnPredictor
from ikml.problem import IKProblem
from ikml.registry import conf_dir
from ikml.scoring import pose_errors
from ikml.solvers import LevenbergMarquardt, Pipeline, PredictorSolver


def _uniform_data(robot, n: int, seed: int) -> TrainData:
    """Rows of joint vectors uniform within the limits (not the grid: no rows on the limits)."""
    q = robot.sample_q(n, torch.Generator().manual_seed(seed))
    pos = robot.fk(q)
    m = n - n // 10
    return TrainData(pos[:m], q[:m], pos[m:], q[m:])


def _knn_pose(**kw) -> SklearnPredictor:
    return SklearnPredictor(
        KNeighborsRegressor(n_neighbors=1, algorithm="kd_tree"),
        name="knn_pose",
        normalize_inputs=False,
        normalize_outputs=False,
        inputs="pose",
        **kw,
    )


def _poses(robot, n: int, seed: int) -> torch.Tensor:
    return robot.fk_pose(robot.sample_q(n, torch.Generator().manual_seed(seed)))


# ----------------------------------------------------------------------------- features
def test_pose_features_round_trip_and_scale(iiwa7):
    poses = _poses(iiwa7, 64, 0)
    x = pose_features(poses)
    assert x.shape == (64, 9)
    torch.testing.assert_close(pose_from_features(x), poses, atol=1e-12, rtol=0)
    # a scale on the rotation columns: position untouched, and the pose comes back the same
    xs = pose_features(poses, rot_scale_m=0.2)
    torch.testing.assert_close(xs[:, :3], x[:, :3], atol=0, rtol=0)
    torch.testing.assert_close(xs[:, 3:], 0.2 * x[:, 3:], atol=1e-15, rtol=0)
    torch.testing.assert_close(pose_from_features(xs), poses, atol=1e-12, rtol=0)


def test_pose_features_are_continuous_where_euler_angles_jump():
    # rotations about z through ±π: yaw jumps by 2π there, the 6-D columns move by ~2 sin(ε/2)
    def rz(a: float) -> torch.Tensor:
        t = torch.eye(4, dtype=torch.float64)
        t[0, 0], t[0, 1], t[1, 0], t[1, 1] = math.cos(a), -math.sin(a), math.sin(a), math.cos(a)
        return t

    eps = 1e-3
    a, b = pose_features(torch.stack([rz(math.pi - eps), rz(-math.pi + eps)]))
    assert float((a - b).norm()) < 4 * eps


def test_geodesic_matches_pose_errors_and_has_finite_gradients_at_zero(iiwa7):
    poses = _poses(iiwa7, 32, 1)
    q = iiwa7.sample_q(32, torch.Generator().manual_seed(2))
    fk = iiwa7.fk_pose(q)
    ref = pose_errors(iiwa7, q, poses)[1]
    torch.testing.assert_close(
        geodesic_rad(fk[:, :3, :3], poses[:, :3, :3]), ref, atol=1e-6, rtol=0
    )
    # float32, an exact match: acos((tr - 1) / 2) would give an infinite slope here
    r = fk[:, :3, :3].float().requires_grad_(True)
    geodesic_rad(r, r.detach().clone()).sum().backward()
    assert bool(torch.isfinite(r.grad).all())


# ----------------------------------------------------------------------------- k-NN on poses
def test_knn_pose_returns_the_rows_of_their_own_poses_and_nearest_first(iiwa7):
    data = _uniform_data(iiwa7, 3000, 3)
    model = _knn_pose(rot_scale_m=0.2)
    model.fit(data, robot=iiwa7)
    own = iiwa7.fk_pose(data.q_train[:50])
    torch.testing.assert_close(model.predict(own), data.q_train[:50], atol=0, rtol=0)
    many = model.predict_many(own, 5)
    assert many.shape == (50, 5, iiwa7.dof)
    torch.testing.assert_close(many[:, 0], data.q_train[:50], atol=0, rtol=0)
    # ranked by the feature metric: each further neighbour is no nearer
    feats = pose_features(iiwa7.fk_pose(many.reshape(-1, iiwa7.dof)), 0.2).reshape(50, 5, 9)
    dist = (feats - pose_features(own, 0.2)[:, None]).norm(dim=-1)
    assert bool((dist.diff(dim=1) >= -1e-9).all())
    with pytest.raises(ValueError, match=r"\(B, 4, 4\) poses"):
        model.predict(own[:, :3, 3])


@pytest.mark.parametrize("normalize", [False, True])
def test_knn_pose_host_rows_give_the_tensor_paths_neighbours(iiwa7, normalize):
    """host_predict_many on pose rows (the predictor solver's host path): the neighbours of
    predict_many, for every row layout; a tree on poses gives its one prediction."""
    from sklearn.tree import DecisionTreeRegressor

    data = _uniform_data(iiwa7, 3000, 4)
    model = SklearnPredictor(KNeighborsRegressor(n_neighbors=3), name="knn_pose",
                             normalize_inputs=normalize, inputs="pose",
                             rot_scale_m=0.2)  # fmt: skip
    model.fit(data, robot=iiwa7)
    poses = _poses(iiwa7, 40, 5)
    want = model.predict_many(poses, 6).numpy()
    for rows in (poses.numpy(), poses[:, :3].numpy(), poses[:, :3].reshape(40, 12).numpy()):
        np.testing.assert_array_equal(model.host_predict_many(rows, 6), want)
    assert model.host_predict_many(poses.numpy()).shape == (40, 3, 7)  # n_neighbors
    with pytest.raises(ValueError, match=r"\(B, 3, 4\) pose rows"):
        model.host_predict_many(np.zeros((2, 3)))
    # the solver's host path hands on the same rows, ranked
    stage = PredictorSolver(model, name="knn_pose", n_samples=6, hand_on=6)
    cands = stage.solve(IKProblem(iiwa7, poses)).candidates.numpy()
    lo, hi = iiwa7.limit_bounds(np.float64)
    np.testing.assert_array_equal(np.sort(cands, axis=1), np.sort(np.clip(want, lo, hi), axis=1))
    tree = SklearnPredictor(DecisionTreeRegressor(max_depth=6), name="t", inputs="pose")
    tree.fit(data, robot=iiwa7)
    np.testing.assert_array_equal(tree.host_predict_many(poses.numpy(), 1)[:, 0],
                                  tree.predict(poses).numpy())  # fmt: skip
    with pytest.raises(ValueError, match="one prediction"):
        tree.host_predict_many(poses.numpy(), 2)


def test_approximate_search_stays_within_its_bound(iiwa7):
    data = _uniform_data(iiwa7, 5000, 13)
    targets = _poses(iiwa7, 200, 14)
    exact, approx = _knn_pose(rot_scale_m=0.2), _knn_pose(rot_scale_m=0.2, search_eps=1.0)
    for model in (exact, approx):
        model.fit(data, robot=iiwa7)

    def dist(q):  # feature distance of each returned row to its target
        f = pose_features(iiwa7.fk_pose(q.reshape(-1, 7)), 0.2).reshape(200, -1, 9)
        return (f - pose_features(targets, 0.2)[:, None]).norm(dim=-1)

    d_exact, d_approx = dist(exact.predict_many(targets, 4)), dist(approx.predict_many(targets, 4))
    assert bool((d_approx[:, -1] <= 2.0 * d_exact[:, -1] + 1e-9).all())
    assert bool((d_approx >= d_exact[:, :1] - 1e-9).all())  # none nearer than the nearest
    with pytest.raises(ValueError, match="search_eps"):
        _knn_pose(search_eps=-1.0)


def test_rot_scale_weighs_orientation_against_position(iiwa7):
    data = _uniform_data(iiwa7, 3000, 4)
    targets = _poses(iiwa7, 300, 5)
    errs = {}
    for scale in (0.01, 10.0):
        model = _knn_pose(rot_scale_m=scale)
        model.fit(data, robot=iiwa7)
        err_m, rot = pose_errors(iiwa7, model.predict(targets), targets)
        errs[scale] = (float(err_m.median()), float(rot.median()))
    # a small scale finds nearer positions, a large one nearer orientations
    assert errs[0.01][0] < errs[10.0][0] and errs[0.01][1] > errs[10.0][1]


def test_pose_checkpoint_round_trip_records_inputs(iiwa7, tmp_path):
    data = _uniform_data(iiwa7, 1000, 6)
    model = _knn_pose(rot_scale_m=0.3)
    model.fit(data, robot=iiwa7)
    meta = save_checkpoint(model, tmp_path / "knn_pose", {"kind": "sklearn", "class":
        "ikml.models.sklearn.SklearnPredictor", "robot_hash": iiwa7.hash, "dof": 7})  # fmt: skip
    assert meta["init"]["inputs"] == "pose" and meta["init"]["rot_scale_m"] == 0.3
    back = load_predictor(tmp_path / "knn_pose", iiwa7)
    assert input_kind(back) == "pose"
    poses = _poses(iiwa7, 20, 7)
    torch.testing.assert_close(back.predict_many(poses, 3), model.predict_many(poses, 3))


def test_checkpoints_from_before_pose_inputs_load_as_position_predictors(tiny_checkpoints, iiwa7):
    """A meta.json whose init has no ``inputs`` (and a net without the new hyperparameters) is
    what every checkpoint written before pose inputs looks like: it loads, as a position model."""
    import shutil

    for name in ("knn", "ffnn"):
        folder = tiny_checkpoints / "old" / name
        shutil.copytree(tiny_checkpoints / "checkpoints" / "iiwa7" / name, folder)
        _, meta = read_meta(folder)
        for key in ("inputs", "rot_scale_m", "search_eps", "rot_weight", "rot_warmup_epochs"):
            meta["init"].pop(key, None)
        if name == "ffnn":  # the net's own hyperparameters, as Lightning saved them before
            file = folder / meta["file"]
            ckpt = torch.load(file, weights_only=True)
            for key in ("inputs", "rot_weight", "rot_warmup_epochs"):
                ckpt["hyper_parameters"].pop(key)
            torch.save(ckpt, file)
            from ikml.files import file_sha256

            meta["file_sha256"] = file_sha256(file)
        meta["content_sha256"] = content_sha256(meta)
        (folder / "meta.json").write_text(json.dumps(meta))
        old = load_predictor(folder, iiwa7)
        assert input_kind(old) == "position"
        pos = iiwa7.fk(iiwa7.sample_q(8, torch.Generator().manual_seed(8)))
        new = load_predictor(tiny_checkpoints / "checkpoints" / "iiwa7" / name, iiwa7)
        torch.testing.assert_close(old.predict(pos), new.predict(pos))


# ----------------------------------------------------------------------------- candidates
class _SeedSpy:
    """A refiner stage that records the seeds a Pipeline gives it."""

    name = "spy"

    def __init__(self) -> None:
        self.seen: list[torch.Tensor] = []

    def solve(self, problem, seeds=None, *, generator=None):
        self.seen.append(seeds)
        return problem.result(seeds[:, 0])


def test_ranked_candidates_are_handed_on_as_seeds(iiwa7):
    data = _uniform_data(iiwa7, 3000, 9)
    model = _knn_pose()
    model.fit(data, robot=iiwa7)
    problem = IKProblem(iiwa7, _poses(iiwa7, 40, 10))
    stage = PredictorSolver(model, name="knn_pose", n_samples=6, hand_on=4)
    res = stage.solve(problem)
    assert res.candidates.shape == (40, 4, 7)
    torch.testing.assert_close(res.candidates[:, 0], res.q, atol=0, rtol=0)
    err, rot = pose_errors(
        iiwa7, res.candidates.reshape(-1, 7), problem.targets.repeat_interleave(4, 0)
    )
    score = problem.score(err, rot, 0.5).reshape(40, 4)
    assert bool((score.diff(dim=1) >= 0).all())  # best first (none converges: tiny data)
    spy = _SeedSpy()
    Pipeline([stage, spy]).solve(problem)
    torch.testing.assert_close(spy.seen[0], res.candidates)
    # without hand-on the next stage starts from the best only
    spy = _SeedSpy()
    Pipeline([PredictorSolver(model, name="knn_pose", n_samples=6), spy]).solve(problem)
    assert spy.seen[0].shape == (40, 1, 7)


def test_candidate_options_are_checked(iiwa7, tiny_checkpoints):
    with pytest.raises(ValueError, match="hand_on"):
        PredictorSolver("x", n_samples=2, hand_on=3)
    tree = load_predictor(tiny_checkpoints / "checkpoints" / "iiwa7" / "tree")
    problem = IKProblem(iiwa7, iiwa7.fk(iiwa7.sample_q(4, torch.Generator().manual_seed(0))))
    with pytest.raises(ValueError, match="jitter_rad > 0"):
        PredictorSolver(tree, name="tree", n_samples=4).solve(problem)


def test_learned_pose_seeds_beat_random_seeds_in_single_shot(iiwa7):
    """On full poses, LM from the k nearest rows converges more often and in fewer iterations
    than LM from a random seed (the ratio is the benchmark's business, bench_arms.py)."""
    data = _uniform_data(iiwa7, 20000, 11)
    model = _knn_pose(rot_scale_m=0.2)
    model.fit(data, robot=iiwa7)
    problem = IKProblem(iiwa7, _poses(iiwa7, 300, 12), rot_tol_deg=0.5729)
    lm = LevenbergMarquardt(retries=[])
    gen = torch.Generator().manual_seed(0)
    random = lm.solve(problem, generator=gen)
    seeded = Pipeline([PredictorSolver(model, "knn_pose", n_samples=8, hand_on=8), lm]).solve(
        problem, generator=gen
    )
    assert seeded.success_rate > random.success_rate + 0.1
    assert float(seeded.iterations.double().mean()) < 0.5 * float(random.iterations.double().mean())


# ----------------------------------------------------------------------------- the stages
def _compose(primary: str, root, *overrides: str):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(primary, overrides=list(overrides))
    with open_dict(cfg):
        cfg.paths.root_dir = str(root)
        cfg.paths.output_dir = str(root / "run")
    return cfg


def test_table4_has_rotation_columns_for_pose_models_only(tiny_checkpoints):
    with (tiny_checkpoints / "outputs" / "table4.csv").open() as f:
        rows = {r["model"]: r for r in csv.DictReader(f)}
    for name in ("knn_pose", "ffnn_pose"):
        assert rows[name]["inputs"] == "pose"
        assert 0 < float(rows[name]["rot_fitness_deg"]) <= 180
        assert float(rows[name]["rot_fitness_deg_p50"]) <= float(rows[name]["rot_fitness_deg_p95"])
    for name in ("knn", "tree"):
        assert rows[name]["inputs"] == "position" and rows[name]["rot_fitness_deg"] == ""


@pytest.mark.parametrize("kind", ["pose", "axis"])
def test_eval_on_pose_and_axis_targets(tmp_path, kind):
    from ikml.eval import evaluate

    cfg = _compose("eval", tmp_path, "solver=lm", "eval.n_targets=10", "eval.batch=true",
                   f"eval.targets={kind}")  # fmt: skip
    metrics = evaluate(cfg)
    assert metrics["eval/success_rate"] == 1.0  # reachable by construction, LM with restarts
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["row"]["targets"] == kind
    shape = [4, 4] if kind == "pose" else [6]
    assert [len(saved["targets_m"][0])] + ([4] if kind == "pose" else []) == shape
    # success held to both tolerances: 1 mm and 0.01 rad
    assert max(saved["rot_err_deg"]) < 0.5729 and max(saved["err_mm"]) < 1.0
    with (tmp_path / "outputs" / "table5.csv").open() as f:
        (row,) = list(csv.DictReader(f))
    assert row["targets"] == kind and float(row["worst_rot_err_deg"]) < 0.5729


def test_eval_pose_hybrid_and_position_rows_stay_apart(tmp_path, tiny_checkpoints, monkeypatch):
    from ikml.eval import evaluate

    monkeypatch.setenv("IKML_ROOT", str(tiny_checkpoints))
    common = ["eval.n_targets=8", "eval.batch=true", "eval.reference_check=false"]
    evaluate(_compose("eval", tmp_path, "hybrid=knn_pose_lm", "eval.targets=pose", *common,
                      f"paths.ckpt_dir={tiny_checkpoints}/checkpoints"))  # fmt: skip
    evaluate(_compose("eval", tmp_path, "solver=lm", "eval.targets=pose", *common))
    evaluate(_compose("eval", tmp_path, "solver=lm", *common))
    with (tmp_path / "outputs" / "table5.csv").open() as f:
        rows = sorted((r["method"], r["targets"]) for r in csv.DictReader(f))
    assert rows == [("knn_pose_lm", "pose"), ("lm", "pose"), ("lm", "position")]
    with pytest.raises(ValueError, match="pose targets"):
        evaluate(_compose("eval", tmp_path, "hybrid=knn_pose_lm", *common,
                          f"paths.ckpt_dir={tiny_checkpoints}/checkpoints"))  # fmt: skip


def test_eval_targets_must_be_a_known_kind(tmp_path):
    from ikml.eval import validate

    with pytest.raises(ValueError, match=r"eval\.targets must be one of"):
        validate(_compose("eval", tmp_path, "solver=lm", "eval.targets=orientation"))


def test_pose_net_rotation_weight_warms_up_and_validates_at_full_weight(iiwa7):
    import lightning as L

    from ikml.models.ffnn import FFNNPredictor

    seen: list[tuple[str, float]] = []

    class Spy(L.Callback):
        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            if batch_idx == 0:
                seen.append(("train", module.rot_weight))

        def on_validation_batch_start(self, trainer, module, batch, batch_idx, dataloader_idx=0):
            if batch_idx == 0:
                seen.append(("val", module.rot_weight))

    net = FFNNPredictor("ffnn_pose", [8, 8], loss="fk", inputs="pose", rot_weight=0.8,
                        rot_warmup_epochs=4, batch_size=64)  # fmt: skip
    trainer = L.Trainer(max_epochs=3, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, callbacks=[Spy()])  # fmt: skip
    net.fit(_uniform_data(iiwa7, 300, 15), robot=iiwa7, trainer=trainer)
    train_w = [w for stage, w in seen if stage == "train"]
    assert train_w == pytest.approx([0.0, 0.2, 0.4])
    assert all(w == pytest.approx(0.8) for stage, w in seen if stage == "val")
    poses = _poses(iiwa7, 16, 16)
    assert net.predict(poses).shape == (16, 7)

"""Refinement-aware seeds: the unrolled LM (`ikml.lsq.unrolled_lm`) against the refiners, the
``refined`` loss and its gradients, multi-hypothesis nets (winner takes all), their checkpoints,
the compiled host forward pass of every head, and the configs that wire them."""

from __future__ import annotations

import json

import lightning as L
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from ikml.files import file_sha256
from ikml.lsq import unrolled_lm
from ikml.models.base import TrainData, content_sha256, load_predictor, read_meta, save_checkpoint
from ikml.models.ffnn import FFNNPredictor
from ikml.models.losses import fk_loss, limit_penalty, refined_errors
from ikml.problem import IKProblem
from ikml.registry import conf_dir
from ikml.scoring import pose_errors
from ikml.solvers import LevenbergMarquardt, Pipeline, PredictorSolver


def _data(robot, n: int, seed: int) -> TrainData:
    q = robot.sample_q(n, torch.Generator().manual_seed(seed))
    pos = robot.fk(q)
    m = n - n // 10
    return TrainData(pos[:m], q[:m], pos[m:], q[m:])


def _trainer(epochs: int) -> L.Trainer:
    return L.Trainer(max_epochs=epochs, logger=False, enable_checkpointing=False,
                     enable_progress_bar=False, enable_model_summary=False,
                     num_sanity_val_steps=0)  # fmt: skip


def _net(inputs: str, hypotheses: int, **kw) -> FFNNPredictor:
    return FFNNPredictor("net", [32, 32], loss="refined", inputs=inputs, hypotheses=hypotheses,
                         refine_steps=2, batch_size=256, **kw)  # fmt: skip


@pytest.fixture(scope="module")
def pose_net(iiwa7) -> FFNNPredictor:
    """A 4-head pose net trained through 2 LM steps on a few thousand FK rows."""
    net = _net("pose", 4)
    net.fit(_data(iiwa7, 3000, 0), robot=iiwa7, trainer=_trainer(3))
    return net


@pytest.fixture(scope="module")
def position_net(iiwa7) -> FFNNPredictor:
    net = _net("position", 1)
    net.fit(_data(iiwa7, 3000, 1), robot=iiwa7, trainer=_trainer(2))
    return net


def _targets(robot, kind: str, q: torch.Tensor) -> torch.Tensor:
    pose = robot.fk_pose(q)
    if kind == "position":
        return pose[:, :3, 3]
    if kind == "axis":
        return torch.cat([pose[:, :3, 3], pose[:, :3, 2]], dim=1)
    return pose


# ----------------------------------------------------------------------------- the unrolled LM
@pytest.mark.parametrize("kind", ["position", "pose", "axis"])
@pytest.mark.parametrize("steps", [1, 3])
def test_unrolled_lm_is_the_refiners_step(iiwa7, kind, steps):
    """K unrolled steps are K iterations of LM's torch backend (and of the compiled kernel) from
    the same seeds, wherever the refiner's best-so-far is its last iterate."""
    g = torch.Generator().manual_seed(3)
    q = iiwa7.sample_q(64, g)
    targets = _targets(iiwa7, kind, q)
    q0 = iiwa7.clamp(q + 0.5 * torch.randn(q.shape, generator=g, dtype=q.dtype))
    # tolerances nothing meets: no row stops early
    problem = IKProblem(iiwa7, targets, tol_mm=1e-9, rot_tol_deg=1e-9)
    path = [unrolled_lm(iiwa7, q0, targets, k) for k in range(steps + 1)]
    torch.testing.assert_close(path[0], q0, atol=0, rtol=0)
    score = torch.stack([problem.score(*pose_errors(iiwa7, p, targets), 0.5) for p in path])
    last_best = score[-1] < score[:-1].min(dim=0).values
    assert int(last_best.sum()) >= 32  # the comparison covers most rows
    for backend, atol in (("torch", 0.0), ("kernel", 1e-6)):
        lm = LevenbergMarquardt(backend=backend, retries=[], max_iters=steps)
        res = lm.solve(problem, seeds=q0[:, None])
        assert bool((res.iterations == steps).all())
        torch.testing.assert_close(res.q[last_best], path[-1][last_best], atol=atol, rtol=0)


def test_unrolled_lm_checks_its_arguments(iiwa7):
    q = iiwa7.sample_q(4, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="steps"):
        unrolled_lm(iiwa7, q, iiwa7.fk(q), -1)
    with pytest.raises(ValueError, match=r"q0 must be \(N, n\)"):
        unrolled_lm(iiwa7, q[:3], iiwa7.fk(q), 1)


# ----------------------------------------------------------------------------- the loss
@pytest.mark.parametrize("inputs", ["position", "pose"])
def test_gradients_reach_every_parameter_and_are_finite(iiwa7, inputs):
    net = _net(inputs, 3)
    data = _data(iiwa7, 600, 4)
    module = net.build(data, iiwa7)
    q = data.q_train[:64]
    x = (data.pos_train[:64] if inputs == "position" else
         torch.cat([iiwa7.fk_pose(q)[:, :3, 3], iiwa7.fk_pose(q)[:, :3, 0],
                    iiwa7.fk_pose(q)[:, :3, 1]], dim=1)).float()  # fmt: skip
    # one head put exactly on the solution of its target: the error is 0 there, in float32
    with torch.no_grad():
        last = module.net.layers[-1]
        last.weight[:7] = 0.0
        last.bias[:7] = module.encode_q(q[0].float())
    loss = module.loss_fn(module, module.net(module.in_norm.encode(x)), q.float(), x)
    loss.backward()
    assert torch.isfinite(loss)
    grads = [p.grad for p in module.net.parameters()]
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads)
    assert all(float(g.abs().sum()) > 0 for g in grads)


def test_refined_error_is_below_the_seed_error_on_a_trained_net(iiwa7, pose_net):
    module = pose_net.module
    poses = iiwa7.fk_pose(iiwa7.sample_q(256, torch.Generator().manual_seed(5)))
    x = torch.cat([poses[:, :3, 3], poses[:, :3, 0], poses[:, :3, 1]], dim=1).float()
    module.robot = iiwa7
    with torch.no_grad():
        err_0, err_k, _ = refined_errors(module, module.net(module.in_norm.encode(x)), x)
    best_0, best_k = err_0.min(dim=1).values, err_k.min(dim=1).values
    assert float(best_k.median()) < 0.5 * float(best_0.median())


def test_fk_loss_is_unchanged(iiwa7):
    """loss=fk keeps the one-prediction net: n outputs, mean FK error + the limit penalty."""
    net = FFNNPredictor("ffnn_fk", [16, 16], loss="fk")
    data = _data(iiwa7, 300, 6)
    module = net.build(data, iiwa7)
    assert module.net.layers[-1].out_features == iiwa7.dof
    x, q = data.pos_train[:50].float(), data.q_train[:50].float()
    z = module.net(module.in_norm.encode(x))
    q_pred = module.decode_q(z)
    want = pose_errors(iiwa7, q_pred, x)[0].mean() + limit_penalty(q_pred, module.limits)
    torch.testing.assert_close(fk_loss(module, z, q, x), want)
    torch.testing.assert_close(module(x), q_pred)


def test_bad_loss_options_are_value_errors_naming_them():
    with pytest.raises(ValueError, match="'bogus'"):
        FFNNPredictor("x", [8], loss="bogus")
    with pytest.raises(ValueError, match="hypotheses=4 needs loss='refined'"):
        FFNNPredictor("x", [8], loss="fk", hypotheses=4)
    for key, value in (("hypotheses", 0), ("refine_steps", -1), ("seed_weight", -0.1),
                       ("mean_weight", float("nan"))):  # fmt: skip
        with pytest.raises(ValueError, match=key):
            FFNNPredictor("x", [8], loss="refined", **{key: value})


# ----------------------------------------------------------------------------- hypotheses
def test_winner_takes_all_heads_are_distinct(iiwa7, pose_net):
    poses = iiwa7.fk_pose(iiwa7.sample_q(64, torch.Generator().manual_seed(7)))
    heads = pose_net.predict_many(poses, 4)
    assert heads.shape == (64, 4, 7) and heads.dtype == torch.float64
    gap = (heads[:, :, None] - heads[:, None]).norm(dim=-1)  # (64, 4, 4) joint distances [rad]
    off_diag = gap[:, ~torch.eye(4, dtype=torch.bool)]
    assert float(off_diag.min(dim=1).values.median()) > 0.1
    torch.testing.assert_close(pose_net.predict(poses), heads[:, 0], atol=0, rtol=0)
    with pytest.raises(ValueError, match="k"):
        pose_net.predict_many(poses, 5)


def test_the_hybrid_refines_every_head(iiwa7, pose_net):
    problem = IKProblem(iiwa7, iiwa7.fk_pose(iiwa7.sample_q(40, torch.Generator().manual_seed(8))))
    stage = PredictorSolver(pose_net, name="net", n_samples=4, hand_on=4)
    first = stage.solve(problem)
    assert first.candidates.shape == (40, 4, 7)
    res = Pipeline([stage, LevenbergMarquardt()]).solve(problem, generator=torch.Generator())
    assert res.success_rate == 1.0


def test_checkpoint_round_trip_keeps_hypotheses_steps_and_predictions(iiwa7, pose_net, tmp_path):
    meta = save_checkpoint(pose_net, tmp_path / "net", {"kind": "ffnn", "class":
        "ikml.models.ffnn.FFNNPredictor", "robot_hash": iiwa7.hash, "dof": 7})  # fmt: skip
    assert meta["hypotheses"] == 4 and meta["refine_steps"] == 2
    assert meta["init"]["hypotheses"] == 4 and meta["init"]["loss"] == "refined"
    back = load_predictor(tmp_path / "net", iiwa7)
    assert back.hypotheses == 4 and back.refine_steps == 2
    poses = iiwa7.fk_pose(iiwa7.sample_q(100, torch.Generator().manual_seed(9)))  # torch path
    torch.testing.assert_close(back.predict_many(poses, 4), pose_net.predict_many(poses, 4))
    torch.testing.assert_close(back.predict(poses[:3]), pose_net.predict(poses[:3]))
    # a meta.json that says one head for a net of four is refused before anything is built
    _, meta = read_meta(tmp_path / "net")
    meta["init"]["hypotheses"] = 1
    meta["content_sha256"] = content_sha256(meta)
    (tmp_path / "net" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="hypotheses"):
        load_predictor(tmp_path / "net", iiwa7)


def test_checkpoints_without_the_new_fields_load_as_one_hypothesis(iiwa7, position_net, tmp_path):
    folder = tmp_path / "old"
    save_checkpoint(position_net, folder, {"kind": "ffnn", "class":
        "ikml.models.ffnn.FFNNPredictor", "robot_hash": iiwa7.hash, "dof": 7})  # fmt: skip
    _, meta = read_meta(folder)
    new_keys = ("hypotheses", "refine_steps", "seed_weight", "mean_weight", "refine_k",
                "refine_lambda_min")  # fmt: skip
    file = folder / meta["file"]
    ckpt = torch.load(file, weights_only=True)
    for key in new_keys:
        meta["init"].pop(key)
        meta.pop(key, None)
        ckpt["hyper_parameters"].pop(key)
    meta["init"]["loss"] = ckpt["hyper_parameters"]["loss"] = "fk"  # an old loss name
    torch.save(ckpt, file)
    meta["file_sha256"] = file_sha256(file)
    meta["content_sha256"] = content_sha256(meta)
    (folder / "meta.json").write_text(json.dumps(meta))
    old = load_predictor(folder, iiwa7)
    assert old.hypotheses == 1
    pos = iiwa7.fk(iiwa7.sample_q(8, torch.Generator().manual_seed(10)))
    torch.testing.assert_close(old.predict(pos), position_net.predict(pos))
    assert old.predict_many(pos, 1).shape == (8, 1, 7)


# ----------------------------------------------------------------------------- host fast path
def test_host_predict_many_equals_predict_many(iiwa7, pose_net, position_net):
    g = torch.Generator().manual_seed(11)
    for n in (1, 7, 300):  # one row, a few, and a batch over the thread threshold
        poses = iiwa7.fk_pose(iiwa7.sample_q(n, g))
        want = pose_net.predict_many(poses, 4).numpy()
        for rows in (poses[:, :3].numpy(), poses.numpy(), poses[:, :3].reshape(n, 12).numpy()):
            got = pose_net.host_predict_many(rows)
            assert got.shape == (n, 4, 7) and got.dtype == np.float64
            np.testing.assert_allclose(got, want, atol=2e-5, rtol=0)
        pos = poses[:, :3, 3]
        want = position_net.predict_many(pos, 1).numpy()
        np.testing.assert_allclose(position_net.host_predict_many(pos.numpy()), want, atol=2e-5)
        np.testing.assert_allclose(position_net.host_predict(pos.numpy()), want[:, 0], atol=2e-5)
    with pytest.raises(ValueError, match=r"\(B, 3, 4\) pose rows"):
        pose_net.host_predict_many(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"\(B, 3\) positions"):
        position_net.host_predict_many(np.zeros((2, 3, 4)))


@pytest.mark.parametrize("act", ["SiLU", "ReLU", "Tanh"])
def test_compiled_mlp_matches_torch(act):
    """Widths off the 8-float padding, a wider layer before a narrower one, several rows."""
    from ikml.kernels.mlp import ACTIVATIONS, mlp_forward, pack

    torch.manual_seed(0)
    cls = getattr(torch.nn, act)
    net = torch.nn.Sequential(torch.nn.Linear(9, 20), cls(), torch.nn.Linear(20, 11), cls(),
                              torch.nn.Linear(11, 13))  # fmt: skip
    layers = [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in net[::2]]
    x = np.random.default_rng(0).standard_normal((5, 9))
    with torch.no_grad():
        want = net(torch.from_numpy(x).float()).numpy()
    got = mlp_forward(x, *pack(layers), ACTIVATIONS[f"torch.nn.{act}"])
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)


def test_table4_scores_a_multi_head_net_on_its_best_head(iiwa7, pose_net):
    from ikml.tables.table4 import best_head, fitness_mm, fitness_targets
    from ikml.train import evaluate_predictor

    metrics = evaluate_predictor(pose_net, iiwa7, _data(iiwa7, 400, 5), 300, 0)
    targets = fitness_targets(iiwa7, 300, 0, "pose")
    head0 = fitness_mm(iiwa7, pose_net.predict(targets), targets)
    assert metrics["fitness_mm"] < head0["fitness_mm"]  # WTA heads: head 0 covers a share
    heads = pose_net.predict_many(targets, 4)
    best = best_head(iiwa7, heads, targets)
    err = [fitness_mm(iiwa7, heads[:, h], targets)["fitness_mm_p50"] for h in range(4)]
    assert fitness_mm(iiwa7, best, targets)["fitness_mm_p50"] <= min(err)
    assert metrics["fitness_mm"] == pytest.approx(fitness_mm(iiwa7, best, targets)["fitness_mm"])


# ----------------------------------------------------------------------------- fused hybrid
def _unfused(pipe: Pipeline):
    """The same pipeline run stage by stage (the oracle of the fused call)."""
    twin = Pipeline(pipe.stages, name=pipe.name)
    twin._fused = False
    return twin


@pytest.mark.parametrize(
    "stage_kw, lm_kw",
    [
        ({"n_samples": 4, "hand_on": 2}, {}),
        ({"n_samples": 4, "hand_on": 4}, {"seeds_per_round": 1, "seed_round_iters": 3}),
        ({"n_samples": 4, "hand_on": 1}, {"retries": [2]}),
        ({"n_samples": 1}, {}),
    ],
)
def test_a_compiled_net_and_its_refiner_run_as_one_call_bit_for_bit(iiwa7, pose_net, stage_kw,
                                                                      lm_kw):  # fmt: skip
    """Predict, rank and refine in one compiled call: the stage-by-stage result exactly."""
    pipe = Pipeline([PredictorSolver(pose_net, name="net", **stage_kw),
                     LevenbergMarquardt(**lm_kw)])  # fmt: skip
    slow = _unfused(pipe)
    poses = iiwa7.fk_pose(iiwa7.sample_q(64, torch.Generator().manual_seed(21)))
    for b in (1, 5, 64):
        problem = IKProblem(iiwa7, poses[:b])
        a = pipe.solve(problem, generator=torch.Generator().manual_seed(3))
        c = slow.solve(problem, generator=torch.Generator().manual_seed(3))
        assert list(a.stage_times_s) == ["0:net+1:lm"]  # one call
        assert list(c.stage_times_s) == ["0:net", "1:lm"]
        for field in ("q", "err_mm", "rot_err_deg", "success", "iterations"):
            torch.testing.assert_close(getattr(a, field), getattr(c, field), atol=0, rtol=0)
        assert a.success_rate >= 0.9


def test_a_position_net_fuses_with_newton_on_position_targets(iiwa7, position_net):
    from ikml.solvers import NewtonRaphson

    pipe = Pipeline([PredictorSolver(position_net, name="nn"), NewtonRaphson()])
    targets = iiwa7.fk(iiwa7.sample_q(20, torch.Generator().manual_seed(22)))
    a = pipe.solve(IKProblem(iiwa7, targets), generator=torch.Generator().manual_seed(1))
    c = _unfused(pipe).solve(IKProblem(iiwa7, targets), generator=torch.Generator().manual_seed(1))
    assert list(a.stage_times_s) == ["0:nn+1:nr"]
    torch.testing.assert_close(a.q, c.q, atol=0, rtol=0)
    torch.testing.assert_close(a.iterations, c.iterations, atol=0, rtol=0)


@pytest.mark.parametrize("kind", ["position", "axis", "pose"])
def test_a_tree_and_its_refiner_run_as_one_call_bit_for_bit(iiwa7, kind):
    """dtnr / dtlm: the tree walk inside the refiner's compiled call (`TreeWalk`), the
    stage-by-stage result exactly, at every batch size and on one thread or two; a position
    tree's other target kinds run stage by stage (the net's rule)."""
    from sklearn.tree import DecisionTreeRegressor

    from ikml.models.base import TrainData
    from ikml.models.sklearn import SklearnPredictor
    from ikml.solvers import NewtonRaphson

    gen = torch.Generator().manual_seed(31)
    q = iiwa7.sample_q(3000, gen)
    pos = iiwa7.fk(q)
    tree = SklearnPredictor(DecisionTreeRegressor(random_state=0), name="tree")
    tree.fit(TrainData(pos[:2500], q[:2500], pos[2500:], q[2500:]), robot=iiwa7)
    for refiner in (NewtonRaphson(), LevenbergMarquardt(retries=[3], threads=2)):
        pipe = Pipeline([PredictorSolver(tree, name="tree"), refiner])
        slow = _unfused(pipe)
        qt = iiwa7.sample_q(300, gen)
        targets = {"position": iiwa7.fk(qt), "pose": iiwa7.fk_pose(qt)}.get(kind)
        if kind == "axis":
            pose = iiwa7.fk_pose(qt)
            targets = torch.cat([pose[:, :3, 3], pose[:, :3, 2]], dim=1)
        for b in (1, 7, 300):
            problem = IKProblem(iiwa7, targets[:b])
            a = pipe.solve(problem, generator=torch.Generator().manual_seed(4))
            c = slow.solve(problem, generator=torch.Generator().manual_seed(4))
            fused = f"0:tree+1:{refiner.name}"
            assert (list(a.stage_times_s) == [fused]) == (kind == "position")
            for field in ("q", "err_mm", "success", "iterations"):
                torch.testing.assert_close(getattr(a, field), getattr(c, field), atol=0, rtol=0)
        assert a.success_rate >= 0.85  # the 300 targets


def test_the_hybrid_runs_stage_by_stage_where_one_call_cannot(iiwa7, pose_net):
    """Given seeds, a history, float32 LM, jitter and a tensor call on the graph take the
    stage-by-stage path (and still solve); a large batch stays one call."""
    poses = iiwa7.fk_pose(iiwa7.sample_q(80, torch.Generator().manual_seed(23)))
    stage = PredictorSolver(pose_net, name="net", n_samples=4, hand_on=2)
    pipe = Pipeline([stage, LevenbergMarquardt()])
    seeds = iiwa7.sample_q(3, torch.Generator().manual_seed(24))[:, None]
    cases = [
        (pipe, IKProblem(iiwa7, poses[:3]), seeds),
        (pipe, IKProblem(iiwa7, poses[:3].clone().requires_grad_()), None),
        (pipe, IKProblem(iiwa7, poses[:3], history=True), None),
        (Pipeline([stage, LevenbergMarquardt(dtype="float32")]), IKProblem(iiwa7, poses[:3]),
         None),
        (Pipeline([PredictorSolver(pose_net, name="net", n_samples=4, jitter_rad=0.1),
                   LevenbergMarquardt()]), IKProblem(iiwa7, poses[:3]), None),
    ]  # fmt: skip
    for solver, problem, given in cases:
        res = solver.solve(problem, given, generator=torch.Generator().manual_seed(0))
        assert list(res.stage_times_s) == ["0:net", "1:lm"]
        assert res.success_rate >= 0.9
    big = pipe.solve(IKProblem(iiwa7, poses), generator=torch.Generator().manual_seed(0))
    assert list(big.stage_times_s) == ["0:net+1:lm"] and big.success_rate >= 0.9


# ----------------------------------------------------------------------------- configs
def test_ffnn_pose_configs_rank_every_hypothesis_and_hand_the_best_to_lm():
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        model = compose("train", overrides=["model=ffnn_pose"]).model
        old = compose("train", overrides=["model=ffnn_pose_fk"]).model
        hybrid = compose("eval", overrides=["hybrid=ffnn_pose_lm"]).hybrid
    assert model.loss == "refined" and model.hypotheses > 1 and model.refine_steps >= 1
    assert old.loss == "fk" and old.hypotheses == 1
    first = hybrid.stages["0"]
    # every head is ranked; LM tries them best first, one round each, before random restarts
    assert first.n_samples == model.hypotheses and first.jitter_rad == 0.0
    assert 1 <= first.hand_on <= first.n_samples
    lm = hybrid.stages["1"]
    assert lm.seeds_per_round == 1 and 1 <= lm.seed_round_iters < lm.max_iters

"""Learned predictors: configs compose, models learn, checkpoints round-trip and refuse misuse."""

from __future__ import annotations

import json
import math
from pathlib import Path

import lightning as L
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

import ikml
from ikml.models import Normalizer, Predictor, TrainData, load_predictor
from ikml.models.base import save_checkpoint
from ikml.models.ffnn import FFNNPredictor
from ikml.models.net import FFNN
from ikml.models.sklearn import PolynomialPredictor
from ikml.problem import IKProblem
from ikml.registry import conf_dir
from ikml.solvers.predictor import PredictorSolver
from ikml.solvers.protocol import Solver
from ikml.tables.table4 import fitness_mm, regression_metrics, wrap_to_pi

MODEL_NAMES = sorted(p.stem for p in (conf_dir() / "model").glob("*.yaml"))
# small nets and short schedules so every model trains in seconds on 2 CPU cores
FAST = {
    "ffnn": [
        "model.hidden=[32,32,32,32,32,32,32,32,32,32,32,32]",
        "model.batch_size=64",
        "model.max_epochs=8",
    ],
}


pytestmark = pytest.mark.usefixtures("one_thread")


def compose_train(overrides: list[str]):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        return compose("train", overrides=["paths.output_dir=.", *overrides])


def fast_overrides(name: str) -> list[str]:
    family = "ffnn" if name.startswith("ffnn") else name
    return FAST.get(family, [])


def synthetic(robot, n: int, seed: int) -> TrainData:
    gen = torch.Generator().manual_seed(seed)
    q = robot.sample_q(n, generator=gen)
    pos = robot.fk(q)
    m = int(0.75 * n)
    return TrainData(pos[:m], q[:m], pos[m:], q[m:])


@pytest.fixture(scope="module")
def data(iiwa7) -> TrainData:
    return synthetic(iiwa7, 2400, seed=7)


@pytest.fixture(scope="module")
def targets(iiwa7) -> torch.Tensor:
    gen = torch.Generator().manual_seed(99)
    return iiwa7.fk(iiwa7.sample_q(2000, generator=gen))


def make_trainer(max_epochs: int = 1, **kw) -> L.Trainer:
    return L.Trainer(
        accelerator="cpu",
        devices=1,
        max_epochs=max_epochs,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        **kw,
    )


def fit_model(name: str, data: TrainData, robot, extra: list[str] = ()) -> Predictor:
    cfg = compose_train([f"model={name}", *fast_overrides(name), *extra])
    predictor = instantiate(cfg.model, _convert_="partial")
    L.seed_everything(0)
    predictor.fit(data, robot=robot, trainer=make_trainer(int(cfg.trainer.max_epochs)))
    return predictor


# ---------------------------------------------------------------------------- configs
@pytest.mark.parametrize("name", MODEL_NAMES)
def test_every_model_config_composes_and_builds_a_predictor(name):
    cfg = compose_train([f"model={name}"])
    predictor = instantiate(cfg.model, _convert_="partial")
    assert isinstance(predictor, Predictor)
    assert cfg.save_dir.endswith(f"/iiwa7/{cfg.model.name}")


def test_model_groups_cover_the_issue():
    assert {"linear", "poly", "tree", "ffnn", "knn", "ffnn_paper"} <= set(MODEL_NAMES)


def test_ffnn_has_the_papers_13_layers_as_configured():
    cfg = compose_train(["model=ffnn"])
    predictor = instantiate(cfg.model, _convert_="partial")
    net = FFNN(predictor.hidden, predictor.activation)
    assert net.n_linear == len(cfg.model.hidden) + 1 == 13
    linears = [m for m in net.layers if isinstance(m, torch.nn.Linear)]
    assert linears[0].in_features == 3 and linears[-1].out_features == 7
    assert compose_train(["model=ffnn_paper"]).trainer.max_epochs == 100
    short = FFNN([8, 8, 8], "torch.nn.Tanh")
    assert short.n_linear == 4


def test_poly_sweep_degree_reaches_the_estimator():
    cfg = compose_train(["model=poly", "model.degree=5", "label=poly_d${model.degree}"])
    predictor = instantiate(cfg.model)
    assert predictor.degree == 5
    assert predictor.estimator.steps[0][1].degree == 5
    assert cfg.save_dir.endswith("/iiwa7/poly_d5")


def test_bad_model_options_raise_value_errors():
    with pytest.raises(ValueError, match="loss"):
        FFNNPredictor(name="x", hidden=[4], loss="l1")
    with pytest.raises(ValueError, match="activation"):
        FFNN([4], "torch.nn.NotAThing")
    with pytest.raises(ValueError, match="degree"):
        PolynomialPredictor(degree=0)


FFNN_CONFIGS = [name for name in MODEL_NAMES if name.startswith("ffnn")]


@pytest.mark.parametrize("name", FFNN_CONFIGS)
def test_the_loss_options_are_one_dataclass_from_config_to_checkpoint(name, iiwa7, tmp_path):
    """Every loss option a config sets reaches the predictor's `LossOptions`, the module's
    hyper-parameters and the checkpoint's init under its own key, with the config's value."""
    from ikml.models.base import read_meta
    from ikml.models.losses import LossOptions

    cfg = compose_train([f"model={name}", "model.hidden=[8,8]"])
    predictor = instantiate(cfg.model, _convert_="partial")
    in_config = {k: cfg.model[k] for k in LossOptions.names() if k in cfg.model}
    assert in_config, "the config sets no loss option"
    assert predictor.losses == LossOptions(**in_config)
    for key, value in in_config.items():
        assert getattr(predictor, key) == value  # still read as attributes
    predictor.module = predictor.build(synthetic(iiwa7, 120, seed=1), iiwa7)
    hp = predictor.module.hparams
    assert {k: hp[k] for k in LossOptions.names()} == predictor.losses.as_dict()
    save_checkpoint(predictor, tmp_path / name, {"kind": "ffnn", "class":
        "ikml.models.ffnn.FFNNPredictor", "robot_hash": iiwa7.hash, "dof": 7})  # fmt: skip
    _, meta = read_meta(tmp_path / name)
    assert {k: meta["init"][k] for k in LossOptions.names()} == predictor.losses.as_dict()
    assert load_predictor(tmp_path / name).losses == predictor.losses


def test_loss_options_are_validated_in_one_place():
    from ikml.config import build as build_config
    from ikml.models.losses import LossOptions
    from ikml.models.training import FFNNModule

    layout = ([8], "torch.nn.SiLU", [0.0] * 3, [1.0] * 3, [0.0] * 7, [1.0] * 7, [[-1.0, 1.0]] * 7)
    for bad, fragment in (
        ({"rot_weight": -1.0}, "rot_weight must be a finite number >= 0"),
        ({"rot_warmup_epochs": 1.5}, "rot_warmup_epochs must be an integer"),
        ({"limit_weight": float("inf")}, "limit_weight must be a finite number"),
        ({"refine_steps": 65}, r"refine_steps must be an integer in \[0, 64\]"),
        ({"loss": ["mse"]}, "unknown loss"),
    ):
        for build in (LossOptions, lambda **kw: FFNNPredictor("x", [8], **kw),
                      lambda **kw: FFNNModule(*layout, **kw)):  # fmt: skip
            with pytest.raises(ValueError, match=fragment):
                build(**bad)
    # an option the dataclass does not know is refused, not ignored
    with pytest.raises(TypeError, match="seed_wieght"):
        FFNNPredictor("x", [8], seed_wieght=0.1)
    cfg = compose_train(["model=ffnn", "+model.seed_wieght=0.1"])
    with pytest.raises(ValueError, match=r"model: .*seed_wieght"):
        build_config(cfg.model, "model")


# ---------------------------------------------------------------------------- metrics
def test_regression_metrics_flavours(gen):
    q = torch.rand(500, 7, generator=gen, dtype=torch.float64) * 4 - 2
    perfect = regression_metrics(q, q)
    assert perfect["r2"] == pytest.approx(1.0) and perfect["mse_rad2"] == pytest.approx(0.0)
    mean = regression_metrics(q.mean(0).expand_as(q), q)
    assert mean["r2"] == pytest.approx(0.0, abs=1e-12)
    worse = regression_metrics(-q, q)
    assert worse["r2"] < 0 and worse["r2_abs"] == pytest.approx(-worse["r2"])
    # a prediction off by a full turn is the same joint angle: only r2_angle sees that
    turned = regression_metrics(q + 2 * math.pi, q)
    assert turned["r2"] < -1 and turned["r2_angle"] == pytest.approx(1.0)


def test_wrap_to_pi(gen):
    a = (torch.rand(1000, generator=gen, dtype=torch.float64) - 0.5) * 40
    w = wrap_to_pi(a)
    assert bool(((w > -math.pi) & (w <= math.pi)).all())
    assert torch.allclose(torch.cos(w), torch.cos(a)) and torch.allclose(torch.sin(w), torch.sin(a))


def test_normalizer_round_trip(gen):
    x = torch.randn(100, 3, generator=gen, dtype=torch.float64) * 5 + 2
    norm = Normalizer.fit(x)
    z = norm.encode(x)
    assert torch.allclose(z.mean(0), torch.zeros(3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(norm.decode(z), x)
    again = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    assert torch.equal(again.encode(x), z)
    ident = Normalizer.fit(x, enabled=False)
    assert torch.equal(ident.encode(x), x)


# ---------------------------------------------------------------------------- learning
@pytest.fixture(scope="module")
def fitted(iiwa7, data) -> dict[str, Predictor]:
    torch.set_num_threads(1)
    return {
        name: fit_model(name, data, iiwa7)
        for name in ("linear", "poly", "tree", "knn", "ffnn", "ffnn_fk")
    }


def mean_baseline_mm(robot, data, targets) -> float:
    q_mean = data.q_train.mean(dim=0).expand(targets.shape[0], -1)
    return fitness_mm(robot, q_mean, targets)["fitness_mm"]


@pytest.mark.parametrize("name", ["poly", "tree", "knn", "ffnn", "ffnn_fk"])
def test_model_beats_the_mean_prediction_on_fitness(name, fitted, iiwa7, data, targets):
    got = fitness_mm(iiwa7, fitted[name].predict(targets), targets)["fitness_mm"]
    assert got < mean_baseline_mm(iiwa7, data, targets)


def test_linear_beats_the_mean_in_joint_space(fitted, data):
    # least squares is only guaranteed to beat the mean on its own objective (train MSE);
    # on position error it does not (Table 4's point; see the report)
    pred = fitted["linear"].predict(data.pos_train)
    mse = ((pred - data.q_train) ** 2).mean()
    mse_mean = ((data.q_train.mean(0) - data.q_train) ** 2).mean()
    assert mse < mse_mean


def test_knn_returns_real_solutions_of_nearby_targets(fitted, iiwa7, data):
    # at a training position the nearest neighbour is that row: its joints are an exact solution
    pred = fitted["knn"].predict(data.pos_train[:50])
    assert torch.allclose(pred, data.q_train[:50])


def test_fk_loss_beats_mse_loss_on_position(fitted, iiwa7, targets):
    err = {
        n: fitness_mm(iiwa7, fitted[n].predict(targets), targets)["fitness_mm"]
        for n in ("ffnn", "ffnn_fk")
    }
    assert err["ffnn_fk"] < err["ffnn"]


def test_tree_records_its_depth(iiwa7, data):
    cfg = compose_train(["model=tree"])
    predictor = instantiate(cfg.model)
    facts = predictor.fit(data, robot=iiwa7)
    assert facts["tree_depth"] == predictor.estimator.get_depth() > 5
    assert facts["tree_leaves"] > 1


# ---------------------------------------------------------------------------- checkpoints
def save(predictor: Predictor, robot, folder: Path, name: str) -> Path:
    meta = {
        "name": name,
        "kind": predictor.kind,
        "class": f"{type(predictor).__module__}.{type(predictor).__qualname__}",
        "robot": robot.name,
        "robot_hash": robot.hash,
        "dof": robot.dof,
    }
    save_checkpoint(predictor, folder, meta)
    return folder


def model_path(folder: Path) -> Path:
    return folder / json.loads((folder / "meta.json").read_text())["file"]


@pytest.mark.parametrize("name", ["linear", "poly", "tree", "knn", "ffnn"])
def test_save_load_round_trip_gives_identical_predictions(name, fitted, iiwa7, targets, tmp_path):
    folder = save(fitted[name], iiwa7, tmp_path / name, name)
    loaded = load_predictor(folder, robot="iiwa7")
    assert type(loaded) is type(fitted[name])
    assert torch.equal(loaded.predict(targets), fitted[name].predict(targets))
    assert loaded.meta["robot_hash"] == iiwa7.hash
    assert not list(folder.glob("*.tmp"))


def test_checkpoint_of_another_robot_is_refused(iiwa7_std, iiwa7, tmp_path):
    other = synthetic(iiwa7_std, 400, seed=3)
    predictor = fit_model("knn", other, iiwa7_std)
    folder = save(predictor, iiwa7_std, tmp_path / "knn", "knn")
    with pytest.raises(ValueError, match="iiwa7_std"):
        load_predictor(folder, robot=iiwa7)
    assert load_predictor(folder, robot=iiwa7_std).predict(other.pos_val).shape == (100, 7)
    solver = PredictorSolver(str(folder), name="knn")
    problem = IKProblem(iiwa7, iiwa7.fk(iiwa7.sample_q(4)))
    with pytest.raises(ValueError, match="trained on robot 'iiwa7_std'"):
        solver.solve(problem)


def test_missing_checkpoint_names_the_training_command(iiwa7, tmp_path):
    with pytest.raises(ValueError, match=r"python -m ikml.train model=tree"):
        load_predictor(tmp_path / "checkpoints" / "iiwa7" / "tree")
    solver = PredictorSolver(tmp_path / "nowhere" / "tree", name="tree")
    with pytest.raises(ValueError, match="model=tree"):
        solver.solve(IKProblem(iiwa7, torch.zeros(2, 3, dtype=torch.float64)))


def test_corrupt_checkpoints_raise_value_errors(fitted, iiwa7, tmp_path):
    folder = save(fitted["tree"], iiwa7, tmp_path / "tree", "tree")
    model_path(folder).write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="corrupt"):
        load_predictor(folder)
    (folder / "meta.json").write_text("{ not json")
    with pytest.raises(ValueError, match="corrupt"):
        load_predictor(folder)
    (folder / "meta.json").write_text(json.dumps({"kind": "sklearn"}))
    with pytest.raises(ValueError, match="missing keys"):
        load_predictor(folder)
    ffnn = save(fitted["ffnn"], iiwa7, tmp_path / "ffnn", "ffnn")
    model_path(ffnn).write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="corrupt"):
        load_predictor(ffnn)


def test_foreign_classes_are_not_loaded(fitted, iiwa7, tmp_path):
    folder = save(fitted["linear"], iiwa7, tmp_path / "linear", "linear")
    meta = json.loads((folder / "meta.json").read_text())
    meta["class"] = "os.system"
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="refusing"):
        load_predictor(folder)


# ---------------------------------------------------------------------------- solver
def test_predictor_solver_is_a_one_shot_solver(fitted, iiwa7, targets, gen):
    solver = PredictorSolver(fitted["tree"], name="tree")
    assert isinstance(solver, Solver)
    problem = IKProblem(iiwa7, targets[:64].to(torch.float32))
    seeds = iiwa7.sample_q(64, generator=gen)
    res = solver.solve(problem, seeds)
    assert res.q.dtype == torch.float64 and res.q.shape == (64, 7)
    assert int(res.iterations.abs().sum()) == 0
    assert bool(iiwa7.within_limits(res.q).all())
    # seeds are ignored: the same answer without them
    assert torch.equal(solver.solve(problem).q, res.q)
    expected = iiwa7.clamp(fitted["tree"].predict(targets[:64].to(torch.float32)))
    assert torch.equal(res.q, expected)


def test_predictions_are_clamped_to_the_limits(fitted, iiwa7, targets):
    raw = fitted["poly"].predict(targets)
    res = PredictorSolver(fitted["poly"]).solve(IKProblem(iiwa7, targets))
    assert bool(iiwa7.within_limits(res.q).all())
    inside = iiwa7.within_limits(raw)
    assert torch.equal(res.q[inside], raw[inside])


def test_jittered_samples_never_do_worse(fitted, iiwa7, targets):
    problem = IKProblem(iiwa7, targets[:200])
    one = PredictorSolver(fitted["knn"]).solve(problem)
    many = PredictorSolver(fitted["knn"], n_samples=16, jitter_rad=0.05).solve(
        problem, generator=torch.Generator().manual_seed(0)
    )
    assert bool((many.err_mm <= one.err_mm + 1e-9).all())
    assert float(many.err_mm.mean()) < float(one.err_mm.mean())


def test_predictor_solver_validates_options():
    with pytest.raises(ValueError, match="n_samples"):
        PredictorSolver("x", n_samples=0)
    with pytest.raises(ValueError, match="jitter_rad"):
        PredictorSolver("x", jitter_rad=-1.0)


def test_solver_configs_point_at_checkpoints(tmp_path):
    """Every predictor solver extends one template: its name picks its checkpoint folder."""
    from hydra import compose, initialize_config_dir

    for name in ("linear", "poly", "tree", "knn", "ffnn", "ffnn_fk"):
        with initialize_config_dir(str(conf_dir()), version_base="1.3"):
            cfg = compose("solve", overrides=[f"+solver={name}", f"paths.root_dir={tmp_path}"])
        assert cfg.solver._target_ == "ikml.solvers.predictor.PredictorSolver"
        assert cfg.solver.predictor == f"{tmp_path}/checkpoints/iiwa7/{name}"
        assert cfg.solver.name == name
    # an Appendix 1 label (python -m ikml.train model=poly label=poly_d6) is the same method
    solver = ikml.get_solver("poly", name="poly_d6")
    assert solver.name == "poly_d6" and "iiwa7/poly_d6" in repr(solver)

"""Checkpoints and datasets are data, never code: what a hostile or careless file can do.

Each test crafts the file an attacker (or an accident) would leave, with its hashes made
consistent where the point is that the parser, not the integrity check, refuses it.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import ikml
from ikml.data import ensure_dataset, load_dataset
from ikml.files import file_sha256, write_json_atomic
from ikml.models.base import TrainData, content_sha256, load_predictor, save_checkpoint
from ikml.models.ffnn import FFNNPredictor
from ikml.models.sklearn import SklearnPredictor

TINY = {"name": "tiny", "grid_per_joint": 3, "noise_rad": 0.1, "test_fraction": 0.25, "seed": 0}


def _data(robot, n: int = 300, seed: int = 0) -> TrainData:
    gen = torch.Generator().manual_seed(seed)
    q = robot.sample_q(n, gen)
    pos = robot.fk(q)
    return TrainData(pos[: n - 50], q[: n - 50], pos[n - 50 :], q[n - 50 :])


def _meta(robot, predictor, name: str) -> dict:
    cls = type(predictor)
    return {
        "name": name,
        "kind": predictor.kind,
        "class": f"{cls.__module__}.{cls.__qualname__}",
        "robot": robot.name,
        "robot_hash": robot.hash,
        "dof": robot.dof,
    }


def _linear(robot, folder: Path, seed: int = 0) -> SklearnPredictor:
    from sklearn.linear_model import LinearRegression

    predictor = SklearnPredictor(LinearRegression(), name="linear")
    predictor.fit(_data(robot, seed=seed), robot=robot)
    save_checkpoint(predictor, folder, _meta(robot, predictor, "linear"))
    return predictor


def _read(folder: Path) -> dict:
    return json.loads((folder / "meta.json").read_text())


def _rehash(folder: Path, meta: dict) -> None:
    """What a careful attacker does: make meta.json's hashes match the crafted content."""
    meta["file_sha256"] = file_sha256(folder / meta["file"])
    meta["content_sha256"] = content_sha256(meta)
    write_json_atomic(folder / "meta.json", meta)


def _rewrite_schema(file: Path, edit) -> None:
    with zipfile.ZipFile(file) as zf:
        files = {n: zf.read(n) for n in zf.namelist()}
    schema = json.loads(files["schema.json"])
    edit(schema)
    files["schema.json"] = json.dumps(schema).encode()
    with zipfile.ZipFile(file, "w") as zf:
        for name, blob in files.items():
            zf.writestr(name, blob)


# ---------------------------------------------------------------------------- code in a file
def test_exec_payload_in_a_skops_file_never_runs_and_is_refused(iiwa7, tmp_path):
    folder = tmp_path / "ckpt" / "iiwa7" / "lrnr"
    _linear(iiwa7, folder)
    meta = _read(folder)
    marker = tmp_path / "PWNED"

    def plant(schema):
        # skops rebuilds a ConstructorFromReduceNode as module.class(*content): here exec(code)
        code = f"open({str(marker)!r}, 'w').write('ran')"
        schema["content"]["content"]["evil_"] = {
            "__class__": "exec",
            "__module__": "builtins",
            "__loader__": "ConstructorFromReduceNode",
            "content": {
                "__class__": "tuple",
                "__module__": "builtins",
                "__loader__": "TupleNode",
                "content": [
                    {
                        "__class__": "str",
                        "__module__": "builtins",
                        "__loader__": "JsonNode",
                        "content": json.dumps(code),
                        "is_json": True,
                    }
                ],
            },
        }
        schema["content"]["key_types"]["content"].append(
            {"__class__": "str", "__module__": "builtins", "__loader__": "TypeNode"}
        )

    _rewrite_schema(folder / meta["file"], plant)
    _rehash(folder, meta)
    with pytest.raises(ValueError, match=r"builtins\.exec"):
        load_predictor(folder)
    assert not marker.exists()
    # through the public API, from a working directory holding the planted checkpoint
    solver = ikml.solvers.PredictorSolver(str(folder), name="lr")
    with pytest.raises(ValueError, match="refusing"):
        solver.solve(ikml.IKProblem(iiwa7, iiwa7.fk(iiwa7.sample_q(2))))
    assert not marker.exists()


def test_default_trusted_but_foreign_estimator_is_refused(iiwa7, tmp_path):
    """skops trusts every sklearn estimator by default; the allowlist is exact per kind."""
    folder = tmp_path / "linear"
    _linear(iiwa7, folder)
    meta = _read(folder)
    _rewrite_schema(
        folder / meta["file"],
        lambda s: s.update(
            {"__module__": "sklearn.ensemble._forest", "__class__": "RandomForestRegressor"}
        ),
    )
    _rehash(folder, meta)
    with pytest.raises(ValueError, match="RandomForestRegressor"):
        load_predictor(folder)


def test_untrusted_estimator_is_refused_before_training(iiwa7):
    from sklearn.ensemble import RandomForestRegressor

    with pytest.raises(ValueError, match=r"RandomForestRegressor.*allowlist"):
        SklearnPredictor(RandomForestRegressor(), name="forest")


def test_out_of_range_tree_indices_are_refused(iiwa7, tmp_path):
    from sklearn.tree import DecisionTreeRegressor

    predictor = SklearnPredictor(DecisionTreeRegressor(max_depth=4, random_state=0), name="tree")
    predictor.fit(_data(iiwa7), robot=iiwa7)
    folder = tmp_path / "tree"
    save_checkpoint(predictor, folder, _meta(iiwa7, predictor, "tree"))
    assert load_predictor(folder).predict(torch.zeros(2, 3, dtype=torch.float64)).shape == (2, 7)
    meta = _read(folder)
    with zipfile.ZipFile(folder / meta["file"]) as zf:
        files = {n: zf.read(n) for n in zf.namelist()}
    nodes_file = None
    # the tree's node records are the npy with a structured dtype holding 'left_child'
    for name, blob in files.items():
        if name.endswith(".npy"):
            arr = np.load(io.BytesIO(blob), allow_pickle=False)
            if arr.dtype.names and "left_child" in arr.dtype.names:
                arr["left_child"][0] = 10**6  # a child index far past the node array
                out = io.BytesIO()
                np.save(out, arr)
                files[name] = out.getvalue()
                nodes_file = name
    assert nodes_file is not None
    with zipfile.ZipFile(folder / meta["file"], "w") as zf:
        for name, blob in files.items():
            zf.writestr(name, blob)
    _rehash(folder, meta)
    with pytest.raises(ValueError, match="out of range"):
        load_predictor(folder)


def _crafted(robot, folder: Path, estimator, edit, predictor_cls=SklearnPredictor, **init):
    """Fit ``estimator``, let ``edit`` tamper with the fitted one, and save it with every hash
    recomputed (save_checkpoint does what a careful attacker would)."""
    predictor = predictor_cls(estimator, **init) if estimator is not None else predictor_cls(**init)
    predictor.fit(_data(robot), robot=robot)
    edit(predictor.estimator)
    save_checkpoint(predictor, folder, _meta(robot, predictor, predictor.name))
    return folder


def _tree_back_edge(est) -> None:
    """Root and its left child both lead to that child: a cycle every walk enters."""
    left, right = est.tree_.children_left, est.tree_.children_right
    assert left[1] != -1  # node 1 is internal, so the leaf rule still holds
    left[0] = right[0] = left[1] = right[1] = 1


def test_a_tree_whose_children_point_back_is_refused_at_load(iiwa7, tmp_path):
    from sklearn.tree import DecisionTreeRegressor

    folder = _crafted(
        iiwa7,
        tmp_path / "tree",
        DecisionTreeRegressor(max_depth=4, random_state=0),
        _tree_back_edge,
        name="tree",
    )
    with pytest.raises(ValueError, match=r"children_left.*after"):
        load_predictor(folder)


def test_a_tree_with_a_nan_leaf_value_is_refused_at_load(iiwa7, tmp_path):
    from sklearn.tree import DecisionTreeRegressor

    def poison(est):
        est.tree_.value[-1, 2, 0] = np.nan  # one leaf's joint 2: NaN for every target in it

    folder = _crafted(
        iiwa7, tmp_path / "tree", DecisionTreeRegressor(max_depth=4, random_state=0), poison,
        name="tree",
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"tree_\.value must be finite"):
        load_predictor(folder)


def test_a_tree_whose_nodes_share_a_child_is_refused_at_load(iiwa7, tmp_path):
    from sklearn.tree import DecisionTreeRegressor

    def share(est):
        left, right = est.tree_.children_left, est.tree_.children_right
        right[0] = left[0]  # two edges into node 1: not a tree any more

    folder = _crafted(
        iiwa7, tmp_path / "tree", DecisionTreeRegressor(max_depth=4, random_state=0), share,
        name="tree",
    )  # fmt: skip
    with pytest.raises(ValueError, match="one parent"):
        load_predictor(folder)


def test_the_compiled_tree_walk_is_bounded_by_the_depth():
    """Second guard: even on a cyclic tree the compiled walk stops after max_depth steps
    (in a subprocess: before the bound it never returned)."""
    code = """
import types
import numpy as np
from ikml.kernels.tree import tree_arrays, tree_predict

tree = types.SimpleNamespace(
    children_left=np.array([1, 1, -1], dtype=np.intp),
    children_right=np.array([2, 1, -1], dtype=np.intp),
    feature=np.array([0, 0, -2], dtype=np.intp),
    threshold=np.array([1.0, 1.0, -2.0]),
    value=np.zeros((3, 2, 1)),
    max_depth=2,
)
zeros, ones = np.zeros(3), np.ones(3)
arrays = tree_arrays(tree, zeros, ones, zeros[:2], ones[:2])
print(tree_predict(np.array([[5.0, 0, 0]]), arrays))  # the right leaf: fine
try:
    tree_predict(np.zeros((1, 3)), arrays)
except ValueError as exc:
    print("refused:", exc)
"""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "refused:" in proc.stdout and "max_depth" in proc.stdout


def _knn(**kw):
    from sklearn.neighbors import KNeighborsRegressor

    return KNeighborsRegressor(n_neighbors=1, algorithm="kd_tree", **kw)


def _set(**attrs):
    def edit(est):
        for name, value in attrs.items():
            setattr(est, name, value(est) if callable(value) else value)

    return edit


@pytest.mark.parametrize(
    ("attrs", "field"),
    [
        ({"n_neighbors": 10**8}, "n_neighbors"),
        ({"n_neighbors": 1e8}, "n_neighbors"),
        ({"n_neighbors": -3}, "n_neighbors"),
        ({"n_neighbors": 0}, "n_neighbors"),
        ({"_y": lambda e: e._y[:-10]}, "_y"),
        ({"_y": lambda e: e._y[:, :5]}, "_y"),
        ({"_y": lambda e: e._y.astype(object)}, "_y"),
        ({"_fit_X": lambda e: e._fit_X[:-10]}, "_fit_X"),
        ({"_fit_X": lambda e: e._fit_X[:, :2]}, "_fit_X"),
        ({"n_samples_fit_": 10**9}, "n_samples_fit_"),
        ({"weights": "exec"}, "weights"),
        ({"effective_metric_": "chebyshev"}, "effective_metric_"),
        ({"_y": lambda e: np.where(e._y > 0.5, np.nan, e._y)}, "_y must be finite"),
        ({"_fit_X": lambda e: np.where(e._fit_X > 0.5, np.inf, e._fit_X)}, "_fit_X must be"),
    ],
)
def test_crafted_neighbour_models_are_refused_naming_the_field(iiwa7, tmp_path, attrs, field):
    folder = _crafted(
        iiwa7,
        tmp_path / "knn",
        _knn(),
        _set(**attrs),
        name="knn",
        normalize_inputs=False,
        normalize_outputs=False,
    )
    with pytest.raises(ValueError, match=field):
        load_predictor(folder)


def test_more_neighbours_than_fitted_rows_are_refused(iiwa7, tmp_path):
    folder = _crafted(iiwa7, tmp_path / "knn", _knn(), _set(n_neighbors=251), name="knn")
    with pytest.raises(ValueError, match=r"n_neighbors.*\[1, 250\]"):
        load_predictor(folder)


@pytest.mark.parametrize(
    ("attrs", "field"),
    [
        ({"coef_": lambda e: e.coef_[:5]}, "coef_"),
        ({"coef_": lambda e: np.zeros((7, 5))}, "coef_"),
        ({"coef_": lambda e: e.coef_.astype(object)}, "coef_"),
        ({"intercept_": lambda e: e.intercept_[:3]}, "intercept_"),
        ({"n_features_in_": 9}, "n_features_in_"),
        ({"coef_": lambda e: np.full_like(e.coef_, np.nan)}, r"coef_ must be finite"),
        ({"intercept_": lambda e: e.intercept_ + np.inf}, r"intercept_ must be finite"),
        ({"coef_": lambda e: e.coef_.astype(np.complex128)}, "coef_ must be a float array"),
    ],
)
def test_crafted_linear_models_are_refused_naming_the_field(iiwa7, tmp_path, attrs, field):
    from sklearn.linear_model import LinearRegression

    folder = _crafted(iiwa7, tmp_path / "lin", LinearRegression(), _set(**attrs), name="linear")
    with pytest.raises(ValueError, match=field):
        load_predictor(folder)


@pytest.mark.parametrize(
    ("step", "attrs", "field"),
    [
        (0, {"_max_degree": 400}, "PolynomialFeatures"),
        (0, {"n_output_features_": 10**7}, "PolynomialFeatures"),
        (0, {"degree": 400, "_max_degree": 400}, "degree"),
        (1, {"coef_": lambda e: e.coef_[:, :4]}, "coef_"),
    ],
)
def test_crafted_polynomial_models_are_refused_naming_the_field(
    iiwa7, tmp_path, step, attrs, field
):
    from ikml.models.sklearn import PolynomialPredictor

    def edit(pipeline):
        _set(**attrs)(pipeline.steps[step][1])

    folder = _crafted(iiwa7, tmp_path / "poly", None, edit, PolynomialPredictor, degree=3)
    with pytest.raises(ValueError, match=field):
        load_predictor(folder)


def test_a_polynomial_degree_other_than_the_pipelines_is_refused(iiwa7, tmp_path):
    from ikml.models.sklearn import PolynomialPredictor

    folder = _crafted(iiwa7, tmp_path / "poly", None, lambda _: None, PolynomialPredictor, degree=3)
    meta = _read(folder)
    meta["init"]["degree"] = 4
    _rehash(folder, meta)
    with pytest.raises(ValueError, match=r"degree.*init\.degree"):
        load_predictor(folder)


def test_every_allowlisted_estimator_has_a_check_of_its_fitted_state():
    from ikml.models import sklearn
    from ikml.models.skops_audit import FITTED_CHECKS, SKOPS_ALLOWLIST

    assert set(FITTED_CHECKS) == set(SKOPS_ALLOWLIST)
    # the audit moved out of the predictors' module; its public names are still read there
    assert sklearn.SKOPS_ALLOWLIST is SKOPS_ALLOWLIST and sklearn.audit_skops is not None


def test_a_normaliser_of_the_wrong_length_is_refused(iiwa7, tmp_path):
    folder = tmp_path / "linear"
    _linear(iiwa7, folder)
    meta = _read(folder)
    meta["normalization"]["output"] = {"mean": [0.0] * 5, "std": [1.0] * 5}
    meta["dof"] = 5  # consistent with itself, not with the fitted arrays nor the robot
    _rehash(folder, meta)
    with pytest.raises(ValueError, match="coef_"):
        load_predictor(folder)
    meta["normalization"]["output"] = {"mean": [0.0] * 7, "std": [1.0] * 7}
    _rehash(folder, meta)
    with pytest.raises(ValueError, match="dof"):
        load_predictor(folder, robot=iiwa7)


def test_resuming_from_a_pickle_payload_is_one_line_and_runs_nothing(tmp_path):
    """``ckpt_path=last`` pointing at a pickle that would run code: refused before anything
    runs, one line on stderr, exit status 2, and the payload never executes."""
    import pickle

    marker = tmp_path / "PWNED"
    lightning_dir = tmp_path / "checkpoints" / "iiwa7" / "ffnn" / "lightning"
    lightning_dir.mkdir(parents=True)

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    (lightning_dir / "last.ckpt").write_bytes(pickle.dumps({"state_dict": Payload()}))
    env = {**os.environ, "IKML_ROOT": str(tmp_path), "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.run(
        [sys.executable, "-m", "ikml.train", "model=ffnn", "data=tiny", "ckpt_path=last"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr[-3000:]
    assert lines[0].startswith("ikml.train: ckpt_path") and "last.ckpt" in lines[0]
    assert not marker.exists()
    assert not (tmp_path / "datasets").exists() and not (tmp_path / "outputs").exists()


def test_a_payload_planted_after_the_check_is_still_one_valueerror(tmp_path, monkeypatch):
    """The race: the file is replaced between validate and the fit. Lightning's weights-only
    load refuses it, and train() turns that into a ValueError naming ckpt_path."""
    import pickle

    from hydra import compose, initialize_config_dir

    import ikml.train as train_mod
    from ikml.registry import conf_dir

    marker = tmp_path / "PWNED"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(
            "train",
            overrides=[
                "model=ffnn",
                "model.hidden=[8,8]",
                "data=tiny",
                "logger=none",
                "ckpt_path=last",
                f"paths.root_dir={tmp_path}",
                f"paths.output_dir={tmp_path}/out",
                "trainer.enable_progress_bar=false",
                "trainer.enable_model_summary=false",
            ],
        )
    last = Path(cfg.callbacks.model_checkpoint.dirpath) / "last.ckpt"
    last.parent.mkdir(parents=True)
    last.write_bytes(pickle.dumps({"state_dict": Payload()}))
    monkeypatch.setattr(train_mod, "_check_resume_files", lambda cfg: None)
    with pytest.raises(ValueError, match="ckpt_path=last: not a plain-tensor checkpoint"):
        train_mod.train(cfg)
    assert not marker.exists()


def test_a_pickle_payload_given_by_path_is_refused_too(tmp_path):
    import pickle

    bad = tmp_path / "resume.ckpt"
    bad.write_bytes(pickle.dumps({"x": (os.system, ("true",))}))
    from omegaconf import OmegaConf

    from ikml.train import validate

    cfg = OmegaConf.create(
        {
            "label": "ffnn",
            "robot": {"name": "iiwa7"},
            "data": dict(TINY),
            "n_fitness_targets": 10,
            "fitness_seed": 0,
            "seed": 0,
            "ckpt_path": str(bad),
        }
    )
    with pytest.raises(ValueError, match=r"ckpt_path.*resume\.ckpt"):
        validate(cfg)
    cfg.ckpt_path = str(tmp_path / "missing.ckpt")
    with pytest.raises(ValueError, match=r"ckpt_path.*missing\.ckpt"):
        validate(cfg)


def test_activation_is_a_closed_set_never_an_import(iiwa7, tmp_path):
    with pytest.raises(ValueError, match="activation must be one of"):
        FFNNPredictor(name="x", hidden=[8], activation="os.system")
    predictor = FFNNPredictor(name="ffnn", hidden=[8, 8])
    predictor.module = predictor.build(_data(iiwa7), iiwa7)
    folder = tmp_path / "ffnn"
    save_checkpoint(predictor, folder, _meta(iiwa7, predictor, "ffnn"))
    assert load_predictor(folder).predict(torch.zeros(1, 3, dtype=torch.float64)).shape == (1, 7)
    meta = _read(folder)
    meta["init"]["activation"] = "subprocess.Popen"
    _rehash(folder, meta)
    with pytest.raises(ValueError, match="activation must be one of"):
        load_predictor(folder)


@pytest.mark.parametrize(
    ("hidden", "why"), [([15000, 15000], "hidden width"), ([8000, 8000, 8000], "parameters")]
)
def test_huge_layout_is_refused_before_allocation(iiwa7, tmp_path, hidden, why):
    import resource

    predictor = FFNNPredictor(name="ffnn", hidden=[8, 8])
    predictor.module = predictor.build(_data(iiwa7), iiwa7)
    folder = tmp_path / "ffnn"
    save_checkpoint(predictor, folder, _meta(iiwa7, predictor, "ffnn"))
    meta = _read(folder)
    ckpt = torch.load(folder / meta["file"], weights_only=True)
    ckpt["hyper_parameters"]["hidden"] = hidden  # 2e8 weights or more, ~900 MB
    torch.save(ckpt, folder / meta["file"])
    meta["init"]["hidden"] = hidden
    _rehash(folder, meta)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ValueError, match=why):
        load_predictor(folder)
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) / 1024
    assert grown_mb < 200


def _net_checkpoint(robot, folder: Path, **init) -> dict:
    """A small untrained net saved as a checkpoint; returns its meta."""
    predictor = FFNNPredictor(name="ffnn", hidden=[8, 8], **init)
    predictor.module = predictor.build(_data(robot), robot)
    return save_checkpoint(predictor, folder, _meta(robot, predictor, "ffnn"))


def _set_at(key: str, index: tuple, value) -> callable:
    def edit(state: dict) -> None:
        state[key][index] = value

    return edit


def _retype(key: str, dtype: torch.dtype) -> callable:
    def edit(state: dict) -> None:
        state[key] = state[key].to(dtype)

    return edit


FINITE, SCALE = "must be finite", "must be positive and finite"
MULTI_HEAD = {"loss": "refined", "hypotheses": 3}


@pytest.mark.parametrize(
    ("init", "key", "edit", "fragment"),
    [
        ({}, "net.layers.0.weight", _set_at("net.layers.0.weight", (3, 1), float("nan")), FINITE),
        ({}, "net.layers.2.bias", _set_at("net.layers.2.bias", (0,), float("inf")), FINITE),
        ({}, "in_std", _set_at("in_std", (1,), 0.0), SCALE),
        ({}, "in_std", _set_at("in_std", (0,), float("nan")), SCALE),
        ({}, "out_std", _set_at("out_std", (6,), -0.5), SCALE),
        ({}, "out_mean", _set_at("out_mean", (2,), float("-inf")), FINITE),
        ({}, "limits", _set_at("limits", (0, 1), float("nan")), FINITE),
        # finite in float64, inf in the float32 the net computes in
        ({}, "out_mean", lambda st: st.update({"out_mean": st["out_mean"].double() * 1e300}),
         FINITE),
        ({}, "net.layers.0.weight", _retype("net.layers.0.weight", torch.complex64),
         "is torch.complex64"),
        ({}, "in_std", _retype("in_std", torch.complex128), "is torch.complex128"),
        ({}, "net.layers.4.bias", _retype("net.layers.4.bias", torch.int64), "is torch.int64"),
        # a multi-head net: its last layer holds every head's outputs
        (MULTI_HEAD, "net.layers.4.weight", _set_at("net.layers.4.weight", (20, 0), float("nan")),
         FINITE),
    ],
)  # fmt: skip
def test_net_checkpoints_with_bad_tensor_values_are_refused_naming_the_field(
    iiwa7, tmp_path, init, key, edit, fragment
):
    """Shapes alone let these through: NaN weights or a zero scale made every one-shot
    prediction NaN; a complex tensor was cast to real with a warning."""
    folder = tmp_path / "ffnn"
    meta = _net_checkpoint(iiwa7, folder, **init)
    file = folder / meta["file"]
    ckpt = torch.load(file, weights_only=True)
    edit(ckpt["state_dict"])
    torch.save(ckpt, file)
    _rehash(folder, meta)
    with pytest.raises(ValueError, match=f"checkpoint tensor {re.escape(key)} ") as info:
        load_predictor(folder)
    assert fragment in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("in_std", 0.0, r"checkpoint in_std must be a positive number, got 0\.0"),
        ("out_std", float("nan"), "checkpoint out_std must be a positive number"),
        ("out_mean", complex(1.0, 2.0), "checkpoint out_mean must be a finite number"),
    ],
)
def test_net_checkpoint_normaliser_records_must_be_finite_positive_scales(
    iiwa7, tmp_path, key, value, message
):
    folder = tmp_path / "ffnn"
    meta = _net_checkpoint(iiwa7, folder)
    file = folder / meta["file"]
    ckpt = torch.load(file, weights_only=True)
    ckpt["hyper_parameters"][key][0] = value
    torch.save(ckpt, file)
    _rehash(folder, meta)
    with pytest.raises(ValueError, match=message):
        load_predictor(folder)


@pytest.mark.parametrize(
    ("tensor", "message"),
    [
        (torch.tensor([1.0, float("nan")]), r"state_dict tensor net\.w \(torch\.float32\)"),
        (torch.tensor([1.0, 2.0], dtype=torch.complex64), r"net\.w \(torch\.complex64\)"),
    ],
)
def test_resuming_from_non_finite_or_complex_weights_is_refused(tmp_path, tensor, message):
    from ikml.models.base import check_resume_checkpoint

    path = tmp_path / "last.ckpt"
    torch.save({"state_dict": {"net.w": tensor, "step": torch.tensor(3)}}, path)
    with pytest.raises(ValueError, match=message):
        check_resume_checkpoint(path)
    torch.save({"state_dict": {"net.w": torch.ones(2), "step": torch.tensor(3)}}, path)
    check_resume_checkpoint(path)  # finite weights and an integer counter: fine


@pytest.mark.parametrize(
    "name",
    ["../../elsewhere/model.skops", "/etc/passwd", "meta.json", "model.0123456789ab.skops/../../x"],
)
def test_meta_file_paths_are_confined_to_the_folder(iiwa7, tmp_path, name):
    folder = tmp_path / "ckpt" / "linear"
    _linear(iiwa7, folder)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "model.skops").write_bytes((folder / _read(folder)["file"]).read_bytes())
    meta = _read(folder)
    meta["file"] = name
    meta["content_sha256"] = content_sha256(meta)
    write_json_atomic(folder / "meta.json", meta)
    with pytest.raises(ValueError, match="model file"):
        load_predictor(folder)


def test_a_link_out_of_the_folder_is_refused(iiwa7, tmp_path):
    folder = tmp_path / "linear"
    _linear(iiwa7, folder)
    meta = _read(folder)
    real = folder / meta["file"]
    moved = tmp_path / "outside.skops"
    real.rename(moved)
    real.symlink_to(moved)
    with pytest.raises(ValueError, match="outside"):
        load_predictor(folder)


# ---------------------------------------------------------------------------- corruption
def test_edited_normaliser_is_detected(iiwa7, tmp_path):
    folder = tmp_path / "linear"
    _linear(iiwa7, folder)
    meta = _read(folder)
    meta["normalization"]["input"]["std"] = [10 * v for v in meta["normalization"]["input"]["std"]]
    write_json_atomic(folder / "meta.json", meta)
    with pytest.raises(ValueError, match="content_sha256"):
        load_predictor(folder)


def test_another_models_file_is_detected(iiwa7, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _linear(iiwa7, a, seed=0)
    _linear(iiwa7, b, seed=1)
    (a / _read(a)["file"]).write_bytes((b / _read(b)["file"]).read_bytes())
    with pytest.raises(ValueError, match="sha256"):
        load_predictor(a)


def test_old_format_checkpoints_name_the_retraining(iiwa7, tmp_path):
    folder = tmp_path / "tree"
    _linear(iiwa7, folder)
    meta = _read(folder)
    meta["format_version"] = 1
    write_json_atomic(folder / "meta.json", meta)
    with pytest.raises(ValueError, match=r"format_version 1.*python -m ikml.train model=tree"):
        load_predictor(folder)


def test_permuted_dataset_rows_are_detected(iiwa7, tmp_path):
    ds = ensure_dataset(iiwa7, TINY, tmp_path)
    q_path = ds.path / "q.npy"
    q = np.load(q_path)
    np.save(q_path, q[np.random.default_rng(0).permutation(q.shape[0])])
    with pytest.raises(ValueError, match=r"q\.npy.*sha256.*force=true"):
        load_dataset(iiwa7, TINY, tmp_path)
    with pytest.raises(ValueError, match="corrupt"):
        ensure_dataset(iiwa7, TINY, tmp_path)  # never silently trained on
    again = ensure_dataset(iiwa7, TINY, tmp_path, force=True)
    torch.testing.assert_close(again.q_train, ds.q_train, rtol=0, atol=0)


def test_truncated_dataset_file_names_the_fix(iiwa7, tmp_path):
    ds = ensure_dataset(iiwa7, TINY, tmp_path)
    blob = (ds.path / "pos.npy").read_bytes()
    (ds.path / "pos.npy").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(ValueError, match=r"pos\.npy.*force=true"):
        load_dataset(iiwa7, TINY, tmp_path)


# ---------------------------------------------------------------------------- interrupted retrain
def test_a_retrain_that_dies_before_its_commit_keeps_the_old_checkpoint(
    iiwa7, tmp_path, monkeypatch
):
    import ikml.models.base as base

    folder = tmp_path / "linear"
    old = _linear(iiwa7, folder, seed=0)
    x = torch.rand(20, 3, dtype=torch.float64)

    def die(*_args, **_kwargs):
        raise KeyboardInterrupt  # the process dies between writing the model and the meta

    monkeypatch.setattr(base, "write_json_atomic", die)
    with pytest.raises(KeyboardInterrupt):
        _linear(iiwa7, folder, seed=1)
    monkeypatch.undo()
    assert torch.equal(load_predictor(folder).predict(x), old.predict(x))
    # the next save commits and prunes the orphan of the interrupted one
    new = _linear(iiwa7, folder, seed=2)
    assert torch.equal(load_predictor(folder).predict(x), new.predict(x))
    files = sorted(p.name for p in folder.glob("model.*"))
    assert len(files) == 2  # the committed file and the one the previous meta named


@pytest.mark.slow
def test_kill_9_during_a_retrain_leaves_the_previous_checkpoint_loadable(tmp_path):
    """Retrain the tree with `python -m ikml.train` and SIGKILL it at the moment it starts
    writing into the checkpoint folder, several times; every time the old model still loads."""
    env = {**os.environ, "IKML_ROOT": str(tmp_path)}
    args = [
        sys.executable,
        "-m",
        "ikml.train",
        "model=tree",
        "data=tiny",
        "logger=none",
        "callbacks=none",
        "n_fitness_targets=200",
    ]
    subprocess.run(args, cwd=tmp_path, env=env, check=True, capture_output=True, timeout=300)
    folder = tmp_path / "checkpoints" / "iiwa7" / "tree"
    x = torch.rand(50, 3, dtype=torch.float64)
    before = load_predictor(folder).predict(x)
    killed = 0
    for attempt in range(3):
        names = {p.name for p in folder.iterdir()}
        meta_mtime = (folder / "meta.json").stat().st_mtime_ns
        proc = subprocess.Popen(
            [*args, f"seed={attempt + 1}"],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            now = {p.name for p in folder.iterdir()} if folder.is_dir() else set()
            meta = folder / "meta.json"
            changed = not meta.exists() or meta.stat().st_mtime_ns != meta_mtime
            if now - names or changed:
                proc.send_signal(signal.SIGKILL)
                killed += 1
                break
            time.sleep(0.001)
        proc.wait(timeout=60)
        assert torch.equal(load_predictor(folder).predict(x), before) or proc.returncode == 0
        if proc.returncode == 0:  # it finished first: its new model is the reference now
            before = load_predictor(folder).predict(x)
    assert killed >= 1
    # the next complete run removes the killed runs' temporary files
    subprocess.run(args, cwd=tmp_path, env=env, check=True, capture_output=True, timeout=300)
    assert not [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]

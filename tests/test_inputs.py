"""Bad input from a careless or hostile caller: names, targets, seeds, generators, options.

Every case gets a ValueError (or TypeError for a wrong type) naming the bad value before any
work is done, and nothing outside the project's folders is touched.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

import ikml
from ikml.inputs import POSE_TOL
from ikml.problem import IKProblem
from ikml.registry import check_name, conf_dir, options, valid_name
from ikml.robot import load_robot
from ikml.solvers import LevenbergMarquardt, Pipeline, PredictorSolver
from ikml.train import train

SOLVERS = options("solver")
HYBRIDS = options("hybrid")
LEARNED = {"dtnr": "tree", "knnnr": "knn", "lrnr": "linear"}


@pytest.fixture
def problem(iiwa7):
    q = iiwa7.sample_q(6, torch.Generator().manual_seed(3))
    return IKProblem(iiwa7, iiwa7.fk(q)), q


def _marker_yaml(folder: Path, marker: Path) -> Path:
    """A config whose instantiation writes ``marker`` (what a planted YAML would do)."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "evil.yaml"
    path.write_text(f"_target_: builtins.open\n_args_: [{str(marker)!r}, w]\n")
    return path


# ---------------------------------------------------------------------------- names
@pytest.mark.parametrize("name", ["lm", "dtnr4", "iiwa7_std", "poly_d8", "dtnr-single", "_x"])
def test_plain_identifiers_are_names(name):
    assert valid_name(name) and check_name(name, "method") == name


@pytest.mark.parametrize(
    "name",
    ["", ".", "..", "../x", "a/b", "a\\b", ".hidden", "-x", "x" * 101, "a b", "a\nb", None, 3],
)
def test_anything_else_is_not_a_name(name):
    assert not valid_name(name)
    with pytest.raises(ValueError, match="label name must be a plain identifier"):
        check_name(name, "label")


def test_method_names_cannot_reach_outside_conf(iiwa7, tmp_path):
    marker = tmp_path / "MARKER"
    evil = _marker_yaml(tmp_path / "elsewhere", marker)
    method = os.path.relpath(evil.with_suffix(""), conf_dir() / "solver")
    assert (conf_dir() / "solver" / f"{method}.yaml").is_file()  # the traversal is real
    target = iiwa7.fk(iiwa7.sample_q(2))
    with pytest.raises(ValueError, match="method name"):
        ikml.solve(target, method=method)
    with pytest.raises(ValueError, match="method name"):
        ikml.get_solver(method)
    assert not marker.exists()


def test_robot_names_cannot_reach_outside_conf(iiwa7, tmp_path):
    marker = tmp_path / "MARKER"
    evil = _marker_yaml(tmp_path / "elsewhere", marker)
    robot = os.path.relpath(evil.with_suffix(""), conf_dir() / "robot")
    target = iiwa7.fk(iiwa7.sample_q(2))
    for call in (
        lambda: ikml.solve(target, robot=robot),
        lambda: load_robot(robot),
        lambda: ikml.get_solver("lm", robot=robot),
    ):
        with pytest.raises(ValueError, match="robot name"):
            call()
    assert not marker.exists()


def test_train_label_cannot_write_outside_checkpoints(tmp_path):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(
            "train",
            overrides=[
                "model=linear",
                "data=tiny",
                f"paths.root_dir={tmp_path / 'tiny_checkpoints'}",
                "logger=none",
                "callbacks=none",
                f"paths.output_dir={tmp_path}/out",
                "label=../../../escaped",
            ],
        )
    with pytest.raises(ValueError, match="label name"):
        train(cfg)
    assert not any(tmp_path.rglob("meta.json")) and not (tmp_path / "escaped").exists()


# ---------------------------------------------------------------------------- targets
def test_scaled_rotation_is_not_a_pose(iiwa7):
    pose = iiwa7.fk_pose(iiwa7.sample_q(200, torch.Generator().manual_seed(0)))
    pose[:, :3, :3] *= 3.0  # accepted before, and reported solved with rot_err_deg 0
    with pytest.raises(ValueError, match=r"targets\[0\] is not a rigid pose.*orthonormal"):
        IKProblem(iiwa7, pose)
    with pytest.raises(ValueError, match="not a rigid pose"):
        ikml.solve(pose, method="lm")


@pytest.mark.parametrize("kind", ["random", "bottom_row", "reflection", "slightly_off"])
def test_non_rigid_poses_name_the_row(iiwa7, kind):
    pose = iiwa7.fk_pose(iiwa7.sample_q(8, torch.Generator().manual_seed(1)))
    if kind == "random":
        pose[5] = torch.rand(4, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    elif kind == "bottom_row":
        pose[5, 3] = torch.tensor([0.0, 0.3, 0.0, 2.0])
    elif kind == "reflection":
        pose[5, :3, 2] *= -1  # orthonormal, det -1
    else:
        pose[5, 0, 0] += 10 * POSE_TOL
    with pytest.raises(ValueError, match=r"targets\[5\] is not a rigid pose"):
        IKProblem(iiwa7, pose)


def test_rigid_poses_in_float32_are_accepted(iiwa7):
    q = iiwa7.sample_q(500, torch.Generator().manual_seed(2))
    IKProblem(iiwa7, iiwa7.fk_pose(q.float()))
    res = ikml.solve(iiwa7.fk_pose(q[:4]), method="lm")
    assert res.success_rate == 1.0


@pytest.mark.parametrize(
    "bad",
    [
        np.array([[0.3 + 1j, 0.1, 0.5]]),
        torch.tensor([[0.3 + 1j, 0.1, 0.5]]),
        np.array([[True, False, True]]),
        torch.tensor([[True, False, True]]),
        np.array([["0.3", "0.1", "0.5"]]),
    ],
)
def test_non_real_targets_are_refused(bad):
    with pytest.raises(ValueError, match="real numbers"):
        ikml.solve(bad, method="lm")


@pytest.mark.parametrize("value", [1e154, -1e300, 2e6])
def test_absurdly_far_targets_are_refused(iiwa7, value):
    targets = torch.tensor([[0.3, 0.1, 0.5], [value, 0.0, 0.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"beyond 1e\+06 m in rows \[1\]"):
        IKProblem(iiwa7, targets)


def test_far_but_finite_targets_fail_with_a_finite_error(iiwa7):
    res = ikml.solve(torch.tensor([[1e5, 0.0, 0.0]], dtype=torch.float64), method="lm")
    assert not bool(res.success.any()) and bool(torch.isfinite(res.err_mm).all())


# ---------------------------------------------------------------------------- seeds, generators
@pytest.fixture(scope="module")
def every_solver(tiny_checkpoints) -> dict:
    """Every solver and hybrid config, built once (their checkpoints under ``tiny_checkpoints``)."""
    os.environ["IKML_ROOT"] = str(tiny_checkpoints)
    try:
        return {name: ikml.get_solver(name) for name in SOLVERS + HYBRIDS}
    finally:
        del os.environ["IKML_ROOT"]


def _refusals(solvers: dict, call, error: type[Exception], match: str) -> list:
    """Every solver and hybrid that does NOT refuse ``call(solver)`` with ``error(match)``."""
    wrong = []
    for name, solver in solvers.items():
        try:
            call(solver)
        except error as exc:
            if match not in str(exc):
                wrong.append((name, repr(exc)))
        except Exception as exc:
            wrong.append((name, repr(exc)))
        else:
            wrong.append((name, "accepted"))
    return wrong


def test_a_non_generator_is_refused_by_every_solver(problem, every_solver):
    prob, _ = problem
    for bad in (42, np.random.default_rng(0)):
        call = lambda solver: solver.solve(prob, generator=bad)  # noqa: B023, E731
        assert _refusals(every_solver, call, TypeError, "must be a torch.Generator") == []


@pytest.mark.parametrize("kind", ["nan", "outside", "shape", "batch"])
def test_bad_seeds_are_refused_by_every_solver(problem, every_solver, iiwa7, kind):
    prob, q = problem
    seeds = q.clone()
    if kind == "nan":
        seeds[2, 3] = float("nan")
        match = "non-finite"
    elif kind == "outside":
        seeds[1, 0] = float(iiwa7.limits[0, 1]) + 0.5
        match = "outside the joint limits"
    elif kind == "shape":
        seeds = seeds[:, :5]
        match = "seeds must be"
    else:
        seeds = seeds[:4]
        match = "seeds must be"
    gen = torch.Generator().manual_seed(0)
    call = lambda solver: solver.solve(prob, seeds, generator=gen)  # noqa: E731
    assert _refusals(every_solver, call, ValueError, match) == []


@pytest.mark.parametrize("method", ["tree", "knn", "linear", *LEARNED])
def test_a_seed_that_already_solves_is_returned_with_zero_iterations(
    problem, tiny_checkpoints, monkeypatch, method
):
    monkeypatch.setenv("IKML_ROOT", str(tiny_checkpoints))
    prob, q = problem
    res = ikml.get_solver(method).solve(prob, q, generator=torch.Generator().manual_seed(0))
    assert res.success_rate == 1.0
    assert int(res.iterations.abs().sum()) == 0
    assert torch.equal(res.q, q)


def test_lm_returns_solving_seeds_with_zero_iterations_too(problem):
    prob, q = problem
    res = LevenbergMarquardt().solve(prob, q)
    assert int(res.iterations.sum()) == 0 and torch.equal(res.q, q)


@pytest.mark.parametrize("hybrid", sorted(LEARNED))
def test_a_hybrid_refines_the_given_seeds(problem, tiny_checkpoints, monkeypatch, iiwa7, hybrid):
    """Seeds a few mm off one solution branch: the hybrid lands on that branch, not on
    wherever the (tiny, poor) predictor points."""
    monkeypatch.setenv("IKML_ROOT", str(tiny_checkpoints))
    prob, q = problem
    seeds = iiwa7.clamp(q + 0.01)
    solver = ikml.get_solver(hybrid, **{"stages.1.retries": []})
    assert isinstance(solver, Pipeline) and isinstance(solver.stages[0], PredictorSolver)
    res = solver.solve(prob, seeds, generator=torch.Generator().manual_seed(0))
    assert res.success_rate == 1.0
    assert float((res.q - q).abs().max()) < 0.05
    assert int(res.iterations.max()) <= 5


# ---------------------------------------------------------------------------- constructor options
@pytest.mark.parametrize(
    ("method", "option", "value"),
    [
        ("nr", "eps", float("nan")),
        ("nr", "eps", -1.0),
        ("nr", "max_step_rad", 0.0),
        ("nr", "max_step_rad", -0.1),
        ("nr", "refine_joints", [0.5]),
        ("nr", "max_iters", 2.5),
        ("lm", "k", float("nan")),
        ("lm", "rot_weight", float("inf")),
        ("pso", "w", float("nan")),
        ("pso", "c1", -1.0),
        ("nm", "max_iters", 0),
        ("nm", "xatol", float("nan")),
        ("cobyla", "rhobeg", 0.0),
        ("ga", "bits", 0.5),
        ("ga", "mutation_rate", float("nan")),
        ("de", "mutation", float("nan")),
        ("sa", "n", float("nan")),
        ("ccd", "n_starts", 0),
        ("tree", "jitter_rad", float("nan")),
        ("tree", "n_samples", 0),
    ],
)
def test_nonsense_options_are_value_errors_naming_the_option(method, option, value):
    with pytest.raises(ValueError, match=rf"method '{method}': {option} must be"):
        ikml.get_solver(method, **{option: value})


def test_hydra_instantiation_errors_never_reach_the_caller():
    from hydra.errors import InstantiationException

    try:
        ikml.get_solver("pso", pop_size=0)
    except ValueError as exc:
        assert not isinstance(exc, InstantiationException)
        assert "pop_size must be an integer >= 1, got 0" in str(exc)

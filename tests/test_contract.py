"""The `Solver` contract, held for every method in `ikml.available_methods()` by the same checks:

- shapes: q (B, n), err_mm (B,), success (B,), iterations (B,), history (T, B) when asked for;
- device and dtype: results on the targets' device, q in float64, errors in the targets' dtype;
- limits: every returned q is inside the joint limits;
- honesty: err_mm and success are those of the returned q (recomputed by `IKProblem.errors`);
- determinism: the same seed gives the same result;
- no mutation: the targets and seeds passed in are unchanged;
- other target kinds: pose (B, 4, 4) and axis (B, 6) targets are solved, or refused by a
  ValueError that names the kind before any work is done.

Methods built on a pose predictor (``knn_pose``, ``ffnn_pose`` and their hybrids) take pose targets
where the others take positions, and refuse position targets by name.

Budgets are cut to a few iterations through each method's own options (the checks are about the
contract, not about how well a method solves), and the learned predictors and hybrids load tiny
checkpoints trained on data=tiny (`tiny_checkpoints` in conftest).
"""

from __future__ import annotations

import pytest
import torch

import ikml
from ikml.models.base import input_kind
from ikml.problem import IKProblem
from ikml.registry import conf_dir, method_group
from ikml.solvers import Pipeline

METHODS = ikml.available_methods()
# option -> tiny value, applied to every method (and every stage of a hybrid) that has it;
# 9 iterations is the least COBYLA accepts for 7 joints (n + 2 evaluations)
TINY_BUDGET = {"max_iters": 9, "retries": [], "pop_size": 4, "chain_length": 2}
B = 5


def _overrides(method: str) -> dict:
    """The `TINY_BUDGET` options this method's config has (a hybrid: its stages'), as
    `ikml.get_solver` overrides."""
    from hydra import compose, initialize_config_dir

    group = method_group(method)
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        node = compose("solve", overrides=[f"+{group}={method}"])[group]
    parts = {f"stages.{k}.": v for k, v in node.stages.items()} if "stages" in node else {"": node}
    return {p + k: v for p, part in parts.items() for k, v in TINY_BUDGET.items() if k in part}


@pytest.fixture(scope="module")
def solvers(tiny_checkpoints) -> dict:
    """Every method, built once with its tiny budget (checkpoints from ``tiny_checkpoints``)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("IKML_ROOT", str(tiny_checkpoints))
    try:
        return {m: ikml.get_solver(m, **_overrides(m)) for m in METHODS}
    finally:
        mp.undo()


def _problem(robot, kind: str, dtype=torch.float64, device="cpu") -> tuple[IKProblem, torch.Tensor]:
    q = robot.sample_q(B, torch.Generator().manual_seed(11)).to(device)
    pose = robot.fk_pose(q)
    if kind == "position":
        targets = pose[:, :3, 3]
    elif kind == "pose":
        targets = pose
    else:  # position + tool z axis direction
        targets = torch.cat([pose[:, :3, 3], pose[:, :3, 2]], dim=1)
    return IKProblem(robot, targets.to(dtype), history=True), q


def _native_kind(solver) -> str:
    """The target kind a method is held to first: a pose predictor's (or its hybrid's) poses,
    else positions."""
    first = solver.stages[0] if isinstance(solver, Pipeline) else solver
    predictor = getattr(first, "predictor", None)
    return "pose" if predictor is not None and input_kind(predictor) == "pose" else "position"


def _seeds(robot, device="cpu") -> torch.Tensor:
    return robot.sample_q(B * 2, torch.Generator().manual_seed(5)).reshape(B, 2, -1).to(device)


def test_every_method_is_covered():
    assert len(METHODS) >= 30 and {"nr", "lm", "dtnr", "tree", "pso", "nm"} <= set(METHODS)


@pytest.mark.parametrize("method", METHODS)
def test_result_shapes_dtypes_limits_and_honest_errors(method, solvers, iiwa7, device):
    kind = _native_kind(solvers[method])
    problem, _ = _problem(iiwa7, kind, device=device)
    res = solvers[method].solve(problem, generator=torch.Generator(device).manual_seed(0))
    n = iiwa7.dof
    assert res.q.shape == (B, n) and res.q.dtype == torch.float64
    assert res.err_mm.shape == (B,) and res.err_mm.dtype == problem.targets.dtype
    assert res.success.shape == (B,) and res.success.dtype == torch.bool
    assert res.iterations.shape == (B,) and not res.iterations.is_floating_point()
    assert (res.rot_err_deg is None) == (kind == "position")
    for t in (res.q, res.err_mm, res.success, res.iterations):
        assert t.device == problem.targets.device
    if res.history_mm is not None:
        assert res.history_mm.ndim == 2 and res.history_mm.shape[1] == B
    assert bool(iiwa7.within_limits(res.q).all())
    assert res.time_s >= 0.0 and all(v >= 0.0 for v in res.stage_times_s.values())
    err_m, rot_rad = problem.errors(res.q)
    torch.testing.assert_close(res.err_mm.double(), err_m * 1000.0, rtol=1e-9, atol=1e-9)
    assert torch.equal(res.success, problem.converged(err_m, rot_rad))


def test_pose_predictor_methods_refuse_position_targets_by_name(solvers, iiwa7):
    pose_methods = [m for m in METHODS if _native_kind(solvers[m]) == "pose"]
    assert {"knn_pose", "ffnn_pose", "knn_pose_lm", "ffnn_pose_lm"} <= set(pose_methods)
    problem, _ = _problem(iiwa7, "position")
    for method in pose_methods:
        with pytest.raises(ValueError, match=r"pose targets \(B, 4, 4\) only, got position"):
            solvers[method].solve(problem, generator=torch.Generator().manual_seed(0))


def test_float32_targets_give_float32_errors(solvers, iiwa7):
    problem, _ = _problem(iiwa7, "position", dtype=torch.float32)
    for method in ("lm", "pso", "tree", "dtnr"):
        res = solvers[method].solve(problem, generator=torch.Generator().manual_seed(0))
        assert res.err_mm.dtype == torch.float32 and res.q.dtype == torch.float64, method


@pytest.mark.parametrize("method", METHODS)
def test_seeded_runs_repeat_and_inputs_stay_untouched(method, solvers, iiwa7):
    problem, _ = _problem(iiwa7, _native_kind(solvers[method]))
    targets_before = problem.targets.clone()
    for seeds in (None, _seeds(iiwa7)):
        seeds_before = None if seeds is None else seeds.clone()
        runs = [
            solvers[method].solve(problem, seeds, generator=torch.Generator().manual_seed(3))
            for _ in range(2)
        ]
        assert torch.equal(runs[0].q, runs[1].q)
        assert torch.equal(runs[0].err_mm, runs[1].err_mm)
        assert torch.equal(runs[0].iterations, runs[1].iterations)
        assert torch.equal(problem.targets, targets_before)
        if seeds is not None:
            assert torch.equal(seeds, seeds_before)
        assert bool(iiwa7.within_limits(runs[0].q).all())


@pytest.mark.parametrize("kind", ["pose", "axis"])
@pytest.mark.parametrize("method", METHODS)
def test_other_target_kinds_are_solved_or_refused_by_name(method, kind, solvers, iiwa7):
    problem, _ = _problem(iiwa7, kind)
    try:
        res = solvers[method].solve(problem, generator=torch.Generator().manual_seed(0))
    except ValueError as exc:
        assert f"{kind} targets" in str(exc), str(exc)
        return
    assert res.q.shape == (B, iiwa7.dof) and bool(iiwa7.within_limits(res.q).all())
    assert res.rot_err_deg is not None and res.rot_err_deg.shape == (B,)
    err_m, rot_rad = problem.errors(res.q)
    torch.testing.assert_close(res.err_mm.double(), err_m * 1000.0, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(
        res.rot_err_deg.double(), torch.rad2deg(rot_rad), rtol=1e-7, atol=1e-7
    )
    assert torch.equal(res.success, problem.converged(err_m, rot_rad))

"""Every hybrid: a learned predictor trained on data=tiny, refined by the Newton engine."""

from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_dir

import ikml
from ikml.models.base import input_kind
from ikml.problem import IKProblem
from ikml.registry import conf_dir, options
from ikml.solvers import Pipeline

HYBRIDS = options("hybrid")


@pytest.fixture
def targets(iiwa7):
    q = iiwa7.sample_q(48, torch.Generator().manual_seed(77))
    return iiwa7.fk(q)


@pytest.mark.parametrize("name", HYBRIDS)
def test_hybrid_solves_reachable_targets(name, tiny_checkpoints, targets, iiwa7, monkeypatch):
    monkeypatch.setenv("IKML_ROOT", str(tiny_checkpoints))
    solver = ikml.get_solver(name)
    assert isinstance(solver, Pipeline) and solver.name == name
    if input_kind(solver.stages[0].predictor) == "pose":  # a full-pose hybrid: pose targets
        targets = iiwa7.fk_pose(iiwa7.sample_q(48, torch.Generator().manual_seed(77)))
    problem = IKProblem(iiwa7, targets)
    res = solver.solve(problem, generator=torch.Generator().manual_seed(0))
    if solver.stages[1].refine_joints is not None:
        # the other joints stay where the (tiny, poor) tree put them: only the error can be asked
        seed = solver.stages[0].solve(problem)
        assert float(res.err_mm.median()) < 0.5 * float(seed.err_mm.median())
    else:  # restarts back up a learned seed that does not converge
        assert res.success_rate >= 0.95, (name, res.success_rate)
    assert bool(iiwa7.within_limits(res.q).all())
    keys = [f"0:{solver.stages[0].name}", f"1:{solver.stages[1].name}"]
    # stage by stage, or (a compiled net and the refiner it seeds) one call of both
    assert list(res.stage_times_s) in (keys, ["+".join(keys)])


def test_dtnr_paper_moves_only_joints_1_to_3(tiny_checkpoints, targets, iiwa7, monkeypatch):
    monkeypatch.setenv("IKML_ROOT", str(tiny_checkpoints))
    solver = ikml.get_solver("dtnr_paper")
    problem = IKProblem(iiwa7, targets)
    tree_q = solver.stages[0].solve(problem).q
    res = solver.solve(problem, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(res.q[:, 3:], tree_q[:, 3:], rtol=0, atol=0)
    assert bool((res.q[:, :3] != tree_q[:, :3]).any())


def test_single_shot_override_reproduces_the_papers_behaviour(
    tiny_checkpoints, targets, iiwa7, monkeypatch
):
    monkeypatch.setenv("IKML_ROOT", str(tiny_checkpoints))
    problem = IKProblem(iiwa7, targets)
    gen = torch.Generator().manual_seed(0)
    single = ikml.get_solver("dtnr", **{"stages.1.retries": []}).solve(problem, generator=gen)
    full = ikml.get_solver("dtnr").solve(problem, generator=torch.Generator().manual_seed(0))
    assert single.success_rate <= full.success_rate
    # without restarts a target gets at most one round of Newton iterations
    assert int(single.iterations.max()) <= 30


def test_missing_checkpoint_names_the_train_command(tmp_path, targets, iiwa7, monkeypatch):
    monkeypatch.setenv("IKML_ROOT", str(tmp_path))
    with pytest.raises(ValueError, match=r"python -m ikml.train model=tree"):
        ikml.solve(targets, method="dtnr")


def test_multirun_over_every_hybrid_composes():
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        for name in HYBRIDS:
            cfg = compose("eval", overrides=[f"hybrid={name}", "hybrid.stages.1.max_iters=50"])
            assert cfg.hybrid.stages["1"].max_iters == 50

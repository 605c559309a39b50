"""The evaluation stage and the Table 5 metrics."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import open_dict

from ikml.eval import evaluate
from ikml.registry import conf_dir
from ikml.tables.table5 import convergence_curve, pad_histories, table5_row


def test_table5_row_matches_hand_computed_values():
    err = torch.tensor([0.5, 0.002, 30.0, 0.1])
    success = torch.tensor([True, True, False, True])
    iters = torch.tensor([3, 5, 40, 4])
    times = torch.tensor([0.01, 0.02, 0.5, 0.03], dtype=torch.float64)
    limit_ok = torch.tensor([True, True, True, False])
    row = table5_row(err, success, iters, times, limit_ok)
    assert row["iterations"] == pytest.approx(13.0)
    assert row["best_fitness_mm"] == pytest.approx(0.002)
    assert row["worst_fitness_mm"] == pytest.approx(30.0)
    assert row["best_time_s"] == pytest.approx(0.01)
    assert row["worst_time_s"] == pytest.approx(0.5)
    assert row["avg_fitness_mm"] == pytest.approx((0.5 + 0.002 + 0.1) / 3)
    assert row["weighted_fitness_mm"] == pytest.approx((0.5 * 0.002 * 0.1) ** (1 / 3), rel=1e-6)
    mean = (0.5 + 0.002 + 30.0 + 0.1) / 4
    sd = math.sqrt(sum((e - mean) ** 2 for e in [0.5, 0.002, 30.0, 0.1]) / 4)
    assert row["sd_mm"] == pytest.approx(sd, rel=1e-6)
    assert row["avg_time_s"] == pytest.approx(0.14)
    assert row["success_rate"] == pytest.approx(0.75)
    assert row["solves_per_s"] == pytest.approx(4 / 0.56)
    assert row["limit_violations"] == 1
    assert (
        row["success_rate_reachable"] == 0.75 and row["avg_time_reachable_s"] == row["avg_time_s"]
    )
    part = table5_row(err, success, iters, times, limit_ok, torch.tensor([1, 1, 0, 1]).bool())
    assert part["success_rate_reachable"] == 1.0
    assert part["avg_time_reachable_s"] == pytest.approx(0.02)
    # batch mode: one total time shared by all targets
    batch = table5_row(err, success, iters, torch.tensor([0.2], dtype=torch.float64), limit_ok)
    assert batch["avg_time_s"] == pytest.approx(0.05)
    assert batch["solves_per_s"] == pytest.approx(20.0)


def test_convergence_curve_over_successes_and_padding():
    hist = pad_histories(
        [
            torch.tensor([8.0, 2.0, 0.5], dtype=torch.float64),
            torch.tensor([4.0, 0.1], dtype=torch.float64),
        ]
    )
    assert hist.tolist() == [[8.0, 4.0], [2.0, 0.1], [0.5, 0.1]]
    curve = convergence_curve(hist, torch.tensor([True, False]))
    assert curve["mean_mm"] == [8.0, 2.0, 0.5]
    both = convergence_curve(hist)
    assert both["mean_mm"][0] == pytest.approx(6.0) and both["sd_mm"][0] == pytest.approx(2.0)


def _cfg(tmp_path, *overrides):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose("eval", overrides=list(overrides), return_hydra_config=False)
    with open_dict(cfg):
        cfg.paths.root_dir = str(tmp_path)
        cfg.paths.output_dir = str(tmp_path / "run")
    return cfg


@pytest.mark.parametrize("batch", [False, True])
def test_eval_stage_writes_table5_metrics_and_curves(tmp_path, batch):
    cfg = _cfg(
        tmp_path,
        "solver=lm",
        "eval.n_targets=12",
        f"eval.batch={str(batch).lower()}",
        "eval.sampler._target_=ikml.targets.ReachableSampler",
    )
    metrics = evaluate(cfg)
    assert metrics["eval/success_rate"] >= 0.9
    assert metrics["eval/limit_violations"] == 0
    assert metrics["eval/n_unreachable"] == 0
    run = tmp_path / "run"
    saved = json.loads((run / "metrics.json").read_text())
    assert saved["row"]["mode"] == ("batch" if batch else "per_target")
    assert len(saved["err_mm"]) == 12
    curve = json.loads((run / "convergence.json").read_text())
    assert curve["mean_mm"][-1] <= curve["mean_mm"][0]
    assert any((run / "tensorboard").iterdir())
    with (tmp_path / "outputs" / "table5.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["method"], r["mode"]) for r in rows] == [("lm", saved["row"]["mode"])]
    assert float(rows[0]["success_rate_reachable"]) == metrics["eval/success_rate_reachable"]
    # a second run of the same method and mode replaces its row
    evaluate(cfg)
    with (tmp_path / "outputs" / "table5.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 1


def test_eval_counts_unreachable_sphere_targets(tmp_path):
    cfg = _cfg(tmp_path, "solver=lm", "eval.n_targets=30", "eval.batch=true")
    metrics = evaluate(cfg)
    # sphere targets outside the reachable set fail for every method alike
    assert metrics["eval/success_rate"] <= 1 - metrics["eval/n_unreachable"] / 30 + 1e-9
    assert metrics["eval/success_rate_reachable"] >= metrics["eval/success_rate"]


def test_eval_needs_exactly_one_method(tmp_path):
    with pytest.raises(ValueError, match="pick exactly one method"):
        evaluate(_cfg(tmp_path))
    with pytest.raises(ValueError, match="pick exactly one method"):
        evaluate(_cfg(tmp_path, "solver=lm", "hybrid=dtnr"))


def test_every_hybrid_config_composes():
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        for path in sorted((conf_dir() / "hybrid").glob("*.yaml")):
            cfg = compose("eval", overrides=[f"hybrid={path.stem}", "hybrid.stages.1.max_iters=7"])
            stages = cfg.hybrid.stages
            assert list(stages) == ["0", "1"], path.stem
            assert stages["1"].max_iters == 7
            assert stages["0"]._target_ == "ikml.solvers.predictor.PredictorSolver"

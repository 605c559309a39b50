"""benchmarks/bench_latency.py's helpers on synthetic numbers: the tail statistics, the ratios
to lm, the target checks and the FK judge (no timing)."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import ikml

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(BENCH))  # the script imports its sibling `_common`
    spec = importlib.util.spec_from_file_location("bench_latency", BENCH / "bench_latency.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses resolve their annotations through it
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)
        sys.path.remove(str(BENCH))


def test_latency_stats_keeps_the_tail_apart_from_the_median(bench):
    times_us = np.full(1000, 10.0)
    times_us[-1] = 10_000.0  # one slow call in a thousand
    s = bench.latency_stats(times_us)
    assert s["p50_us"] == 10.0 and s["p99_us"] == 10.0
    assert 10.0 < s["p99_9_us"] < 10_000.0
    assert s["max_us"] == 10_000.0
    assert s["mean_us"] == pytest.approx(np.mean(times_us))
    assert all(math.isnan(v) for v in bench.latency_stats(np.zeros(0)).values())


def _row(robot, solver, mode, p50, p99, load="quiet"):
    return {"robot": robot, "solver": solver, "mode": mode, "load": load,
            "p50_us": p50, "p99_us": p99}  # fmt: skip


def test_ratios_are_to_lm_of_the_same_robot_mode_and_load(bench):
    rows = [
        _row("panda", "lm", "blocks", 40.0, 200.0),
        _row("panda", "ffnn_pose_lm", "blocks", 10.0, 50.0),
        _row("panda", bench.FK_TOLD, "blocks", 5.0, 20.0),
        _row("panda", bench.FK_SAMPLE, "blocks", 20.0, 40.0),
        _row("panda", "lm", "turns", 80.0, 100.0),
        _row("panda", "ffnn_pose_lm", "turns", 10.0, 50.0),
        _row("ur5", "dtnr", "blocks", 30.0, 60.0),  # no lm in its group
    ]
    bench.add_ratios(rows)
    assert rows[1]["x_lm_p50"] == pytest.approx(0.25) and rows[1]["x_lm_p99"] == 0.25
    assert rows[1]["x_fk_told"] == 2.0 and rows[0]["x_fk_sample"] == 2.0
    assert rows[5]["x_lm_p50"] == 0.125 and "x_fk_told" not in rows[5]
    assert math.isnan(rows[6]["x_lm_p50"])


def test_targets_apply_to_their_robot_and_fail_on_missing_values(bench):
    assert {t.stat for t in bench.targets_of("iiwa7", "dtnr")} == {"x_lm_p50"}
    assert not bench.targets_of("iiwa7", "ffnn_pose_lm")
    rows = [{**_row("panda", "ffnn_pose_lm", "turns", 7.0, 31.0), "success": 1.0,
             "x_lm_p50": math.nan}]  # fmt: skip
    verdicts = {c["target"]: c["met"] for c in bench.check_targets(rows)}
    assert verdicts["p50 <=8µs"] and not verdicts["p99 <=30µs"]
    assert verdicts["ok >=100%"] and not verdicts["p50 <=0.6x lm"]
    assert not bench.check_targets([{**rows[0], "load": "hog"}])


def test_judge_refutes_no_answer_and_joints_outside_the_limits(bench):
    robot = ikml.load_robot("iiwa7")
    q = robot.sample_q(3, torch.Generator().manual_seed(0)).numpy()
    q[1] = np.nan
    q[2, 0] = robot.limits[0, 1].item() + 0.1
    targets = robot.fk(torch.from_numpy(np.nan_to_num(q))).numpy()
    ok = bench.judge(robot, q, targets, 1.0, 0.01)
    assert ok.tolist() == [True, False, False]
    far = targets + np.array([0.0, 0.0, 2e-3])  # 2 mm away: fails at 1 mm, passes at 5 mm
    assert not bench.judge(robot, q[:1], far[:1], 1.0, 0.01)[0]
    assert bench.judge(robot, q[:1], far[:1], 5.0, 0.05)[0]

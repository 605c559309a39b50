"""The evaluation stage and the Table 5 metrics."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys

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


def test_eval_rows_carry_latency_percentiles_and_the_predictors_training_time(
    tmp_path, tiny_checkpoints
):
    common = ("eval.n_targets=12", "eval.sampler._target_=ikml.targets.ReachableSampler")
    cfg = _cfg(tmp_path, "hybrid=dtnr", *common)
    with open_dict(cfg):
        cfg.paths.ckpt_dir = str(tiny_checkpoints / "checkpoints")
    hybrid = evaluate(cfg)
    plain = evaluate(_cfg(tmp_path, "solver=lm", *common))
    meta = json.loads((tiny_checkpoints / "checkpoints" / "iiwa7" / "tree" / "meta.json")
                      .read_text())  # fmt: skip
    assert hybrid["eval/train_time_s"] == pytest.approx(meta["metrics"]["train_time_s"])
    assert math.isnan(plain["eval/train_time_s"])  # no learned stage
    for m in (hybrid, plain):
        times = [m[f"eval/{k}"] for k in ("best_time_s", "time_s_p50", "time_s_p99",
                                          "worst_time_s")]  # fmt: skip
        assert times == sorted(times) and times[0] > 0
    with (tmp_path / "outputs" / "table5.csv").open() as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert float(rows["dtnr"]["train_time_s"]) > 0 and rows["dtnr"]["time_s_p99"]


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


# --------------------------------------------------------------------------- objectives, paths
def test_objective_and_path_columns_match_hand_computed_values():
    from ikml.tables.table5 import objective_columns, path_columns

    ok = torch.tensor([True, False, True, True])
    cols = objective_columns(
        ok,
        torch.tensor([0.1, 9.0, 0.3, 0.2]),
        dist_rad=torch.tensor([1.0, 0.0, 3.0, 2.0]),
        solutions_found=torch.tensor([2, 0, 4, 3]),
    )
    # medians over the successful targets only; the count over all
    assert cols["manipulability_p50"] == pytest.approx(0.2)
    assert cols["dist_q_current_rad_p50"] == pytest.approx(2.0)
    assert cols["solutions_found"] == pytest.approx(9 / 4)
    assert "dist_q_current_rad_p50" not in objective_columns(ok, torch.ones(4))

    success = torch.tensor([[True, True, True], [True, True, True], [True, False, True]])
    flips = torch.tensor([[False, False], [True, False], [False, False]])
    step = torch.tensor([[0.1, 0.2], [0.5, 0.1], [0.1, 0.1]], dtype=torch.float64)
    cols = path_columns(success, flips, step, max_step_rad=0.3)
    assert cols["success_rate"] == pytest.approx(1 / 3)  # path 1 flipped, path 2 failed a point
    assert cols["waypoint_success_rate"] == pytest.approx(8 / 9)
    assert (cols["flips"], cols["silent_flips"], cols["n_paths"]) == (1, 0, 3)
    assert cols["step_rad_max"] == pytest.approx(0.5)
    # a step over the bound that the solve did not flag is counted, and fails its path
    unflagged = path_columns(success, torch.zeros(3, 2, dtype=torch.bool), step, 0.3)
    assert unflagged["silent_flips"] == 1 and unflagged["success_rate"] == pytest.approx(1 / 3)


def test_sample_joint_paths_are_smooth_inside_the_limits(iiwa7):
    from ikml.eval import sample_joint_paths

    gen = torch.Generator().manual_seed(3)
    q = sample_joint_paths(iiwa7, 5, 50, gen, span_rad=1.0, wiggle_rad=0.05)
    assert q.shape == (5, 50, 7) and q.dtype == torch.float64
    assert bool(iiwa7.within_limits(q.reshape(-1, 7)).all())
    step = (q[:, 1:] - q[:, :-1]).abs().max()
    assert float(step) <= (1.5 * 1.0 + 2 * math.pi * 2 * 0.05) / 49 + 1e-12
    again = sample_joint_paths(iiwa7, 5, 50, torch.Generator().manual_seed(3))
    assert torch.equal(q, again)
    with pytest.raises(ValueError, match="n_waypoints"):
        sample_joint_paths(iiwa7, 5, 1)
    with pytest.raises(ValueError, match="span_rad"):
        sample_joint_paths(iiwa7, 5, 10, span_rad=-1.0)


def _saved(tmp_path):
    return json.loads((tmp_path / "run" / "metrics.json").read_text())


def test_eval_closest_lands_nearer_q_current_than_speed(tmp_path):
    common = ("solver=lm", "eval.n_targets=12", "eval.batch=true", "eval.targets=pose")
    closest = evaluate(_cfg(tmp_path, *common, "eval.objective=closest"))
    saved = _saved(tmp_path)
    q_now = torch.tensor(saved["q_current"], dtype=torch.float64)
    dist = torch.linalg.norm(torch.tensor(saved["q"], dtype=torch.float64) - q_now, dim=1)
    assert closest["eval/success_rate"] >= 0.9
    assert saved["row"]["method"] == "lm:closest" and saved["row"]["objective"] == "closest"
    ok = torch.tensor(saved["success"])
    assert closest["eval/dist_q_current_rad_p50"] == pytest.approx(float(dist[ok].quantile(0.5)))
    evaluate(_cfg(tmp_path, *common))  # speed: the same targets, no q_current
    speed = _saved(tmp_path)
    assert speed["q_current"] is None and speed["row"]["objective"] == "speed"
    speed_dist = torch.linalg.norm(torch.tensor(speed["q"], dtype=torch.float64) - q_now, dim=1)
    assert float(dist.median()) < float(speed_dist.median())
    with (tmp_path / "outputs" / "table5.csv").open() as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"lm", "lm:closest"}  # one row each, side by side
    assert rows["lm"]["dist_q_current_rad_p50"] == ""


def test_eval_manipulability_and_n_solutions_columns(tmp_path):
    common = ("solver=lm", "eval.n_targets=12", "eval.batch=true", "eval.targets=pose")
    speed = evaluate(_cfg(tmp_path, *common))
    manip = evaluate(_cfg(tmp_path, *common, "eval.objective=manipulability"))
    assert manip["eval/success_rate"] >= 0.9
    assert manip["eval/manipulability_p50"] > speed["eval/manipulability_p50"]
    many = evaluate(_cfg(tmp_path, *common, "eval.n_solutions=4"))
    saved = _saved(tmp_path)
    assert saved["row"]["method"] == "lm:speed:k4"
    assert 1 < many["eval/solutions_found"] <= 4
    assert many["eval/solutions_found"] == pytest.approx(sum(saved["solutions_found"]) / 12)


@pytest.mark.parametrize("batch", [True, False])
def test_eval_path_protocol(tmp_path, batch):
    metrics = evaluate(
        _cfg(
            tmp_path,
            "solver=lm",
            "eval.targets=path",
            "eval.n_targets=4",
            "eval.path.n_waypoints=15",
            f"eval.batch={str(batch).lower()}",
        )
    )
    saved = _saved(tmp_path)
    row = saved["row"]
    assert (row["targets"], row["n_paths"], row["n_targets"]) == ("path", 4, 60)
    assert metrics["eval/silent_flips"] == 0
    # the row's path success is what the saved waypoints say
    ok = torch.tensor(saved["success"])
    flips = torch.tensor(saved["flips"])
    step = torch.tensor(saved["step_rad"], dtype=torch.float64)
    solved = ok.all(1) & ~flips.any(1) & (step <= 0.3).all(1)
    assert metrics["eval/success_rate"] == pytest.approx(float(solved.double().mean()))
    assert metrics["eval/success_rate"] >= 0.75
    q = torch.tensor(saved["q"], dtype=torch.float64)
    assert torch.allclose((q[:, 1:] - q[:, :-1]).abs().amax(2), step)


def test_eval_path_protocol_flags_steps_over_the_bound(tmp_path):
    # 8 waypoints over a span of 1 rad: steps far above a 0.01 rad bound, none of them silent
    metrics = evaluate(
        _cfg(
            tmp_path,
            "solver=lm",
            "eval.targets=path",
            "eval.n_targets=3",
            "eval.path.n_waypoints=8",
            "eval.path.max_step_rad=0.01",
            "eval.batch=true",
        )
    )
    assert metrics["eval/flips"] > 0 and metrics["eval/silent_flips"] == 0
    assert metrics["eval/success_rate"] == 0.0


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("eval.objective=fastest", "eval.objective must be one of"),
        ("eval.n_solutions=0", "eval.n_solutions"),
        ("eval.noise_rad=-0.1", "eval.noise_rad"),
        ("eval.joint_weights=[1,-1,1,1,1,1,1]", "eval.joint_weights must be >= 0"),
        ("eval.q_ref=abc", "eval.q_ref must be null or a list"),
        ("eval.targets=paths", "eval.targets must be one of"),
    ],
)
def test_eval_refuses_bad_objective_options(tmp_path, override, match):
    from ikml.eval import validate

    with pytest.raises(ValueError, match=match):
        validate(_cfg(tmp_path, "solver=lm", override))


def test_eval_path_protocol_refuses_options_it_does_not_use(tmp_path):
    from ikml.eval import validate

    with pytest.raises(ValueError, match=r"eval\.targets=path ranks each waypoint"):
        validate(_cfg(tmp_path, "solver=lm", "eval.targets=path", "eval.objective=closest"))
    with pytest.raises(ValueError, match=r"eval\.path\.max_step_rad"):
        validate(_cfg(tmp_path, "solver=lm", "eval.targets=path", "eval.path.max_step_rad=0"))
    with pytest.raises(ValueError, match=r"eval\.joint_weights must have 7 values"):
        evaluate(_cfg(tmp_path, "solver=lm", "eval.objective=closest", "eval.n_targets=2",
                      "eval.joint_weights=[1,1]"))  # fmt: skip


def test_eval_posture_pulls_toward_q_ref(tmp_path):
    q_ref = [0.3, -0.4, 0.2, -1.0, 0.1, 0.6, 0.0]
    common = ("solver=lm", "eval.n_targets=12", "eval.batch=true", "eval.targets=pose")
    evaluate(_cfg(tmp_path, *common, "eval.objective=posture", f"eval.q_ref={q_ref}"))
    posture = _saved(tmp_path)
    evaluate(_cfg(tmp_path, *common))
    speed = _saved(tmp_path)
    ref = torch.tensor(q_ref, dtype=torch.float64)

    def dist(saved):
        return float(torch.linalg.norm(torch.tensor(saved["q"]) - ref, dim=1).median())

    assert posture["row"]["method"] == "lm:posture" and dist(posture) < dist(speed)
    with pytest.raises(ValueError, match=r"eval\.q_ref must have 7 values"):
        evaluate(_cfg(tmp_path, *common, "eval.objective=posture", "eval.q_ref=[0.1]"))


@pytest.mark.parametrize("method", ["solver=lm", "hybrid=dtnr"])
def test_path_protocol_solves_with_the_solver_eval_built(tmp_path, monkeypatch, request, method):
    import ikml.trajectory
    from ikml.solvers import Solver

    seen = []
    real = ikml.trajectory.solve_path

    def spy(targets, q0, method, **kwargs):
        seen.append((method, kwargs))
        return real(targets, q0, method, **kwargs)

    monkeypatch.setattr(ikml.trajectory, "solve_path", spy)
    if method == "solver=lm":
        options = ["solver.max_iters=30", "solver.retries=[]"]
    else:  # the checkpoints under another root than the run's: only the built solver knows it
        ckpts = request.getfixturevalue("tiny_checkpoints") / "checkpoints"
        options = [f"paths.ckpt_dir={ckpts}"]
    metrics = evaluate(_cfg(tmp_path, method, *options, "eval.targets=path", "eval.n_targets=2",
                            "eval.path.n_waypoints=4", "eval.batch=true"))  # fmt: skip
    assert seen and metrics["eval/n_paths"] == 2
    # one built solver for every call (warm-up included), no method rebuilt by name
    solvers = {id(m) for m, _ in seen}
    assert len(solvers) == 1 and all(isinstance(m, Solver) for m, _ in seen)
    assert not {k for _, kw in seen for k in kw} - {"robot", "max_step_rad", "tol_mm",
                                                     "rot_tol_deg", "seed"}  # fmt: skip
    solver = seen[0][0]
    if method == "solver=lm":  # the command line's options reach it
        assert (solver.name, solver.max_iters, list(solver.retries)) == ("lm", 30, [])
    else:  # it solved: it found its predictor under paths.ckpt_dir, not the default root
        assert solver.name == "dtnr" and _saved(tmp_path)["row"]["method"] == "dtnr"


def test_eval_with_a_world_judges_collisions_and_keeps_its_own_row(tmp_path):
    common = ("solver=lm", "robot=iiwa7_std", "eval.n_targets=20", "eval.batch=true",
              "eval.targets=pose")  # fmt: skip
    plain = evaluate(_cfg(tmp_path, *common))
    aware = evaluate(_cfg(tmp_path, *common, "world=table_shelf", "eval.self_collision=true"))
    saved = _saved(tmp_path)
    assert saved["row"]["world"] == "table_shelf"
    # random reachable poses often have only colliding solutions: success counts free ones
    assert aware["eval/success_rate"] <= plain["eval/success_rate"]
    assert aware["eval/collision_free"] >= aware["eval/success_rate"]
    assert aware["eval/success_rate_reachable"] >= 0.9  # of the targets a free solution exists
    with (tmp_path / "outputs" / "table5.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert sorted(r["world"] for r in rows) == ["-", "table_shelf"]
    with pytest.raises(Exception, match="kitchen"):
        evaluate(_cfg(tmp_path, *common, "eval.world=kitchen"))


# --------------------------------------------------------------------------- labels in table5.csv
def test_four_concurrent_labelled_evals_keep_four_rows(tmp_path):
    """Four ``python -m ikml.eval`` processes of one method under four labels, started together
    into one table5.csv: a row each, ``method`` the label and ``method_name`` the method."""
    env = {**os.environ, "IKML_ROOT": str(tmp_path)}
    args = ["solver=lm", "eval.n_targets=2", "eval.batch=true", "eval.warmup=0",
            "eval.reference_check=false"]  # fmt: skip
    labels = [f"lm-run{k}" for k in range(4)]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "ikml.eval", *args, f"eval.label={label}"],
            cwd=tmp_path,
            env=env,
            **pipes,
        )
        for label in labels
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [err[-2000:] for _, err in outs]
    with (tmp_path / "outputs" / "table5.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert sorted((r["method"], r["method_name"]) for r in rows) == [(lb, "lm") for lb in labels]
    # each process logged to its own eval.log, as the single-module stage did
    logs = sorted(p.name for p in (tmp_path / "outputs" / "eval" / "runs").glob("*/*.log"))
    assert logs == ["eval.log"] * 4


def test_a_labelled_row_sits_beside_the_unlabelled_one_and_old_rows_stay(tmp_path):
    table = tmp_path / "outputs" / "table5.csv"
    table.parent.mkdir(parents=True)
    # a table written before method_name existed: its row is kept, its method_name empty
    table.write_text("method,mode,robot,targets,success_rate\nnr,batch,iiwa7,position,0.5\n")
    common = ("solver=lm", "eval.n_targets=2", "eval.batch=true", "eval.reference_check=false")
    evaluate(_cfg(tmp_path, *common))
    assert _saved(tmp_path)["row"]["method_name"] == "lm"
    evaluate(_cfg(tmp_path, *common, "eval.label=lm-single"))
    assert _saved(tmp_path)["row"]["method"] == "lm-single"
    evaluate(_cfg(tmp_path, *common, "eval.label=lm-single"))  # the same label: replaced
    with table.open(newline="") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert sorted(rows) == ["lm", "lm-single", "nr"]
    assert [rows[m]["method_name"] for m in ("lm", "lm-single", "nr")] == ["lm", "lm", ""]
    assert rows["nr"]["success_rate"] == "0.5"

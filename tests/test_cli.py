"""The stage CLIs on bad command lines: one clear line on stderr, a non-zero exit, no traceback,
and no run folder left behind.

The command-line checks run in process through `ikml.cli.run` (what every ``__main__`` calls);
a few real ``python -m ikml.<stage>`` processes, started together, cover the wiring and the
errors raised inside a run, after Hydra made its folder."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ikml import cli

# id -> (stage, overrides, a fragment the one line must hold)
PREFLIGHT = {
    "unknown_hybrid": (
        "eval",
        ["hybrid=doesnotexist"],
        "ikml.eval: unknown hybrid option 'doesnotexist'; valid options: dtlm, dtnr",
    ),
    "unknown_model": ("train", ["model=nope"], "unknown model option 'nope'; valid options: ffnn"),
    "sweep_of_unknown": ("eval", ["-m", "hybrid=dtnr,nope"], "unknown hybrid option 'nope'"),
    "traversal_label": ("train", ["data=tiny", "label=../../../x"], "label name must be a plain"),
    "traversal_option": ("eval", ["solver=../../../tmp/x"], "unknown solver option"),
    "traversal_robot": ("eval", ["solver=lm", "robot.name=../x"], "robot name must be a plain"),
    "bad_int": (
        "eval",
        ["solver=lm", "eval.n_targets=abc"],
        "eval.n_targets must be an integer >= 1, got 'abc'",
    ),
    "bad_float": ("eval", ["solver=lm", "eval.tol_mm=-1"], "eval.tol_mm must be a positive"),
    "no_method": ("eval", [], "pick exactly one method"),
    "two_methods": ("eval", ["solver=lm", "hybrid=dtnr"], "pick exactly one method"),
    "unknown_key": ("eval", ["solver=lm", "nosuchkey=3"], "Could not override 'nosuchkey'"),
    "bad_syntax": ("eval", ["solver=lm", "eval.n_targets=[1,"], "ikml.eval: "),
    "bad_data": (
        "generate",
        ["data=tiny", "data.grid_per_joint=1"],
        "data.grid_per_joint must be an integer >= 2",
    ),
    "bad_figures": ("generate", ["n_figure_points=0"], "n_figure_points must be an integer >= 1"),
    "empty_report": (
        "report",
        ["paths.log_dir=${paths.root_dir}/nonexistent/x"],
        "nonexistent/x' does not exist",
    ),
    "nothing_to_report": ("report", [], "has no table4.csv, table5.csv or stage runs"),
}
if not torch.cuda.is_available():
    PREFLIGHT["no_cuda"] = (
        "eval",
        ["solver=lm", "eval.device=cuda"],
        "eval.device=cuda but torch sees no CUDA device",
    )


@pytest.mark.parametrize("case", sorted(PREFLIGHT))
def test_a_bad_command_line_is_one_line_before_anything_runs(case, tmp_path, monkeypatch, capsys):
    stage, args, fragment = PREFLIGHT[case]
    root = tmp_path / "root"
    root.mkdir()
    if case == "nothing_to_report":
        (root / "outputs").mkdir()
    monkeypatch.chdir(root)
    monkeypatch.setenv("IKML_ROOT", str(root))
    module = importlib.import_module(f"ikml.{stage}")

    def main():
        pytest.fail("the stage ran on a bad command line")

    with pytest.raises(SystemExit) as exit_info:
        cli.run(main, stage, stage, module.validate, argv=args)
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"ikml.{stage}: ") and fragment in lines[0]
    assert "Traceback" not in captured.out + captured.err
    left = sorted(str(p.relative_to(root)) for p in root.rglob("*"))
    assert left == (["outputs"] if case == "nothing_to_report" else [])


# id -> (command line after `python -m ikml.`, a fragment the one line must hold)
PROCESSES = {
    "empty_report": (["report", "paths.log_dir=${paths.root_dir}/nonexistent/x"], "does not exist"),
    # these fail inside the run, after Hydra made its folder: the folder must go again
    "missing_checkpoint": (
        ["eval", "solver=tree", "eval.n_targets=2", "eval.reference_check=false"],
        "python -m ikml.train model=tree",
    ),
    "bad_constructor": (
        ["train", "model=poly", "model.degree=0", "data=tiny"],
        "ikml.train: model: degree must be an integer in [1, 20], got 0",
    ),
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    """Every process case in its own empty root, all started together."""
    started = {}
    for case, (args, _) in PROCESSES.items():
        root = tmp_path_factory.mktemp(case)
        env = {**os.environ, "IKML_ROOT": str(root)}
        env.pop("HYDRA_FULL_ERROR", None)
        proc = subprocess.Popen(
            [sys.executable, "-m", f"ikml.{args[0]}", *args[1:]],
            cwd=root,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        started[case] = (proc, root)
    done = {}
    for case, (proc, root) in started.items():
        out, err = proc.communicate(timeout=300)
        done[case] = (subprocess.CompletedProcess(proc.args, proc.returncode, out, err), root)
    return done


@pytest.mark.parametrize("case", sorted(PROCESSES))
def test_a_stage_process_fails_in_one_line_and_leaves_nothing(runs, case):
    proc, root = runs[case]
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0, proc.stdout[-500:]
    assert len(lines) == 1, proc.stderr[-3000:]
    assert lines[0].startswith(f"ikml.{PROCESSES[case][0][0]}: ")
    assert PROCESSES[case][1] in lines[0]
    assert "Traceback" not in proc.stdout + proc.stderr
    assert sorted(p.name for p in root.iterdir()) == [], list(root.rglob("*"))[:10]

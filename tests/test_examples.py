"""Every script in examples/ runs, on small arguments, as a user runs it: a separate process,
exit status 0, and the line that says what it shows, with its numbers checked."""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import needs_robots

import ikml

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"



def run_example(name: str, *args: str, tmp_path: Path) -> str:
    """Run examples/<name> in a fresh process with the ikml this test imported; its stdout."""
    env = dict(os.environ)
    src = str(Path(ikml.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["IKML_EXAMPLES_NO_SERVE"] = "1"
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        capture_output=True,
        text=True,
        cwd=tmp_path,  # whatever a script writes lands in the test's folder
        env=env,
        timeout=600,  # a hang guard, not a timing
    )
    assert proc.returncode == 0, f"{name} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    return proc.stdout


def number(pattern: str, text: str) -> float:
    match = re.search(pattern, text)
    assert match, f"no line matching {pattern!r} in:\n{text}"
    return float(match.group(1))


def test_every_example_has_a_test():
    tested = set(re.findall(r'run_example\(\s*"(\w+\.py)"', Path(__file__).read_text()))
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested


def test_basic_ik(tmp_path):
    out = run_example("basic_ik.py", "--n", "50", tmp_path=tmp_path)
    assert number(r"positions: success ([\d.]+)", out) >= 0.95
    assert number(r"poses: success ([\d.]+)", out) >= 0.9
    assert "single target: success True" in out


@pytest.mark.parametrize("model", ["knn", "tree"])
def test_learned_seeds(tmp_path, model):
    out = run_example(
        "learned_seeds.py", "--rows", "2000", "--n", "100", "--model", model, tmp_path=tmp_path
    )
    assert number(rf"{model} \+ nr\s+success ([\d.]+)", out) >= 0.95
    assert number(rf"{model} alone\s+success [\d.]+\s+median error\s+([\d.e+-]+) mm", out) > 1
    if model == "knn":  # the nearest row is a seed worth having: fewer Newton iterations
        hybrid = number(r"knn \+ nr.*mean iterations\s+([\d.]+)", out)
        assert hybrid < number(r"nr from random starts.*mean iterations\s+([\d.]+)", out)


def test_batch_solve_and_the_batch_stage(tmp_path):
    out = run_example("batch_solve.py", "--n", "2000", "--stage", tmp_path=tmp_path)
    assert number(r"ikml.solve: 2000 targets, success ([\d.]+)", out) >= 0.99
    assert "ikml.batch: q.npy (2000, 7)" in out


@pytest.mark.skipif(importlib.util.find_spec("viser") is None, reason="needs '.[view]'")
def test_viewer_builds_and_solves_without_serving(tmp_path):
    out = run_example("viewer.py", "--no-serve", tmp_path=tmp_path)
    assert re.search(r"viewer at http://127\.0\.0\.1:\d+/: target reached True", out), out
    assert "path: 60/60 waypoints solved, 0 flips, replayed 60 waypoints" in out


@needs_robots
def test_closest(tmp_path):
    out = run_example("closest.py", "--n", "40", tmp_path=tmp_path)
    dist = r"\s+success [\d.]+, median distance to q_current ([\d.]+)"
    random, warm = number("random" + dist, out), number("warm" + dist, out)
    closest = number(r"closest\s+success ([\d.]+)", out)
    near = number("closest" + dist, out)
    # the warm start lands near q_current, closest at least as near; random seeds anywhere
    assert closest >= 0.95 and near <= warm < random
    assert "ikml.IK closest: success True" in out


@needs_robots
def test_path(tmp_path):
    out = run_example("path.py", "--waypoints", "40", "--paths", "8", tmp_path=tmp_path)
    assert "circle: 40/40 waypoints solved, 0 flips" in out
    assert number(r"largest step ([\d.]+) rad", out) <= 0.3
    assert number(r"8 random paths: (\d+) solved completely", out) >= 7


@needs_robots
def test_all_solutions(tmp_path):
    out = run_example("all_solutions.py", "--n", "20", tmp_path=tmp_path)
    assert number(r"solutions per target: mean ([\d.]+) of 8", out) > 1
    assert number(r"worst error over all found: ([\d.e+-]+) mm", out) < 1.0


def test_collision(tmp_path):
    out = run_example("collision.py", "--n", "60", tmp_path=tmp_path)
    assert number(r"aware lm: success ([\d.]+)", out) >= 0.9
    assert number(r"aware lm: success [\d.]+, colliding ([\d.]+) of its successes", out) == 0
    assert number(r"plain lm: success ([\d.]+)", out) >= 0.9
    assert "ikml.IK aware: success True, collision_free True" in out

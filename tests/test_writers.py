"""Concurrent and interrupted writers: locked table upserts, per-process run folders, and the
leftovers of killed runs removed (or put back) by the next run."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import ikml.files as ikml_files
from ikml import cli
from ikml.data import load_dataset, prepare_dataset
from ikml.files import is_stale, upsert_csv, writer_tag
from ikml.models.base import load_predictor, save_checkpoint
from ikml.models.sklearn import SklearnPredictor

TINY = {"name": "tiny", "grid_per_joint": 3, "noise_rad": 0.1, "test_fraction": 0.25, "seed": 0}
COLUMNS = ["writer", "row", "value"]


def _dead_tag() -> str:
    """The writer tag of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return f"{writer_tag().split('-')[0]}-{proc.pid}"


def test_four_concurrent_writers_keep_every_row(tmp_path):
    table = tmp_path / "table5.csv"
    go = tmp_path / "go"
    # ikml.files alone (stdlib + filelock), loaded by path: no torch import in the writers
    script = textwrap.dedent(f"""
        import importlib.util, sys, time
        from pathlib import Path
        path = {str(Path(ikml_files.__file__))!r}
        spec = importlib.util.spec_from_file_location("ikml_files", path)
        files_mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(files_mod)
        upsert_csv = files_mod.upsert_csv
        writer = sys.argv[1]
        while not Path({str(go)!r}).exists():
            time.sleep(0.001)
        for i in range(50):
            upsert_csv({str(table)!r}, {{"writer": writer, "row": i, "value": i * i}},
                       key=("writer", "row"), columns={COLUMNS!r})
    """)
    procs = [subprocess.Popen([sys.executable, "-c", script, f"w{k}"]) for k in range(4)]
    time.sleep(0.5)  # let all four start and wait at the line
    go.touch()
    assert [p.wait(timeout=300) for p in procs] == [0, 0, 0, 0]
    with table.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 200
    assert {(r["writer"], int(r["row"])) for r in rows} == {
        (f"w{k}", i) for k in range(4) for i in range(50)
    }
    assert not [p for p in tmp_path.iterdir() if p.suffix == ".tmp"]


def test_stale_temp_files_of_dead_writers_are_removed(tmp_path):
    table = tmp_path / "table4.csv"
    dead = tmp_path / f".table4.csv.{_dead_tag()}.abcd1234.tmp"
    live = tmp_path / f".table4.csv.{writer_tag()}.efgh5678.tmp"
    old = tmp_path / ".table4.csv.ijkl9012.tmp"  # untagged (an older ikml), two hours old
    fresh = tmp_path / ".table4.csv.mnop3456.tmp"  # untagged and recent: maybe still written
    other = tmp_path / f".table5.csv.{_dead_tag()}.qrst7890.tmp"  # another table's: not ours
    for p in (dead, live, old, fresh, other):
        p.write_text("half a table")
    past = time.time() - 7200
    os.utime(old, (past, past))
    assert is_stale(dead) and not is_stale(live) and is_stale(old) and not is_stale(fresh)
    upsert_csv(table, {"writer": "a", "row": 1, "value": 2}, key=("writer", "row"), columns=COLUMNS)
    assert not dead.exists() and not old.exists()
    assert live.exists() and fresh.exists() and other.exists()


def test_dataset_leftovers_of_killed_runs_are_cleaned_and_a_moved_aside_one_restored(
    iiwa7, tmp_path
):
    ds, generated = prepare_dataset(iiwa7, TINY, tmp_path)
    assert generated
    parent = ds.path.parent
    tag = _dead_tag()
    half = parent / f".tiny.tmp-{tag}-x1y2z3"
    half.mkdir()
    np.save(half / "q.npy", np.zeros((3, 7)))
    # killed between "move the old one aside" and "rename the new one in"
    aside = parent / f".tiny.old-{tag}-a1b2c3d4"
    os.replace(ds.path, aside)
    ds2, generated = prepare_dataset(iiwa7, TINY, tmp_path)
    assert not generated  # put back, not regenerated
    assert sorted(p.name for p in parent.iterdir()) == ["tiny"]
    torch.testing.assert_close(ds2.q_train, ds.q_train, rtol=0, atol=0)
    assert load_dataset(iiwa7, TINY, tmp_path).id == ds.id


def test_checkpoint_temp_files_of_dead_writers_are_removed(iiwa7, tmp_path):
    from sklearn.linear_model import LinearRegression

    from ikml.models.base import TrainData

    q = iiwa7.sample_q(80, torch.Generator().manual_seed(0))
    pos = iiwa7.fk(q)
    predictor = SklearnPredictor(LinearRegression(), name="linear")
    predictor.fit(TrainData(pos[:60], q[:60], pos[60:], q[60:]), robot=iiwa7)
    folder = tmp_path / "linear"
    folder.mkdir()
    leftover = folder / f".model.skops.{_dead_tag()}.k2j3h4g5.tmp"
    leftover.write_bytes(b"PK half a zip")
    meta = {
        "name": "linear",
        "kind": "sklearn",
        "robot": iiwa7.name,
        "robot_hash": iiwa7.hash,
        "class": "ikml.models.sklearn.SklearnPredictor",
        "dof": 7,
    }
    save_checkpoint(predictor, folder, meta)
    assert not leftover.exists()
    assert load_predictor(folder).predict(pos[:3]).shape == (3, 7)


def test_run_folders_end_with_the_process_id(tmp_path, monkeypatch):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from ikml.registry import conf_dir

    monkeypatch.setenv("IKML_ROOT", str(tmp_path))
    monkeypatch.delenv("IKML_RUN_ID", raising=False)
    seen = []
    cli.run(lambda: seen.append(os.environ["IKML_RUN_ID"]), "report", "report", argv=[])
    assert seen == [str(os.getpid())]
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(
            "eval",
            overrides=["solver=lm", f"paths.output_dir={tmp_path}"],
            return_hydra_config=True,
        )
    run = OmegaConf.to_container(cfg.hydra.run, resolve=True)["dir"]
    sweep = str(cfg.hydra.sweep.dir)
    assert run.endswith(f"_{os.getpid()}") and sweep.endswith(f"_{os.getpid()}")
    assert "/eval/runs/" in run and "/eval/multiruns/" in sweep


@pytest.mark.slow
def test_runs_started_together_get_their_own_folders(tmp_path):
    script = tmp_path / "stage.py"
    script.write_text(
        textwrap.dedent("""
        import os

        import hydra
        from hydra.core.hydra_config import HydraConfig
        from ikml import cli
        from ikml.registry import conf_dir

        @hydra.main(config_path=str(conf_dir()), config_name="report", version_base="1.3")
        def main(cfg):
            print(os.getpid(), HydraConfig.get().runtime.output_dir)

        cli.run(main, "report", "report")
    """)
    )
    env = {**os.environ, "IKML_ROOT": str(tmp_path)}
    procs = [
        subprocess.Popen(
            [sys.executable, str(script)], cwd=tmp_path, env=env, stdout=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120)[0].strip().splitlines()[-1].split() for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    dirs = [Path(out) for _, out in outs]
    assert dirs[0] != dirs[1] and all(d.is_dir() for d in dirs)
    # unique even within one second: the folder name ends with its process id
    for pid, out in outs:
        assert Path(out).name.endswith(f"_{pid}")

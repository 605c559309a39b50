"""`python -m ikml.generate`: generate(cfg) on data=tiny, the figures, reuse, and the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from ikml.data import load_dataset
from ikml.generate import format_summary, generate
from ikml.registry import conf_dir
from ikml.robot import load_robot

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _cfg(tmp_path: Path, *overrides: str):
    GlobalHydra.instance().clear()
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        return compose(
            "generate",
            overrides=[
                "data=tiny",
                f"paths.root_dir={tmp_path}",
                f"paths.output_dir={tmp_path}/run",
                "n_figure_points=400",
                *overrides,
            ],
        )


def test_generate_writes_dataset_figures_and_summary(tmp_path):
    summary = generate(_cfg(tmp_path))
    assert summary["data/generated"] is True
    assert summary["data/rows"] == 3**7
    assert (summary["data/n_train"], summary["data/n_test"]) == (1640, 547)
    assert Path(summary["data/path"]) == tmp_path / "datasets" / "iiwa7" / "tiny"
    robot = load_robot("iiwa7")
    assert summary["robot/hash"] == robot.hash
    assert summary["robot/reach_m"] == pytest.approx(0.926)
    # every position lies in the workspace sphere
    for lo, hi, c in zip(summary["data/pos_min_m"], summary["data/pos_max_m"], [0, 0, 0.34]):
        assert c - 0.926 - 1e-9 <= lo < hi <= c + 0.926 + 1e-9
    assert [Path(p).name for p in summary["figures"]] == [
        "fig2_task_space.png",
        "fig3_sampling.png",
    ]
    for fig in summary["figures"]:
        data = Path(fig).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 20_000
        assert Path(fig).parent == tmp_path / "run" / "figures"
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["data/id"] == summary["data/id"]
    ds = load_dataset(
        robot,
        {"name": "tiny", "grid_per_joint": 3, "noise_rad": 0.1, "test_fraction": 0.25, "seed": 0},
        tmp_path / "datasets",
    )
    assert ds.id == summary["data/id"]
    text = format_summary(summary)
    assert "2,187" in text and "iiwa7/tiny" in text and "fig3_sampling.png" in text


def test_generate_reuses_then_forces(tmp_path):
    first = generate(_cfg(tmp_path, "figures=false"))
    assert first["data/generated"] and first["figures"] == []
    assert not (tmp_path / "run" / "figures").exists()
    again = generate(_cfg(tmp_path, "figures=false"))
    assert again["data/generated"] is False and again["data/id"] == first["data/id"]
    forced = generate(_cfg(tmp_path, "figures=false", "force=true"))
    assert forced["data/generated"] is True


def test_generate_other_robot_and_seed(tmp_path):
    summary = generate(_cfg(tmp_path, "figures=false", "robot=iiwa7_std", "data.seed=3"))
    assert Path(summary["data/path"]) == tmp_path / "datasets" / "iiwa7_std" / "tiny"
    assert summary["data/pos_max_m"][2] > 1.0  # upright at q = 0: the grid reaches z = 1.266 m


def test_bad_figure_count(tmp_path):
    with pytest.raises(ValueError, match="n_figure_points must be an integer >= 1, got 0"):
        generate(_cfg(tmp_path, "n_figure_points=0"))


def test_cli(tmp_path):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "ikml.generate",
            "data=tiny",
            "figures=false",
            f"paths.root_dir={tmp_path}",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "rows      2,187 (train 1,640, test 547)" in proc.stdout
    assert (tmp_path / "datasets" / "iiwa7" / "tiny" / "meta.json").is_file()
    runs = list((tmp_path / "outputs" / "generate" / "runs").iterdir())
    assert len(runs) == 1 and (runs[0] / "summary.json").is_file()

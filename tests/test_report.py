"""The report builds from a tiny run and contains every table and figure it has data for."""

from __future__ import annotations

from hydra import compose, initialize_config_dir
from omegaconf import open_dict

from ikml.eval import evaluate
from ikml.paths import conf_dir
from ikml.report import build_report
from ikml.robot import load_robot
from ikml.train import train


def _compose(name, tmp_path, *overrides):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(name, overrides=list(overrides))
    with open_dict(cfg):
        cfg.paths.root_dir = str(tmp_path)
        cfg.paths.output_dir = str(tmp_path / "outputs" / name / "runs" / "r0")
    return cfg


def test_report_from_a_tiny_run(tmp_path):
    train(_compose("train", tmp_path, "model=tree", "data=tiny", "n_fitness_targets=500"))
    evaluate(
        _compose(
            "eval",
            tmp_path,
            "hybrid=dtnr",
            "eval.n_targets=6",
            "eval.batch=true",
            "eval.reference_check=false",
        )
    )
    out = build_report(
        tmp_path / "outputs",
        tmp_path / "checkpoints",
        load_robot("iiwa7"),
        tmp_path / "outputs" / "report",
    )
    page = (tmp_path / "outputs" / "report" / "report.html").read_text()
    md = (tmp_path / "outputs" / "report" / "report.md").read_text()
    for title in ("Table 4", "Table 5"):
        assert title in page and title in md
    # our row and the paper's beside it
    assert "<td>tree</td>" in page and "<td>dtnr</td>" in page
    assert "<td>0.84</td>" in page  # the paper's DTNR success rate
    assert {"convergence", "arm", "tree"} <= set(out["figures"])
    assert page.count("data:image/png;base64,") == len(out["figures"])
    for name in out["figures"]:
        assert f"## {name}" in md

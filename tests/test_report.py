"""The report builds from a tiny run and contains every table and figure it has data for."""

from __future__ import annotations

from hydra import compose, initialize_config_dir
from omegaconf import open_dict

from ikml.eval import evaluate
from ikml.registry import conf_dir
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


def test_tuning_table_takes_best_fitness_and_mean_of_best_two_times(tmp_path):
    import json

    from ikml.report import tuning_table

    runs = [
        (10, 1, [2.0, 4.0], 1.0),
        (10, 2, [1.0, 1.0], 3.0),
        (10, 3, [5.0, 5.0], 2.0),
        (20, 1, [0.5, 0.5], 4.0),
    ]
    for job, (pop, seed, err, time_s) in enumerate(runs):
        d = tmp_path / "eval" / "multiruns" / "2026-01-01_00-00-00" / str(job)
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(
            json.dumps(
                {
                    "row": {"time_s": time_s},
                    "err_mm": err,
                    "tuning": {"solver": "pso"},
                    "overrides": [
                        f"solver.pop_size={pop}",
                        f"eval.solve_seed={seed}",
                        "solver=pso",
                        "+sweep=pso_pop",
                    ],
                }
            )
        )
    table = tuning_table(tmp_path)
    rows = {r["params"]["pop_size"]: r for r in table["pso_pop"]}
    assert rows["10"]["best_fitness_mm"] == 1.0 and rows["10"]["runs"] == 3
    assert rows["10"]["time_s"] == 1.5  # mean of the two fastest runs (1.0 s, 2.0 s)
    assert rows["20"]["best_fitness_mm"] == 0.5 and rows["20"]["time_s"] == 4.0


def test_paper_numbers_use_our_column_names():
    from ikml.tables.paper import paper_table4_row, paper_table5_row, paper_tables
    from ikml.tables.table4 import TABLE4_COLUMNS
    from ikml.tables.table5 import TABLE5_COLUMNS

    tables = paper_tables()
    for method in tables["table5"]:
        row = paper_table5_row(method)
        assert set(row) <= set(TABLE5_COLUMNS) and len(row) == 10, method
        assert 0.0 <= row["success_rate"] <= 1.0
    for model in tables["table4"]:
        assert set(paper_table4_row(model)) <= set(TABLE4_COLUMNS), model
    # the Appendix 1 sweep's labels (conf/model/poly.yaml) find their rows
    assert paper_table4_row("poly_d8") == tables["appendix1_poly_degree"]["8"]
    assert paper_table5_row("dtnr_paper") == paper_table5_row("dtnr")
    assert paper_table5_row("cobyla") == {}


def test_shipped_sa_and_afsa_are_the_papers_tuned_values():
    from omegaconf import OmegaConf

    from ikml.registry import config_file
    from ikml.tables.paper import paper_tables

    tables = paper_tables()
    for method, table in (("sa", "table2_sa"), ("afsa", "table3_afsa")):
        cfg = OmegaConf.load(config_file("solver", method))
        assert {k: cfg[k] for k in tables[table]} == tables[table], method

"""Distributed runs that run: the CPU DDP trainer (gloo, 2 processes) trains the FFNN end to end,
and Hydra's Ray and submitit launchers run a 2-job sweep. The runs themselves are slow tests;
the configs are checked in the fast suite."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from ikml.registry import conf_dir

SMALL_FFNN = [
    "model.hidden=[16,16,16,16,16,16,16,16,16,16,16,16]",
    "model.batch_size=256",
    "trainer.enable_progress_bar=false",
    "trainer.enable_model_summary=false",
]


def _has(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def _run(args: list[str], root: Path, timeout: int = 480) -> subprocess.CompletedProcess:
    env = {**os.environ, "IKML_ROOT": str(root), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", *args],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    return proc


def test_ddp_cpu_trainer_config_builds_a_gloo_ddp_trainer(tmp_path):
    from hydra.utils import instantiate
    from lightning.pytorch.strategies import DDPStrategy

    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(
            "train", overrides=["trainer=ddp_cpu", "model=ffnn", f"paths.output_dir={tmp_path}"]
        )
    trainer = instantiate(cfg.trainer, logger=False)
    assert isinstance(trainer.strategy, DDPStrategy)
    assert trainer.strategy.process_group_backend == "gloo"
    assert trainer.num_devices == 2 and trainer.accelerator.__class__.__name__ == "CPUAccelerator"


@pytest.mark.parametrize("launcher", ["ray_local", "submitit_local_cpu"])
def test_launcher_presets_compose(launcher, tmp_path):
    plugin = {
        "ray_local": "hydra_plugins.hydra_ray_launcher",
        "submitit_local_cpu": "hydra_plugins.hydra_submitit_launcher",
    }[launcher]
    if not _has(plugin):
        pytest.skip(f"{plugin} not installed: pip install -e '.[cluster]'")
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(
            "eval",
            overrides=["solver=lm", f"hydra/launcher={launcher}", f"paths.output_dir={tmp_path}"],
            return_hydra_config=True,
        )
    target = cfg.hydra.launcher._target_
    if launcher == "ray_local":
        assert target.endswith("RayLauncher")
        assert cfg.hydra.launcher.ray.init.num_cpus == 2
        assert cfg.hydra.launcher.ray.remote.num_cpus == 1
    else:
        assert target.endswith("LocalLauncher") and cfg.hydra.launcher.cpus_per_task == 1


@pytest.mark.slow
def test_ddp_cpu_trains_the_ffnn_on_two_processes(tmp_path):
    proc = _run(
        [
            "ikml.train",
            "model=ffnn",
            "data=tiny",
            "trainer=ddp_cpu",
            "label=ffnn_ddp",
            "model.max_epochs=2",
            "n_fitness_targets=500",
            "torch_threads=1",
            *SMALL_FFNN,
        ],
        tmp_path,
    )
    log = proc.stdout + proc.stderr
    assert "distributed_backend=gloo" in log
    assert "Starting with 2 processes" in log
    meta = json.loads((tmp_path / "checkpoints" / "iiwa7" / "ffnn_ddp" / "meta.json").read_text())
    # each of the 2 processes takes every other batch: half the steps of a single process
    batches = math.ceil(meta["dataset"]["n_train"] / 256)
    assert meta["fit"]["epochs"] == 2
    assert meta["fit"]["global_steps"] == 2 * math.ceil(batches / 2) < 2 * batches
    assert math.isfinite(meta["metrics"]["fitness_mm"])
    runs = list((tmp_path / "outputs" / "train" / "runs").glob("*"))
    assert len(runs) == 1 and (runs[0] / "train_ddp_process_1.log").is_file()
    assert json.loads((runs[0] / "metrics.json").read_text())["label"] == "ffnn_ddp"

    from ikml.models import load_predictor

    predictor = load_predictor(tmp_path / "checkpoints" / "iiwa7" / "ffnn_ddp")
    assert predictor.module.net.n_linear == 13


def _sweep_jobs(root: Path) -> tuple[Path, list[dict]]:
    sweeps = list((root / "outputs" / "eval" / "multiruns").glob("*"))
    assert len(sweeps) == 1
    jobs = sorted(p for p in sweeps[0].iterdir() if p.is_dir() and p.name.isdigit())
    return sweeps[0], [json.loads((j / "metrics.json").read_text()) for j in jobs]


SWEEP = ["ikml.eval", "-m", "solver=lm,nr", "eval=fast", "eval.batch=true"]


@pytest.mark.slow
def test_ray_launcher_runs_a_two_job_sweep(tmp_path):
    if not _has("hydra_plugins.hydra_ray_launcher"):
        pytest.skip("hydra-ray-launcher not installed: pip install -e '.[cluster]'")
    proc = _run([*SWEEP, "hydra/launcher=ray_local"], tmp_path)
    sweep, jobs = _sweep_jobs(tmp_path)
    assert sorted(j["row"]["method"] for j in jobs) == ["lm", "nr"]
    assert all(j["row"]["success_rate"] >= 0.8 for j in jobs)
    # the jobs ran as Ray tasks, not in this process
    assert "_run_job pid=" in proc.stdout + proc.stderr
    assert "RayLauncher" in (sweep / "multirun.yaml").read_text()


@pytest.mark.slow
def test_submitit_local_launcher_runs_a_two_job_sweep(tmp_path):
    if not _has("hydra_plugins.hydra_submitit_launcher"):
        pytest.skip("hydra-submitit-launcher not installed: pip install -e '.[cluster]'")
    _run([*SWEEP, "hydra/launcher=submitit_local_cpu"], tmp_path)
    sweep, jobs = _sweep_jobs(tmp_path)
    assert sorted(j["row"]["method"] for j in jobs) == ["lm", "nr"]
    # submitit's own job records: one folder per job with its logs and pickled result
    records = [p for p in (sweep / ".submitit").iterdir() if p.is_dir() and p.name.isdigit()]
    assert len(records) == 2
    assert all(list(r.glob("*_result.pkl")) and list(r.glob("*.out")) for r in records)

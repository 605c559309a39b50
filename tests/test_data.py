"""The dataset stage: grid + noise + FK + split, atomic writes, reuse, and the loader's checks."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from scipy import stats

import ikml.data.dataset as dataset_mod
from ikml.data import IKDataset, ensure_dataset, load_dataset, prepare_dataset
from ikml.data.dataset import grid_q
from ikml.registry import conf_dir
from ikml.robot import from_dh, load_robot

TINY = {"name": "tiny", "grid_per_joint": 3, "noise_rad": 0.1, "test_fraction": 0.25, "seed": 0}
ROWS = 3**7


def _all(ds: IKDataset) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.cat([ds.q_train, ds.q_test]), torch.cat([ds.pos_train, ds.pos_test])


def _grid_values(robot) -> torch.Tensor:
    """(7, 3) the three grid values of each joint: lower limit, centre, upper limit."""
    lim = robot.limits
    return torch.stack([lim[:, 0], lim.mean(dim=1), lim[:, 1]], dim=1)


def _complete_dirs(root) -> list:
    """Directories under root that look like finished datasets."""
    return [p.parent for p in root.rglob("meta.json")]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, iiwa7) -> IKDataset:
    return ensure_dataset(iiwa7, TINY, tmp_path_factory.mktemp("data"))


# ----------------------------------------------------------------------------- contents
def test_grid_is_the_full_cartesian_product(iiwa7):
    grid = grid_q(iiwa7, 3)
    assert grid.shape == (ROWS, 7) and grid.dtype == torch.float64
    assert torch.unique(grid, dim=0).shape[0] == ROWS
    for j in range(7):
        lo, hi = iiwa7.limits[j].tolist()
        np.testing.assert_allclose(torch.unique(grid[:, j]).numpy(), [lo, 0.0, hi], atol=1e-15)
    assert grid_q(iiwa7, 8).shape == (8**7, 7)  # the paper's 2,097,152 rows


def test_grid_takes_distinct_angles_of_one_turn_on_full_turn_joints():
    from ikml.data.dataset import full_turn_joints
    from ikml.robot import from_dh

    # a 6-DOF arm whose joints 1 and 4 turn ±360° (as UR's): linspace would repeat -2π, 0, 2π
    limits = [[-360, 360], [-90, 90], [-150, 150], [-360, 360], [-90, 90], [-180, 180]]
    robot = from_dh("wide", [90, 0, 0, 90, -90, 0], [0, 400, 390, 0, 0, 0],
                    [90, 0, 0, 110, 95, 80], limits, dof=6)  # fmt: skip
    assert full_turn_joints(robot) == [0, 3, 5]  # ±180° is a full turn too
    grid = grid_q(robot, 4)
    assert grid.shape == (4**6, 6)
    for j in (0, 3, 5):
        values = torch.unique(grid[:, j])
        assert values.numel() == 4
        # one turn, evenly spaced, centred in the range: no two are the same physical angle
        np.testing.assert_allclose(values.numpy(), np.pi * np.array([-0.75, -0.25, 0.25, 0.75]))
    lo, hi = robot.limits[1].tolist()
    np.testing.assert_allclose(torch.unique(grid[:, 1]).numpy(), np.linspace(lo, hi, 4))
    assert bool(robot.within_limits(grid).all())


def test_shapes_dtypes_and_split_sizes(tiny):
    assert tiny.q_train.shape == (1640, 7) and tiny.pos_train.shape == (1640, 3)
    assert tiny.q_test.shape == (547, 7) and tiny.pos_test.shape == (547, 3)  # round(0.25 * 2187)
    for t in (tiny.q_train, tiny.pos_train, tiny.q_test, tiny.pos_test):
        assert t.dtype == torch.float64
    assert tiny.meta["rows"] == ROWS and tiny.meta["n_test"] == 547
    assert tiny.id.startswith("iiwa7/tiny-") and tiny.id == tiny.meta["id"]


def test_rows_cover_every_grid_cell_once(tiny, iiwa7):
    q, _ = _all(tiny)
    cells = torch.argmin((q[:, :, None] - _grid_values(iiwa7)).abs(), dim=-1)  # (M, 7)
    code = (cells * 3 ** torch.arange(6, -1, -1)).sum(-1)
    assert torch.unique(code).shape[0] == ROWS


def test_noise_bounds_and_uniformity(tiny, iiwa7):
    q, _ = _all(tiny)
    assert bool(iiwa7.within_limits(q, tol_rad=0.0).all())
    dev = (q[:, :, None] - _grid_values(iiwa7)).abs().min(dim=-1).values  # (M, 7)
    assert float(dev.max()) <= 0.1 + 1e-12
    assert float(dev.max()) > 0.09  # the noise really spans ±0.1
    # the middle grid value (0) is never clipped: its noise is U(-0.1, 0.1)
    mid = q[q.abs() < 0.5]
    assert mid.numel() > 1000
    assert stats.kstest(mid.numpy(), "uniform", args=(-0.1, 0.2)).pvalue > 1e-3
    # the end values are clipped: a share of rows sits exactly on the limits
    assert bool((q == iiwa7.limits[:, 1]).any()) and bool((q == iiwa7.limits[:, 0]).any())


def test_positions_are_fk(tiny, iiwa7):
    q, pos = _all(tiny)
    np.testing.assert_allclose(pos.numpy(), iiwa7.fk_pk(q)[:, :3, 3].numpy(), rtol=0, atol=1e-12)
    check = tiny.meta["fk"]["check_vs_pytorch_kinematics"]
    assert check["rows"] == 2000 and check["max_dev_m"] <= 1e-9


def test_split_is_disjoint_and_seeded(tiny, iiwa7, tmp_path):
    train = {tuple(r) for r in tiny.q_train.tolist()}
    test = {tuple(r) for r in tiny.q_test.tolist()}
    assert not train & test and len(train) + len(test) == ROWS
    other = ensure_dataset(iiwa7, {**TINY, "seed": 1}, tmp_path)
    assert not torch.equal(other.q_test, tiny.q_test)


def test_meta_records_provenance(tiny, iiwa7):
    meta = json.loads((tiny.path / "meta.json").read_text())
    assert meta == tiny.meta
    assert meta["robot"]["hash"] == iiwa7.hash and meta["robot"]["name"] == "iiwa7"
    assert meta["robot"]["source"] == iiwa7.source
    np.testing.assert_allclose(meta["robot"]["limits_rad"], iiwa7.limits.numpy())
    assert meta["units"] == {"q": "rad", "pos": "m"}
    assert meta["data"]["seed"] == 0 and meta["data"]["grid_per_joint"] == 3
    assert meta["noise"]["half_width_rad"] == 0.1
    assert meta["n_train"] + meta["n_test"] == meta["rows"] == ROWS
    assert meta["ikml_version"] and meta["created_utc"]
    assert np.load(tiny.path / "q.npy").shape == (ROWS, 7)
    assert np.load(tiny.path / "split.npy").dtype == np.bool_


def test_seed_determinism(iiwa7, tmp_path):
    a = ensure_dataset(iiwa7, TINY, tmp_path / "a")
    b = ensure_dataset(iiwa7, TINY, tmp_path / "b")
    for x, y in zip((*_all(a), a.q_test), (*_all(b), b.q_test)):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    assert a.id == b.id


def test_max_rows_subsample(iiwa7, tmp_path):
    ds = ensure_dataset(iiwa7, {**TINY, "name": "sub", "max_rows": 1000}, tmp_path)
    assert ds.n_train + ds.n_test == 1000 and ds.n_test == 250
    full = {tuple(r) for r in torch.cat([ds.q_train, ds.q_test]).tolist()}
    tiny_all = ensure_dataset(iiwa7, TINY, tmp_path)
    assert full <= {tuple(r) for r in _all(tiny_all)[0].tolist()}  # rows of the same noisy grid


def test_dictconfig_and_std_robot(iiwa7_std, tmp_path):
    cfg = OmegaConf.load(conf_dir() / "data" / "tiny.yaml")
    ds = ensure_dataset(iiwa7_std, cfg, tmp_path)
    assert ds.path == tmp_path / "iiwa7_std" / "tiny"
    assert ds.meta["robot"]["hash"] == iiwa7_std.hash
    np.testing.assert_allclose(ds.pos_test.numpy(), iiwa7_std.fk(ds.q_test).numpy(), atol=1e-12)


# ----------------------------------------------------------------------------- reuse and force
def test_reuse_and_force(iiwa7, tmp_path):
    ds, generated = prepare_dataset(iiwa7, TINY, tmp_path)
    assert generated
    stamp = os.stat(ds.path / "q.npy").st_mtime_ns
    again, generated = prepare_dataset(iiwa7, TINY, tmp_path)
    assert not generated and os.stat(ds.path / "q.npy").st_mtime_ns == stamp
    torch.testing.assert_close(again.q_train, ds.q_train, rtol=0, atol=0)
    forced, generated = prepare_dataset(iiwa7, TINY, tmp_path, force=True)
    assert generated and os.stat(ds.path / "q.npy").st_mtime_ns != stamp
    torch.testing.assert_close(forced.q_train, ds.q_train, rtol=0, atol=0)
    assert sorted(p.name for p in (tmp_path / "iiwa7").iterdir()) == ["tiny"]  # no leftovers


def test_mismatched_config_regenerates_on_ensure_and_raises_on_load(iiwa7, tmp_path):
    ensure_dataset(iiwa7, TINY, tmp_path)
    with pytest.raises(ValueError, match=r"seed: on disk 0 vs config 5"):
        load_dataset(iiwa7, {**TINY, "seed": 5}, tmp_path)
    ds, generated = prepare_dataset(iiwa7, {**TINY, "seed": 5}, tmp_path)
    assert generated and ds.meta["data"]["seed"] == 5
    assert load_dataset(iiwa7, {**TINY, "seed": 5}, tmp_path).id == ds.id


def test_load_refuses_robot_hash_mismatch(iiwa7, tmp_path):
    ensure_dataset(iiwa7, TINY, tmp_path)
    cfg = dict(iiwa7.source)
    cfg.pop("kind")
    impostor = from_dh("iiwa7", **{**cfg, "d_mm": [340, 0, 400, 0, 400, 0, 150]})
    with pytest.raises(ValueError, match=rf"hash '{iiwa7.hash}'.*{impostor.hash}.*force=true"):
        load_dataset(impostor, TINY, tmp_path)


def test_load_missing_names_the_command(iiwa7, tmp_path):
    with pytest.raises(ValueError, match=r"python -m ikml.generate robot=iiwa7 data=tiny"):
        load_dataset(iiwa7, TINY, tmp_path)
    with pytest.raises(ValueError, match="no complete dataset"):
        load_dataset("iiwa7", TINY, tmp_path)  # a robot name works too


def test_load_refuses_corrupt_arrays(iiwa7, tmp_path):
    ds = ensure_dataset(iiwa7, TINY, tmp_path)
    np.save(ds.path / "pos.npy", np.zeros((10, 3)))
    with pytest.raises(ValueError, match="corrupt"):
        load_dataset(iiwa7, TINY, tmp_path)


# ----------------------------------------------------------------------------- atomicity
@pytest.mark.parametrize("fail_at", ["pos.npy", "meta.json", "rename"])
def test_interrupted_write_leaves_nothing_complete(iiwa7, tmp_path, monkeypatch, fail_at):
    real_save, real_json, real_replace = np.save, dataset_mod._write_json, os.replace

    def boom(*_a, **_k):
        raise KeyboardInterrupt(f"interrupted at {fail_at}")

    if fail_at == "pos.npy":
        monkeypatch.setattr(
            dataset_mod.np,
            "save",
            lambda f, a: boom() if str(f).endswith("pos.npy") else real_save(f, a),
        )
    elif fail_at == "meta.json":
        monkeypatch.setattr(dataset_mod, "_write_json", boom)
    else:
        monkeypatch.setattr(dataset_mod.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        ensure_dataset(iiwa7, TINY, tmp_path)
    monkeypatch.setattr(dataset_mod.np, "save", real_save)
    monkeypatch.setattr(dataset_mod, "_write_json", real_json)
    monkeypatch.setattr(dataset_mod.os, "replace", real_replace)
    assert _complete_dirs(tmp_path) == []
    assert not (tmp_path / "iiwa7" / "tiny").exists()
    assert list((tmp_path / "iiwa7").iterdir()) == []  # the temp dir was cleaned up
    with pytest.raises(ValueError, match="no complete dataset"):
        load_dataset(iiwa7, TINY, tmp_path)
    ds, generated = prepare_dataset(iiwa7, TINY, tmp_path)
    assert generated and ds.n_train + ds.n_test == ROWS


def test_interrupted_overwrite_keeps_the_old_dataset(iiwa7, tmp_path, monkeypatch):
    old = ensure_dataset(iiwa7, TINY, tmp_path)
    monkeypatch.setattr(dataset_mod, "_write_json", lambda *_: (_ for _ in ()).throw(OSError("x")))
    with pytest.raises(OSError):
        ensure_dataset(iiwa7, TINY, tmp_path, force=True)
    monkeypatch.undo()
    again = load_dataset(iiwa7, TINY, tmp_path)
    torch.testing.assert_close(again.q_train, old.q_train, rtol=0, atol=0)


def test_killed_run_leftovers_are_not_datasets(iiwa7, tmp_path):
    # what a SIGKILL can leave: a half-written temp dir, and a final dir without meta.json
    root = tmp_path / "iiwa7"
    (root / ".tiny.tmp-dead").mkdir(parents=True)
    np.save(root / ".tiny.tmp-dead" / "q.npy", np.zeros((3, 7)))
    (root / "tiny").mkdir()
    np.save(root / "tiny" / "q.npy", np.zeros((3, 7)))
    with pytest.raises(ValueError, match="no complete dataset"):
        load_dataset(iiwa7, TINY, tmp_path)
    ds, generated = prepare_dataset(iiwa7, TINY, tmp_path)
    assert generated and load_dataset(iiwa7, TINY, tmp_path).id == ds.id


def test_losing_a_concurrent_write_uses_the_winners_dataset(iiwa7, tmp_path, monkeypatch):
    real = dataset_mod._write_atomic

    def lose_the_race(path, *args):
        real(path, *args)  # the other process's identical dataset lands first
        raise OSError(39, "Directory not empty")

    monkeypatch.setattr(dataset_mod, "_write_atomic", lose_the_race)
    ds, generated = prepare_dataset(iiwa7, TINY, tmp_path)
    assert not generated and ds.n_train + ds.n_test == ROWS


def test_write_error_without_a_winner_propagates(iiwa7, tmp_path, monkeypatch):
    def fail(*_args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(dataset_mod, "_write_atomic", fail)
    with pytest.raises(OSError, match="No space"):
        prepare_dataset(iiwa7, TINY, tmp_path)


def test_fk_check_failure_refuses_to_write(tmp_path, monkeypatch):
    robot = load_robot("iiwa7")
    real = robot.fk_pk
    monkeypatch.setattr(robot, "fk_pk", lambda q: real(q) + 1e-6)
    with pytest.raises(ValueError, match=r"disagrees with pytorch-kinematics by 1\.732e-06 m"):
        ensure_dataset(robot, TINY, tmp_path)
    assert _complete_dirs(tmp_path) == []


# ----------------------------------------------------------------------------- bad config
@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"grid_per_joint": 1}, r"grid_per_joint must be an integer >= 2, got 1"),
        ({"grid_per_joint": 2.5}, r"grid_per_joint .* got 2\.5"),
        ({"noise_rad": -0.1}, r"noise_rad must be >= 0, got -0\.1"),
        ({"noise_rad": float("nan")}, r"noise_rad must be a finite number, got nan"),
        ({"test_fraction": 1.0}, r"test_fraction must be in \[0, 1\), got 1\.0"),
        ({"seed": -3}, r"seed must be an integer >= 0, got -3"),
        ({"name": "a/b"}, r"data.name .* got 'a/b'"),
        ({"max_rows": 0}, r"max_rows must be an integer >= 1, got 0"),
        ({"grid_per_joint": 20}, r"grid_per_joint=20 gives 1,280,000,000 rows"),
    ],
)
def test_bad_data_config(iiwa7, tmp_path, change, message):
    with pytest.raises(ValueError, match=message):
        ensure_dataset(iiwa7, {**TINY, **change}, tmp_path)


def test_missing_data_key(iiwa7, tmp_path):
    cfg = dict(TINY)
    cfg.pop("noise_rad")
    with pytest.raises(ValueError, match=r"lacks \['noise_rad'\]"):
        ensure_dataset(iiwa7, cfg, tmp_path)


@pytest.mark.slow
def test_full_paper_dataset(iiwa7, tmp_path):
    cfg = OmegaConf.load(conf_dir() / "data" / "paper.yaml")
    ds = ensure_dataset(iiwa7, cfg, tmp_path)
    assert ds.n_train == 1_572_864 and ds.n_test == 524_288  # 8^7 = 2,097,152 rows, 25 % test
    assert ds.meta["fk"]["check_vs_pytorch_kinematics"]["max_dev_m"] <= 1e-9

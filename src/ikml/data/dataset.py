"""The paper's dataset: a joint-space grid with noise, its FK, a seeded train/test split.

Rows are (θ1..θn, x, y, z): ``grid_per_joint`` values per joint over its limits (linspace; 8 gives
8^7 = 2,097,152 rows for a 7-DOF arm, the paper's "2,097,157"; 8^6 for a 6-DOF one; a joint that
turns a full turn or more takes distinct angles of one turn, see `grid_q`), plus uniform noise in
±``noise_rad`` on every angle, clipped back into the limits, then FK in float64 through the robot's
fast kernel. A seeded random subsample of the rows is re-done through pytorch-kinematics (the source
of truth) and the dataset is refused if the two disagree by more than `FK_CHECK_TOL_M`. One
``torch.Generator(data.seed)`` draws, in this order, the noise, the ``max_rows`` subsample, the
split and the check rows.

On disk, ``<data_dir>/<robot.name>/<data.name>/`` holds ``q.npy`` (M, n) float64 [rad],
``pos.npy`` (M, 3) float64 [m], ``split.npy`` (M,) bool (True = test row) and ``meta.json``.
Writing is atomic: everything goes into a temporary sibling directory, ``meta.json`` last, and
the directory is renamed into place last, so an interrupted run never leaves a directory that
looks complete; the next run removes what a killed one left (temporary directories of dead
writers) and puts back a previous dataset a kill left moved aside. ``meta.json`` records the
SHA-256 of each array file and every load checks them, so a permuted, swapped or truncated file
is refused (regenerate with ``force=true``). A complete dataset whose meta matches the robot hash
and the data config is reused.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import tempfile
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ikml.files import file_sha256, glob_escape, is_stale, remove_stale, writer_tag
from ikml.kernels import torch_threads
from ikml.registry import check_name, valid_name
from ikml.robot import Robot, load_robot

__all__ = [
    "FK_CHECK_ROWS",
    "FK_CHECK_TOL_M",
    "IKDataset",
    "data_spec",
    "ensure_dataset",
    "full_turn_joints",
    "grid_q",
    "load_dataset",
    "make_dataset",
    "prepare_dataset",
]

log = logging.getLogger(__name__)

_F64 = torch.float64
FORMAT_VERSION = 2  # 2: meta.json records the files' SHA-256
FK_CHECK_ROWS = 2000
FK_CHECK_TOL_M = 1e-9
_FILES = ("q.npy", "pos.npy", "split.npy")
_MAX_GRID_ROWS = 100_000_000  # ~14 GiB of float64 grid, noise and positions
_CHUNK_ROWS = 1 << 17  # progress granularity only; the FK kernel chunks internally
# keys that change the rows; `name` only picks the directory
_CONTENT_KEYS = ("grid_per_joint", "noise_rad", "test_fraction", "seed", "max_rows")


# ---------------------------------------------------------------------------- config
def data_spec(data_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """Validate a ``data`` config node and return its normalised content as a plain dict.

    Keys: ``name`` (str), ``grid_per_joint`` (int >= 2), ``noise_rad`` (float >= 0),
    ``test_fraction`` (float in [0, 1)), ``seed`` (int), optional ``max_rows`` (int > 0 or null:
    a seeded subsample of the noisy grid). Other keys are ignored.
    """
    if not isinstance(data_cfg, Mapping):
        try:  # DictConfig is a MutableMapping, but be lenient with other mapping-likes
            data_cfg = dict(data_cfg)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"data config must be a mapping, got {type(data_cfg).__name__}"
            ) from exc
    missing = [
        k
        for k in ("name", "grid_per_joint", "noise_rad", "test_fraction", "seed")
        if k not in data_cfg
    ]
    if missing:
        raise ValueError(f"data config lacks {missing}; got keys {sorted(map(str, data_cfg))}")

    def integer(key: str, low: int) -> int:
        value = data_cfg[key]
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
            raise ValueError(f"data.{key} must be an integer >= {low}, got {value!r}")
        return int(value)

    def number(key: str) -> float:
        value = data_cfg[key]
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise ValueError(f"data.{key} must be a finite number, got {value!r}")
        return float(value)

    name = data_cfg["name"]
    if not valid_name(name):
        raise ValueError(f"data.name must be a plain directory name, got {name!r}")
    noise_rad = number("noise_rad")
    if noise_rad < 0:
        raise ValueError(f"data.noise_rad must be >= 0, got {noise_rad!r}")
    test_fraction = number("test_fraction")
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"data.test_fraction must be in [0, 1), got {test_fraction!r}")
    max_rows = data_cfg.get("max_rows")
    spec = {
        "name": name,
        "grid_per_joint": integer("grid_per_joint", 2),
        "noise_rad": noise_rad,
        "test_fraction": test_fraction,
        "seed": integer("seed", 0),
        "max_rows": None if max_rows is None else integer("max_rows", 1),
    }
    return spec


def _config_hash(spec: Mapping[str, Any]) -> str:
    content = {k: spec[k] for k in _CONTENT_KEYS} | {"format": FORMAT_VERSION}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:8]


def _path(robot: Robot, spec: Mapping[str, Any], data_dir: str | Path) -> Path:
    return Path(data_dir) / check_name(robot.name, "robot") / spec["name"]


# ---------------------------------------------------------------------------- generation
def full_turn_joints(robot: Robot) -> list[int]:
    """0-based indices of the joints whose range spans a full turn or more (UR's ±2π)."""
    span = robot.limits[:, 1] - robot.limits[:, 0]
    return [int(j) for j in torch.nonzero(span >= 2 * math.pi - 1e-9).flatten()]


def grid_q(robot: Robot, grid_per_joint: int) -> Tensor:
    """The full joint grid: (grid_per_joint ** dof, dof) float64 [rad], the last joint varying
    fastest.

    Each joint takes ``grid_per_joint`` values: linspace over its limits (the paper's grid), or,
    for a joint whose range spans a full turn (`full_turn_joints`), that many distinct angles of
    one turn centred in the range (a linspace over [-2π, 2π] would repeat one angle at -2π, 0 and
    2π, and at 3 values give a single pose).
    """
    wide = set(full_turn_joints(robot))
    axes = []
    for j, (lo, hi) in enumerate(robot.limits.tolist()):
        if j in wide:
            mid = 0.5 * (lo + hi)
            frac = (torch.arange(grid_per_joint, dtype=_F64) + 0.5) / grid_per_joint - 0.5
            axes.append(mid + 2 * math.pi * frac)
        else:
            axes.append(torch.linspace(float(lo), float(hi), grid_per_joint, dtype=_F64))
    grid = torch.cartesian_prod(*axes)
    return grid.reshape(-1, robot.dof)  # cartesian_prod of one axis is 1-D


def make_dataset(
    robot: Robot, data_cfg: Mapping[str, Any], progress: bool | None = None
) -> tuple[Tensor, Tensor, Tensor, dict[str, Any]]:
    """Generate a dataset in memory.

    Args:
        robot: the arm.
        data_cfg: the ``data`` config (see `data_spec`).
        progress: show a tqdm bar over FK chunks (None: only on a terminal).

    Returns:
        q (M, dof) float64 [rad], pos (M, 3) float64 [m], is_test (M,) bool, and the FK check
        record ``{"rows", "max_dev_m", "tol_m"}``.

    Raises:
        ValueError: on a bad config, or if the fast FK disagrees with pytorch-kinematics by more
            than `FK_CHECK_TOL_M` on the check rows.
    """
    from tqdm.auto import tqdm

    spec = data_spec(data_cfg)
    full_rows = spec["grid_per_joint"] ** robot.dof
    if full_rows > _MAX_GRID_ROWS:
        raise ValueError(
            f"data.grid_per_joint={spec['grid_per_joint']} gives {full_rows:,} rows for "
            f"{robot.dof} joints, more than {_MAX_GRID_ROWS:,}"
        )
    gen = torch.Generator().manual_seed(spec["seed"])
    q = grid_q(robot, spec["grid_per_joint"])
    rows = q.shape[0]
    # one (M, dof) draw in a fixed order keeps the rows independent of any chunk size
    noise = torch.rand(rows, robot.dof, generator=gen, dtype=_F64)
    q.add_(noise.mul_(2.0 * spec["noise_rad"]).sub_(spec["noise_rad"]))
    del noise
    lim = robot.limits
    torch.clamp_(q, min=lim[:, 0], max=lim[:, 1])
    if spec["max_rows"] is not None and spec["max_rows"] < rows:
        keep = torch.randperm(rows, generator=gen)[: spec["max_rows"]].sort().values
        q = q[keep]
        rows = q.shape[0]
    n_test = round(spec["test_fraction"] * rows)
    is_test = torch.zeros(rows, dtype=torch.bool)
    is_test[torch.randperm(rows, generator=gen)[:n_test]] = True

    pos = torch.empty(rows, 3, dtype=_F64)
    starts = range(0, rows, _CHUNK_ROWS)
    disable = None if progress is None else not progress
    for start in tqdm(starts, desc=f"FK {robot.name}", unit="chunk", disable=disable):
        pos[start : start + _CHUNK_ROWS] = robot.fk_unchecked(q[start : start + _CHUNK_ROWS])

    check = torch.randperm(rows, generator=gen)[:FK_CHECK_ROWS]
    # the reference on one torch thread: torch's multi-threaded float64 cos/sin were seen off
    # by ~1e-8 in some processes (about one in fifteen here), 10x the tolerance of the check
    with torch_threads(1):
        pos_pk = robot.fk_pk(q[check])[:, :3, 3]
    max_dev_m = float(torch.linalg.norm(pos_pk - pos[check], dim=-1).max()) if rows else 0.0
    if not max_dev_m <= FK_CHECK_TOL_M:
        raise ValueError(
            f"fast FK of robot {robot.name!r} disagrees with pytorch-kinematics by "
            f"{max_dev_m:.3e} m on {check.numel()} check rows (tolerance {FK_CHECK_TOL_M:.0e} m); "
            "refusing to write the dataset"
        )
    fk_check = {"rows": int(check.numel()), "max_dev_m": max_dev_m, "tol_m": FK_CHECK_TOL_M}
    return q, pos, is_test, fk_check


def _ikml_version() -> str:
    try:
        from importlib.metadata import version

        return version("ikml")
    except Exception:  # not installed as a distribution (e.g. run from a source tree)
        return "unknown"


def _meta(
    robot: Robot, spec: dict, q: Tensor, is_test: Tensor, fk_check: dict, generation_s: float
) -> dict[str, Any]:
    n_test = int(is_test.sum())
    return {
        "format": FORMAT_VERSION,
        "id": f"{robot.name}/{spec['name']}-{_config_hash(spec)}",
        "robot": {
            "name": robot.name,
            "hash": robot.hash,
            "dof": robot.dof,
            "source": robot.source,
            "limits_rad": robot.limits.tolist(),
        },
        "data": spec | {"config_hash": _config_hash(spec)},
        "grid": {
            "per_joint": spec["grid_per_joint"],
            "full_rows": spec["grid_per_joint"] ** robot.dof,
            "full_turn_joints": full_turn_joints(robot),
        },
        "noise": {
            "kind": "uniform",
            "half_width_rad": spec["noise_rad"],
            "clipped_to_limits": True,
        },
        "rows": int(q.shape[0]),
        "n_train": int(q.shape[0]) - n_test,
        "n_test": n_test,
        "files": {
            "q.npy": {"shape": list(q.shape), "dtype": "float64", "unit": "rad"},
            "pos.npy": {"shape": [int(q.shape[0]), 3], "dtype": "float64", "unit": "m"},
            "split.npy": {
                "shape": [int(q.shape[0])],
                "dtype": "bool",
                "meaning": "True = test row",
            },
        },
        "columns": [f"theta{i + 1}" for i in range(robot.dof)] + ["x", "y", "z"],
        "units": {"q": "rad", "pos": "m"},
        "fk": {
            "kernel": "ikml.Robot.fk_unchecked (float64)",
            "check_vs_pytorch_kinematics": fk_check,
        },
        "generation_s": generation_s,
        "ikml_version": _ikml_version(),
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


# ---------------------------------------------------------------------------- disk
def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def _write_atomic(path: Path, q: Tensor, pos: Tensor, is_test: Tensor, meta: dict) -> None:
    """Write into a temporary sibling directory, meta.json last (with the files' SHA-256, also
    recorded in ``meta``), then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tag = writer_tag()
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-{tag}-", dir=path.parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private; a dataset is meant to be shared
    old = None
    try:
        np.save(tmp / "q.npy", q.numpy())
        np.save(tmp / "pos.npy", pos.numpy())
        np.save(tmp / "split.npy", is_test.numpy())
        for name in _FILES:
            meta["files"][name]["sha256"] = file_sha256(tmp / name)
        _write_json(tmp / "meta.json", meta)
        # POSIX cannot rename over a non-empty directory: move the old one aside first
        if path.exists():
            old = path.with_name(f".{path.name}.old-{tag}-{uuid.uuid4().hex[:8]}")
            os.replace(path, old)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not path.exists():
            os.replace(old, path)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _clean_leftovers(path: Path) -> None:
    """Undo what killed writers of ``path`` left: put a previous dataset that was moved aside
    back when ``path`` is gone, then delete their temporary and old directories."""
    parent, pattern = path.parent, glob_escape(path.name)
    if not parent.is_dir():
        return
    if not path.exists():
        olds = [
            p for p in parent.glob(f".{pattern}.old-*") if is_stale(p) and _read_meta(p) is not None
        ]
        if olds:
            newest = max(olds, key=lambda p: p.stat().st_mtime)
            os.replace(newest, path)
            log.warning("restored dataset %s, left moved aside by an interrupted run", path)
    removed = remove_stale(parent, f".{pattern}.tmp-*") + remove_stale(parent, f".{pattern}.old-*")
    if removed:
        log.info("removed %d leftovers of interrupted runs: %s", len(removed), removed)


def _read_meta(path: Path) -> dict | None:
    """The meta of a complete dataset directory, else None."""
    meta_path = path / "meta.json"
    if not meta_path.is_file() or not all((path / f).is_file() for f in _FILES):
        return None
    try:
        return json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _mismatch(robot: Robot, spec: dict, meta: dict) -> str | None:
    """Why a dataset's meta does not match the configured robot and data, or None."""
    have = meta.get("robot", {}).get("hash")
    if have != robot.hash:
        return (
            f"it was generated for robot {meta.get('robot', {}).get('name')!r} with hash "
            f"{have!r}, but the configured robot {robot.name!r} has hash {robot.hash!r}"
        )
    # datasets written before the full-turn rule lack the key: for them it was []
    turns = meta.get("grid", {}).get("full_turn_joints", [])
    if turns != full_turn_joints(robot):
        return f"its grid treats joints {turns} as full turns, this ikml {full_turn_joints(robot)}"
    data = meta.get("data", {})
    diff = {k: (data.get(k), spec[k]) for k in _CONTENT_KEYS if data.get(k) != spec[k]}
    if diff or data.get("config_hash") != _config_hash(spec):
        pretty = ", ".join(f"{k}: on disk {a!r} vs config {b!r}" for k, (a, b) in diff.items())
        return f"its data config differs ({pretty or 'format version'})"
    return None


@dataclass(frozen=True, repr=False)
class IKDataset:
    """A loaded dataset, split into train and test rows (float64 CPU tensors).

    Attributes:
        q_train: (M_train, dof) [rad]; pos_train: (M_train, 3) [m].
        q_test: (M_test, dof) [rad]; pos_test: (M_test, 3) [m].
        meta: the parsed ``meta.json``.
        path: the dataset directory.
        id: ``"<robot>/<data.name>-<config hash>"``, names the content (for checkpoint metas).
    """

    q_train: Tensor
    pos_train: Tensor
    q_test: Tensor
    pos_test: Tensor
    meta: dict
    path: Path
    id: str

    @property
    def n_train(self) -> int:
        return int(self.q_train.shape[0])

    @property
    def n_test(self) -> int:
        return int(self.q_test.shape[0])

    def __repr__(self) -> str:
        return (
            f"IKDataset(id={self.id!r}, n_train={self.n_train}, n_test={self.n_test}, "
            f"path={str(self.path)!r})"
        )


def _from_arrays(q: Tensor, pos: Tensor, is_test: Tensor, meta: dict, path: Path) -> IKDataset:
    train = ~is_test
    return IKDataset(q[train], pos[train], q[is_test], pos[is_test], meta, path, meta["id"])


def _hint(robot: Robot, spec: dict) -> str:
    return f"`python -m ikml.generate robot={robot.name} data={spec['name']}`"


def load_dataset(
    robot: Robot | str | Mapping, data_cfg: Mapping[str, Any], data_dir: str | Path
) -> IKDataset:
    """Load a generated dataset; never generates.

    Args:
        robot: the configured arm (a `Robot` or a `load_robot` spec).
        data_cfg: the ``data`` config node (see `data_spec`).
        data_dir: the datasets root (``cfg.paths.data_dir``).

    Raises:
        ValueError: if the dataset is missing or incomplete (the message names the
            ``python -m ikml.generate`` command), or if its robot hash or data config does not
            match the configured ones.
    """
    robot = load_robot(robot)
    spec = data_spec(data_cfg)
    path = _path(robot, spec, data_dir)
    meta = _read_meta(path)
    if meta is None:
        raise ValueError(
            f"no complete dataset at {str(path)!r}; generate it with {_hint(robot, spec)}"
        )
    why = _mismatch(robot, spec, meta)
    if why is not None:
        raise ValueError(
            f"dataset {str(path)!r} does not match: {why}; regenerate it with "
            f"{_hint(robot, spec)[:-1]} force=true`"
        )
    regenerate = f"regenerate it with {_hint(robot, spec)[:-1]} force=true`"
    for name in _FILES:
        want = meta.get("files", {}).get(name, {}).get("sha256")
        have = file_sha256(path / name)
        if have != want:
            raise ValueError(
                f"dataset {str(path)!r} is corrupt: {name} has sha256 {have[:12]}..., meta.json "
                f"records {str(want)[:12]}... (edited, swapped or truncated); {regenerate}"
            )
    try:
        q = torch.from_numpy(np.load(path / "q.npy"))
        pos = torch.from_numpy(np.load(path / "pos.npy"))
        is_test = torch.from_numpy(np.load(path / "split.npy"))
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"dataset {str(path)!r} is corrupt: {exc}; {regenerate}") from exc
    rows = meta.get("rows")
    if (
        q.shape != (rows, robot.dof)
        or pos.shape != (rows, 3)
        or is_test.shape != (rows,)
        or q.dtype != _F64
        or pos.dtype != _F64
        or is_test.dtype != torch.bool
    ):
        raise ValueError(
            f"dataset {str(path)!r} is corrupt: meta says {rows} rows but q {tuple(q.shape)} "
            f"{q.dtype}, pos {tuple(pos.shape)} {pos.dtype}, split {tuple(is_test.shape)} "
            f"{is_test.dtype}; {regenerate}"
        )
    return _from_arrays(q, pos, is_test, meta, path)


def prepare_dataset(
    robot: Robot | str | Mapping,
    data_cfg: Mapping[str, Any],
    data_dir: str | Path,
    force: bool = False,
    progress: bool | None = None,
) -> tuple[IKDataset, bool]:
    """`ensure_dataset`, also telling whether it generated: returns (dataset, generated)."""
    robot = load_robot(robot)
    spec = data_spec(data_cfg)
    path = _path(robot, spec, data_dir)
    _clean_leftovers(path)
    before = _read_meta(path)
    meta = None if force else before
    if meta is not None:
        why = _mismatch(robot, spec, meta)
        if why is None:
            log.info("reusing dataset %s", path)
            return load_dataset(robot, spec, data_dir), False
        log.info("regenerating dataset %s: %s", path, why)
    t0 = time.perf_counter()
    q, pos, is_test, fk_check = make_dataset(robot, spec, progress=progress)
    meta = _meta(robot, spec, q, is_test, fk_check, generation_s=time.perf_counter() - t0)
    try:
        _write_atomic(path, q, pos, is_test, meta)
    except OSError:
        # a concurrent writer (another rank of a multirun) renamed its copy in first: use it
        theirs = _read_meta(path)
        if theirs is None or theirs == before or _mismatch(robot, spec, theirs) is not None:
            raise
        log.info("dataset %s was written concurrently by another process; using it", path)
        return load_dataset(robot, spec, data_dir), False
    log.info(
        "wrote dataset %s (%d rows, fk check %.2e m)", path, meta["rows"], fk_check["max_dev_m"]
    )
    return _from_arrays(q, pos, is_test, meta, path), True


def ensure_dataset(
    robot: Robot | str | Mapping,
    data_cfg: Mapping[str, Any],
    data_dir: str | Path,
    force: bool = False,
    progress: bool | None = None,
) -> IKDataset:
    """The dataset for (robot, data config): reused if a complete matching one exists on disk,
    else generated and written atomically (``force=True`` always regenerates).

    Args:
        robot: a `Robot` or a `load_robot` spec.
        data_cfg: the ``data`` config node (see `data_spec`).
        data_dir: the datasets root (``cfg.paths.data_dir``).
        force: regenerate even if a matching dataset exists.
        progress: tqdm bar over FK chunks (None: only on a terminal).
    """
    return prepare_dataset(robot, data_cfg, data_dir, force=force, progress=progress)[0]

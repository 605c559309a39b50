"""The batch stage's output folder in every state a kill, a careless user or a tamperer leaves:
``batch.overwrite=true`` starts it over, a bad ``batch.json`` is one error naming the field, a
finished run's outputs are re-checked on every rerun (and repaired), a chunk with a non-finite
q is solved again.

The table `STATES` lists each corruption with what it must give: a ValueError with a message
fragment, or a repair (the clean run's outputs again, the log naming what was found, and how
many chunks needed no solve).
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from test_batch import as_if_killed

from ikml.batch import run_batch
from ikml.files import file_sha256
from ikml.registry import conf_dir
from ikml.targets import sample_reachable

pytestmark = pytest.mark.usefixtures("one_thread")

OUTPUTS = ("q", "err_mm", "success", "iterations")
COMMON = ["solver=lm", "solver.retries=[]", "batch.chunk_size=300", "batch.progress=false"]


def cfg_for(*overrides: str):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        return compose("batch", overrides=[*COMMON, *overrides])


@pytest.fixture(scope="module")
def runs(tmp_path_factory, iiwa7) -> dict[str, Path]:
    """900 targets (every tenth out of reach) in 3 chunks of 300, run once with the chunks
    removed ("plain") and once with them kept ("kept"); the input is ``runs["input"]``."""
    root = tmp_path_factory.mktemp("runs")
    t, _ = sample_reachable(iiwa7, 900, torch.Generator().manual_seed(3))
    t = t.numpy().copy()
    t[::10] += np.array([2.0, 0.0, 0.0])
    np.save(root / "t.npy", t)
    for name, extra in (("plain", []), ("kept", ["batch.keep_chunks=true"])):
        run_batch(cfg_for(f"batch.input={root / 't.npy'}", f"batch.output={root / name}", *extra))
    return {"input": root / "t.npy", "plain": root / "plain", "kept": root / "kept"}


def load_outputs(out: Path) -> dict[str, np.ndarray]:
    return {k: np.load(out / f"{k}.npy", allow_pickle=False) for k in OUTPUTS}


def chunk_file(out: Path, index: int) -> Path:
    return out / "chunks" / f"{index:08d}.npz"


def copy_of(runs: dict[str, Path], base: str, dst: Path) -> Path:
    """A copy of a finished run; base "killed": of the kept one as a kill before assembly
    leaves it (record incomplete, no outputs)."""
    if base == "killed":
        return as_if_killed(runs["kept"], dst)
    shutil.copytree(runs[base], dst)
    return dst


def rerun(runs: dict[str, Path], out: Path, *extra: str) -> dict:
    return run_batch(cfg_for(f"batch.input={runs['input']}", f"batch.output={out}", *extra))


def assert_clean(runs: dict[str, Path], out: Path, iiwa7) -> None:
    """``out`` holds exactly the clean run's outputs, every row marked solved solved, and its
    record the digests of what is there."""
    got, ref = load_outputs(out), load_outputs(runs["plain"])
    for key in OUTPUTS:
        assert np.array_equal(got[key], ref[key]), key
    t = np.load(runs["input"])
    err_mm = np.linalg.norm(iiwa7.fk(torch.from_numpy(got["q"])).numpy() - t, axis=1) * 1e3
    assert np.all(err_mm[got["success"]] < 1.0), "rows marked solved miss their target"
    record = json.loads((out / "batch.json").read_text())
    assert record["complete"] is True
    for key in OUTPUTS:
        assert record["outputs"][key]["sha256"] == file_sha256(out / f"{key}.npy"), key
    assert record["summary_sha256"] == file_sha256(out / "summary.json")


# ------------------------------------------------------------------------------ the damages
def _write(name: str, data: bytes | str) -> Callable[[Path], None]:
    def damage(out: Path) -> None:
        target = out / name
        if isinstance(data, bytes):
            target.write_bytes(data)
        else:
            target.write_text(data)

    return damage


def _edit_record(**fields) -> Callable[[Path], None]:
    def damage(out: Path) -> None:
        record = json.loads((out / "batch.json").read_text())
        for key, value in fields.items():
            if value is None:
                record.pop(key, None)
            else:
                record[key] = value
        (out / "batch.json").write_text(json.dumps(record))

    return damage


def _edit_output(key: str, edit: Callable[[np.ndarray], None]) -> Callable[[Path], None]:
    def damage(out: Path) -> None:
        a = np.load(out / f"{key}.npy")
        edit(a)
        np.save(out / f"{key}.npy", a)

    return damage


def _set(index, value) -> Callable[[np.ndarray], None]:
    def edit(a: np.ndarray) -> None:
        a[index] = value

    return edit


def _rm(name: str) -> Callable[[Path], None]:
    return lambda out: (out / name).unlink()


def _append(name: str) -> Callable[[Path], None]:
    def damage(out: Path) -> None:
        with (out / name).open("ab") as f:
            f.write(b"\0" * 64)

    return damage


def _edit_chunk(index: int, **new: Callable[[np.ndarray], np.ndarray]) -> Callable[[Path], None]:
    """Chunk ``index`` rewritten with some arrays replaced, its proof of place kept."""

    def damage(out: Path) -> None:
        with np.load(chunk_file(out, index)) as z:
            arrays = {k: z[k] for k in z.files}
        arrays.update({k: f(arrays[k]) for k, f in new.items()})
        with chunk_file(out, index).open("wb") as f:
            np.savez(f, **arrays)

    return damage


def _nan_like(a: np.ndarray) -> np.ndarray:
    return np.full_like(a, np.nan)


def _record_what_is_there(out: Path) -> None:
    """A careful tamperer: batch.json's digests recomputed for the altered outputs (only the
    FK re-check of the rows marked solved can tell)."""
    record = json.loads((out / "batch.json").read_text())
    arrays = load_outputs(out)
    size = record["chunk_size"]
    digests = []
    for i in range(record["n_chunks"]):
        h = hashlib.sha256()
        for key in OUTPUTS:
            h.update(np.ascontiguousarray(arrays[key][i * size : (i + 1) * size]).tobytes())
        digests.append(h.hexdigest())
    record["chunk_sha256"] = digests
    for key in OUTPUTS:
        record["outputs"][key]["sha256"] = file_sha256(out / f"{key}.npy")
    (out / "batch.json").write_text(json.dumps(record))


def _all_solved_and_recorded(out: Path) -> None:
    np.save(out / "success.npy", np.ones(900, dtype=bool))
    _record_what_is_there(out)


def _garbage_record_beside_chunks(out: Path) -> None:
    (out / "batch.json").write_bytes(b"\x00garbage")
    (out / "notes.txt").write_text("not the stage's")
    (out / "chunks" / "mine.txt").write_text("not the stage's either")


def _empty_chunks_no_record(out: Path) -> None:
    """What the old overwrite left behind: only an empty chunks/."""
    for p in out.iterdir():
        if p.is_file():
            p.unlink()
    for p in (out / "chunks").iterdir():
        p.unlink()


def _clean_rm_record(out: Path) -> None:
    """A hand-deleted batch.json beside chunk files and outputs."""
    (out / "batch.json").unlink()


# (id, base run, damage, extra overrides, expected: ValueError or "repaired", fragment,
#  chunks needing no solve on the repair)
STATES = [
    # batch.json that is not a record: one line naming the file and the field
    ("record_list", "plain", _write("batch.json", "[1, 2]"), [], ValueError,
     r"batch\.json' is not a valid ikml\.batch record: it holds a JSON list", None),
    ("record_string", "plain", _write("batch.json", '"done"'), [], ValueError,
     r"batch\.json' is not a valid .*: it holds a JSON str, not an object", None),
    ("record_not_json", "kept", _write("batch.json", b"\xff\xfe{"), [], ValueError,
     r"batch\.json' is not a valid .*: not JSON", None),
    ("record_truncated", "plain", _write("batch.json", '{"chunk_size": 3'), [], ValueError,
     r"batch\.json' is not a valid .*: not JSON", None),
    ("record_chunk_size_text", "plain", _edit_record(chunk_size="abc"), [], ValueError,
     r"field 'chunk_size' must be an integer >= 1, got 'abc'", None),
    ("record_seed_bool", "plain", _edit_record(seed=True), [], ValueError,
     r"field 'seed' must be an integer, got True", None),
    ("record_complete_text", "plain", _edit_record(complete="yes"), [], ValueError,
     r"field 'complete' must be true or false", None),
    ("record_tol_nan", "plain", _write("batch.json", '{"tol_mm": NaN}'), [], ValueError,
     r"field 'tol_mm' must be a finite number", None),
    ("record_outputs_list", "plain", _edit_record(outputs=[1]), [], ValueError,
     r"field 'outputs' must be an object", None),
    ("record_digest_short", "plain", _edit_record(chunk_sha256=["ab"]), [], ValueError,
     r"field 'chunk_sha256' must be a list of SHA-256 hex digests", None),
    ("record_method_list", "killed", _edit_record(method=[]), [], ValueError,
     r"field 'method' must be an object", None),
    ("record_removed", "kept", _clean_rm_record, [], ValueError,
     r"holds \[.*'chunks'\] but no batch\.json: not an ikml\.batch output", None),
    # a finished run's outputs, missing or altered: re-checked and repaired
    ("q_removed", "plain", _rm("q.npy"), [], "repaired", "q.npy is missing", 0),
    ("q_removed_chunks_kept", "kept", _rm("q.npy"), ["batch.keep_chunks=true"], "repaired",
     "q.npy is missing", 3),
    ("q_zeroed", "plain", _edit_output("q", _set(slice(None), 0.0)), [], "repaired",
     "chunk 0 is not what was assembled", 0),
    ("q_rows_of_one_chunk_zeroed", "plain", _edit_output("q", _set(slice(300, 310), 0.0)), [],
     "repaired", "chunk 1 is not what was assembled", 2),
    ("success_all_true", "plain", _edit_output("success", _set(slice(None), True)), [],
     "repaired", "is not what was assembled", 0),
    ("success_all_true_digests_redone", "plain", _all_solved_and_recorded, [], "repaired",
     "marks row 0 solved, but its q misses", 0),
    ("iterations_one_row", "plain", _edit_output("iterations", _set(700, 1)), [], "repaired",
     "chunk 2 is not what was assembled", 2),
    ("err_mm_appended", "plain", _append("err_mm.npy"), [], "repaired",
     r"err_mm\.npy is \d+ bytes, not \d+", 0),
    ("q_wrong_dtype", "plain", lambda d: np.save(d / "q.npy", np.zeros((900, 7), np.float32)),
     [], "repaired", r"q\.npy holds \(900, 7\) float32, not \(900, 7\) float64", 0),
    ("q_is_a_folder", "plain", lambda d: (_rm("q.npy")(d), (d / "q.npy").mkdir()), [],
     ValueError, r"q\.npy' is a directory where ikml\.batch writes its output", None),
    ("summary_removed", "plain", _rm("summary.json"), [], "repaired",
     "summary.json is missing or altered", 3),
    ("summary_altered", "plain", _write("summary.json", '{"n_targets": 1}'), [], "repaired",
     "summary.json is missing or altered", 3),
    ("record_of_an_older_version", "plain",
     _edit_record(outputs=None, chunk_sha256=None, chunk_time_s=None, summary_sha256=None),
     [], "repaired", "batch.json records no digests of the outputs", 0),
    # chunk files with a non-finite q: solved again, never assembled
    ("chunk_nan_q_and_err", "killed", _edit_chunk(1, q=_nan_like, err_mm=_nan_like,
     success=np.zeros_like), [], "repaired", "holds a non-finite q in row 0", 2),
    ("chunk_inf_q_failed_row", "killed",
     _edit_chunk(2, q=lambda q: np.where(np.arange(300)[:, None] == 0, np.inf, q)), [],
     "repaired", "holds a non-finite q in row 0", 2),
    ("chunk_negative_iterations", "killed", _edit_chunk(0, iterations=lambda a: a - 10**6),
     [], "repaired", "iterations for row 0", 2),
    ("chunk_nan_time", "killed", _edit_chunk(0, time_s=_nan_like), [], "repaired",
     "reports a solve time of nan s", 2),
    # batch.overwrite=true starts over whatever the folder holds
    ("overwrite_kept_chunks", "kept", lambda d: None, ["batch.overwrite=true"], "repaired",
     None, 0),
    ("overwrite_killed", "killed", lambda d: None, ["batch.overwrite=true"], "repaired", None, 0),
    ("overwrite_garbage_record", "kept", _garbage_record_beside_chunks,
     ["batch.overwrite=true"], "repaired", None, 0),
    ("overwrite_record_removed", "kept", _clean_rm_record, ["batch.overwrite=true"],
     "repaired", None, 0),
    ("empty_chunks_folder_left_by_old_overwrite", "kept", _empty_chunks_no_record, [],
     "repaired", None, 0),
]  # fmt: skip


@pytest.mark.parametrize(
    ("base", "damage", "extra", "expect", "fragment", "resumed"),
    [pytest.param(*row[1:], id=row[0]) for row in STATES],
)
def test_a_corrupted_output_folder(
    tmp_path, runs, iiwa7, caplog, base, damage, extra, expect, fragment, resumed
):
    out = copy_of(runs, base, tmp_path / "o")
    damage(out)
    if expect is ValueError:
        with pytest.raises(ValueError, match=fragment) as exc:
            rerun(runs, out, *extra)
        assert "\n" not in str(exc.value)
        return
    with caplog.at_level(logging.INFO, logger="ikml.batch"):
        summary = rerun(runs, out, *extra)
    if fragment is not None:
        assert re.search(fragment, caplog.text), caplog.text[-2000:]
    assert summary["chunks_resumed"] == resumed
    assert summary["n_success"] == np.load(runs["plain"] / "success.npy").sum()
    assert_clean(runs, out, iiwa7)
    # repaired for good: the next rerun finds the outputs intact and solves nothing
    again = rerun(runs, out, *[e for e in extra if "overwrite" not in e])
    assert again["time_s"] == 0.0 and again["chunks_resumed"] == 3
    if "batch.keep_chunks=true" not in extra:
        assert not any(out.glob("chunks/*.npz"))


def test_a_repair_from_kept_chunks_reads_them_and_writes_none(tmp_path, runs, iiwa7):
    out = copy_of(runs, "kept", tmp_path / "o")
    (out / "q.npy").unlink()
    before = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.npz")}
    summary = rerun(runs, out, "batch.keep_chunks=true")
    assert summary["chunks_resumed"] == 3
    assert {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.npz")} == before
    assert_clean(runs, out, iiwa7)


def test_overwrite_removes_only_the_stage_s_own_files(tmp_path, runs):
    out = copy_of(runs, "kept", tmp_path / "o")
    _garbage_record_beside_chunks(out)
    (out / ".q.npy.abcdef-1.x.tmp").write_bytes(b"a killed writer's")
    (out / "chunks" / ".00000001.npz.abcdef-1.y.tmp").write_bytes(b"a killed writer's")
    rerun(runs, out, "batch.overwrite=true")
    assert (out / "notes.txt").read_text() == "not the stage's"
    assert [p.name for p in (out / "chunks").iterdir()] == ["mine.txt"]
    assert not list(out.glob(".*.tmp"))


def test_overwrite_never_follows_a_linked_chunks_folder(tmp_path, runs):
    out = copy_of(runs, "plain", tmp_path / "o")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "00000000.npz").write_bytes(b"someone's file")
    (out / "chunks").symlink_to(elsewhere, target_is_directory=True)
    rerun(runs, out, "batch.overwrite=true")
    assert (elsewhere / "00000000.npz").read_bytes() == b"someone's file"


def test_every_output_s_sha256_is_recorded(runs):
    record = json.loads((runs["plain"] / "batch.json").read_text())
    for key in OUTPUTS:
        entry = record["outputs"][key]
        assert entry["sha256"] == file_sha256(runs["plain"] / f"{key}.npy")
        a = np.load(runs["plain"] / f"{key}.npy", mmap_mode="r")
        assert entry["shape"] == list(a.shape) and np.dtype(entry["dtype"]) == a.dtype
    assert len(record["chunk_sha256"]) == len(record["chunk_time_s"]) == 3


def test_the_command_line_repairs_a_removed_q(tmp_path, runs):
    import subprocess
    import sys

    out = copy_of(runs, "plain", tmp_path / "o")
    (out / "q.npy").unlink()
    proc = subprocess.run(
        [sys.executable, "-m", "ikml.batch", f"batch.input={runs['input']}",
         f"batch.output={out}", *COMMON, "torch_threads=1"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "0 of 3 chunks resumed" in proc.stdout
    assert np.array_equal(np.load(out / "q.npy"), np.load(runs["plain"] / "q.npy"))


def test_a_solver_s_non_finite_q_is_refused_before_it_is_written(tmp_path, runs, monkeypatch):
    from ikml.batch.solve import ChunkSolver

    solve = ChunkSolver.solve

    def nan_q(self, index, targets):
        i, arrays = solve(self, index, targets)
        arrays["q"][5] = np.nan
        return i, arrays

    monkeypatch.setattr(ChunkSolver, "solve", nan_q)
    with pytest.raises(ValueError, match=r"'lm' returned a non-finite q for row 5 of chunk 0"):
        rerun(runs, tmp_path / "o")
    assert not any((tmp_path / "o").glob("chunks/*.npz"))


def test_pose_outputs_are_re_checked_too(tmp_path, iiwa7):
    q = iiwa7.sample_q(40, torch.Generator().manual_seed(0))
    np.save(tmp_path / "p.npy", iiwa7.fk_pose(q).numpy())
    out = tmp_path / "o"
    overrides = [f"batch.input={tmp_path / 'p.npy'}", f"batch.output={out}", "batch.chunk_size=16"]
    run_batch(cfg_for(*overrides))
    rot = np.load(out / "rot_err_deg.npy")
    assert run_batch(cfg_for(*overrides))["time_s"] == 0.0  # intact: nothing solved
    np.save(out / "rot_err_deg.npy", np.zeros_like(rot))
    summary = run_batch(cfg_for(*overrides))
    assert summary["chunks_resumed"] == 0
    assert np.array_equal(np.load(out / "rot_err_deg.npy"), rot)

"""The batch stage: chunked, resumable solving of a file of targets (or a sampler's), locally
and on Ray, with results in input order."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from ikml import batch as batch_mod
from ikml.batch import ChunkSolver, ChunkSpec, chunk_seed, format_summary, run_batch
from ikml.extras import MissingExtra
from ikml.registry import conf_dir
from ikml.targets import sample_reachable, sample_sphere

OUTPUTS = ("q", "err_mm", "success", "iterations")


pytestmark = pytest.mark.usefixtures("one_thread")


def cfg_for(*overrides: str):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        return compose("batch", overrides=["batch.progress=false", *overrides])


@pytest.fixture(scope="module")
def targets(iiwa7) -> np.ndarray:
    """2,500 targets: reachable ones, with every tenth row moved 2 m away, out of reach."""
    t, _ = sample_reachable(iiwa7, 2500, torch.Generator().manual_seed(3))
    t = t.numpy().copy()
    t[::10] += np.array([2.0, 0.0, 0.0])
    return t


def load_outputs(out: Path) -> dict[str, np.ndarray]:
    return {k: np.load(out / f"{k}.npy", allow_pickle=False) for k in OUTPUTS}


def test_npy_batch_is_in_input_order_and_equals_chunk_solves(tmp_path, targets, iiwa7):
    path = tmp_path / "t.npy"
    np.save(path, targets)
    out = tmp_path / "out"
    summary = run_batch(
        cfg_for(f"batch.input={path}", f"batch.output={out}", "solver=lm", "batch.chunk_size=1000")
    )
    res = load_outputs(out)
    assert res["q"].shape == (2500, 7) and res["q"].dtype == np.float64
    assert res["err_mm"].shape == (2500,) and res["success"].dtype == bool
    assert res["iterations"].dtype == np.int64
    # every row's q solves that row's target: the order is the input order
    fk = iiwa7.fk(torch.from_numpy(res["q"])).numpy()
    err_mm = np.linalg.norm(fk - targets, axis=1) * 1e3
    np.testing.assert_allclose(res["err_mm"], err_mm, rtol=1e-9, atol=1e-9)
    inside = iiwa7.within_limits(torch.from_numpy(res["q"])).numpy()
    assert np.array_equal(res["success"], (err_mm < 1.0) & inside)
    assert res["success"][1::10].mean() > 0.99 and not res["success"][::10].any()
    # each chunk is exactly what one solve of those rows with the chunk's generator gives
    cfg = cfg_for("solver=lm")
    spec = ChunkSpec(
        robot=OmegaConf.to_container(cfg.robot, resolve=True),
        method=OmegaConf.to_container(cfg.solver, resolve=True),
        tol_mm=1.0,
        rot_tol_deg=1.0,
        seed=0,
        device="cpu",
    )
    worker = ChunkSolver(spec)
    _, chunk2 = worker.solve(2, targets[2000:2500])
    assert np.array_equal(chunk2["q"], res["q"][2000:2500])
    assert np.array_equal(chunk2["iterations"], res["iterations"][2000:2500])
    assert summary["n_targets"] == 2500 and summary["n_chunks"] == 3
    assert summary["success_rate"] == pytest.approx(res["success"].mean())
    assert summary["err_mm_max"] == pytest.approx(res["err_mm"].max())
    assert summary["err_mm_p50"] == pytest.approx(np.median(res["err_mm"]), rel=0.01)
    assert json.loads((out / "summary.json").read_text())["n_success"] == res["success"].sum()
    assert not (out / "chunks").exists()  # assembled, then removed
    line = format_summary(summary)
    assert "2,500 targets with lm" in line and "success" in line and str(out) in line


COMMON = ["solver=lm", "batch.chunk_size=300", "solver.retries=[]"]


def _same_as_npy(tmp_path, rows: np.ndarray, inputs: dict[str, Path]) -> None:
    """Each input file gives exactly the outputs of the same rows read from a .npy."""
    np.save(tmp_path / "ref.npy", rows)
    run_batch(
        cfg_for(f"batch.input={tmp_path / 'ref.npy'}", f"batch.output={tmp_path / 'ref'}", *COMMON)
    )
    ref = load_outputs(tmp_path / "ref")
    for name, path in inputs.items():
        out = tmp_path / name
        run_batch(cfg_for(f"batch.input={path}", f"batch.output={out}", *COMMON))
        got = load_outputs(out)
        for key in OUTPUTS:
            assert np.array_equal(got[key], ref[key]), (name, key)


def test_csv_and_fortran_npy_give_the_npy_results(tmp_path, targets):
    small = targets[:700]
    np.save(tmp_path / "f.npy", np.asfortranarray(small))
    with (tmp_path / "h.csv").open("w") as f:
        f.write("id,X,y,z\n")
        for i, (x, y, z) in enumerate(small):
            f.write(f"{i},{x:.17g},{y:.17g},{z:.17g}\n")
            if i == 400:
                f.write("\n")  # blank lines are skipped
    np.savetxt(tmp_path / "n.csv", small, delimiter=",", fmt="%.17g")
    _same_as_npy(
        tmp_path,
        small,
        {
            "fortran": tmp_path / "f.npy",
            "csv_header": tmp_path / "h.csv",
            "csv_plain": tmp_path / "n.csv",
        },
    )


def test_parquet_gives_the_npy_results(tmp_path, targets):
    pa = pytest.importorskip("pyarrow", reason=".parquet input needs pip install -e '.[cluster]'")
    import pyarrow.parquet as pq

    small = targets[:700]
    # row groups of 128 rows: chunks of 300 start and end inside them
    table = pa.table(
        {"x_m": small[:, 0], "y_m": small[:, 1], "z_m": small[:, 2], "label": np.arange(700)}
    )
    pq.write_table(table, tmp_path / "p.parquet", row_group_size=128)
    _same_as_npy(tmp_path, small, {"parquet": tmp_path / "p.parquet"})


def test_parquet_without_pyarrow_names_the_extra(tmp_path, monkeypatch):
    def missing(module, extra, what):
        raise MissingExtra(f"{what} needs {module}: pip install 'ikml[{extra}]'")

    monkeypatch.setattr(batch_mod.sources, "require", missing)
    (tmp_path / "t.parquet").write_bytes(b"PAR1")
    with pytest.raises(MissingExtra, match=r"ikml\[cluster\]"):
        run_batch(
            cfg_for(
                f"batch.input={tmp_path / 't.parquet'}",
                f"batch.output={tmp_path / 'o'}",
                "solver=lm",
            )
        )


def test_pose_targets_get_rotation_errors(tmp_path, iiwa7):
    q = iiwa7.sample_q(40, torch.Generator().manual_seed(0))
    poses = iiwa7.fk_pose(q).numpy()
    np.save(tmp_path / "p.npy", poses)
    summary = run_batch(
        cfg_for(
            f"batch.input={tmp_path / 'p.npy'}",
            f"batch.output={tmp_path / 'o'}",
            "solver=lm",
            "batch.chunk_size=16",
        )
    )
    rot = np.load(tmp_path / "o" / "rot_err_deg.npy")
    assert rot.shape == (40,) and summary["success_rate"] > 0.8
    assert np.all(rot[np.load(tmp_path / "o" / "success.npy")] < 1.0)


def test_sampler_targets_are_written_and_reproducible(tmp_path, iiwa7):
    out = tmp_path / "s"
    overrides = [
        "batch.sampler={_target_:ikml.targets.SphereSampler}",
        "batch.n_targets=1200",
        f"batch.output={out}",
        "solver=lm",
        "batch.chunk_size=500",
        "batch.seed=7",
    ]
    first = run_batch(cfg_for(*overrides))
    t = np.load(out / "targets.npy")
    assert t.shape == (1200, 3)
    gen = torch.Generator().manual_seed(chunk_seed(7, 1, stream=1))
    assert np.array_equal(t[500:1000], sample_sphere(iiwa7, 500, gen).numpy())
    q = np.load(out / "q.npy")
    ok = np.load(out / "success.npy")
    err = np.linalg.norm(iiwa7.fk(torch.from_numpy(q)).numpy() - t, axis=1)
    assert ok.mean() > 0.5 and np.all(err[ok] < 1e-3)
    # a finished output is not solved again
    again = run_batch(cfg_for(*overrides))
    assert again["n_success"] == first["n_success"] and again["time_s"] == 0.0
    assert np.array_equal(np.load(out / "q.npy"), q)


@pytest.mark.parametrize(
    ("setup", "overrides", "message"),
    [
        (
            lambda d: np.save(d / "t.npy", np.zeros((5, 4))),
            ["batch.input={d}/t.npy"],
            r"\(N, 3\) positions .* got \(5, 4\)",
        ),
        (
            lambda d: np.save(d / "t.npy", np.array([[0.1, 0.2, 0.3]] * 3 + [[np.nan, 0, 0]])),
            ["batch.input={d}/t.npy"],
            r"non-finite targets in rows \[3\]",
        ),
        (
            lambda d: (d / "t.csv").write_text("a,b,c\n1,2,3\n"),
            ["batch.input={d}/t.csv"],
            r"needs columns x, y, z",
        ),
        (
            lambda d: (d / "t.csv").write_text("1,2\n3,4\n"),
            ["batch.input={d}/t.csv"],
            r"exactly 3 columns",
        ),
        (
            lambda d: (d / "t.csv").write_text("x,y,z\n1,2,3\n1,oops,3\n"),
            ["batch.input={d}/t.csv"],
            r"cannot parse the rows",
        ),
        (
            lambda d: (d / "t.txt").write_text("1,2,3\n"),
            ["batch.input={d}/t.txt"],
            r"unknown file type '.txt'",
        ),
        (lambda d: None, ["batch.input={d}/missing.npy"], r"no such file"),
        (
            lambda d: np.save(d / "t.npy", np.zeros((2, 3))),
            ["batch.input={d}/t.npy", "batch.sampler={{_target_:ikml.targets.SphereSampler}}"],
            r"exactly one of batch.input",
        ),
        (
            lambda d: None,
            ["batch.sampler={{_target_:ikml.targets.SphereSampler}}"],
            r"needs batch.n_targets",
        ),
        (
            lambda d: np.save(d / "t.npy", np.zeros((2, 3))),
            ["batch.input={d}/t.npy", "batch.chunk_size=0"],
            r"batch\.chunk_size must be an integer >= 1, got 0",
        ),
        (
            lambda d: np.save(d / "t.npy", np.zeros((2, 3))),
            ["batch.input={d}/t.npy", "batch.tol_mm=-1"],
            r"batch\.tol_mm must be a positive",
        ),
        (
            lambda d: np.save(d / "t.npy", np.zeros((2, 3))),
            ["batch.input={d}/t.npy", "batch.device=tpu"],
            r"batch\.device must be auto",
        ),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(tmp_path, setup, overrides, message):
    setup(tmp_path)
    cfg = cfg_for(
        *[o.format(d=tmp_path) for o in overrides], f"batch.output={tmp_path / 'o'}", "solver=lm"
    )
    with pytest.raises(ValueError, match=message):
        run_batch(cfg)


def test_a_second_run_into_the_same_output_is_refused_while_the_first_runs(tmp_path, targets):
    from filelock import FileLock

    np.save(tmp_path / "t.npy", targets[:50])
    out = tmp_path / "o"
    out.mkdir()
    with FileLock(str(out / ".batch.lock")):  # what a running ikml.batch holds
        with pytest.raises(ValueError, match=r"being written by another ikml\.batch run"):
            run_batch(
                cfg_for(f"batch.input={tmp_path / 't.npy'}", f"batch.output={out}", "solver=lm")
            )
    assert not (out / "batch.json").exists()


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["solver=nope", "batch.output=o"], "ikml.batch: unknown solver option 'nope'"),
        (["solver=lm"], "ikml.batch: batch.output is required"),
        (
            ["solver=lm", "batch.output=o", "batch.input=t.npy", "batch.chunk_size=x"],
            "ikml.batch: batch.chunk_size must be an integer >= 1, got 'x'",
        ),
        (["solver=lm", "batch.output=o", "engine=spark"], "ikml.batch: unknown engine option"),
    ],
)
def test_a_bad_command_line_is_one_line_before_anything_runs(args, fragment, capsys):
    from ikml import cli

    def main():
        pytest.fail("the stage ran on a bad command line")

    with pytest.raises(SystemExit) as exc:
        cli.run(main, "batch", "batch", batch_mod.validate, argv=args)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0]


def test_output_and_method_are_required(tmp_path):
    np.save(tmp_path / "t.npy", np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"batch\.output is required"):
        run_batch(cfg_for(f"batch.input={tmp_path / 't.npy'}", "solver=lm"))
    with pytest.raises(ValueError, match="pick exactly one method"):
        run_batch(cfg_for(f"batch.input={tmp_path / 't.npy'}", f"batch.output={tmp_path}/o"))


def test_other_settings_in_the_same_output_are_refused(tmp_path, targets):
    np.save(tmp_path / "t.npy", targets[:300])
    base = [f"batch.input={tmp_path / 't.npy'}", f"batch.output={tmp_path / 'o'}", "solver=lm"]
    run_batch(cfg_for(*base, "batch.chunk_size=100"))
    with pytest.raises(ValueError, match=r"chunk_size, n_chunks differ"):
        run_batch(cfg_for(*base, "batch.chunk_size=150"))
    with pytest.raises(ValueError, match=r"method differ"):
        run_batch(cfg_for(*base, "batch.chunk_size=100", "solver.max_iters=3"))
    summary = run_batch(cfg_for(*base, "batch.chunk_size=150", "batch.overwrite=true"))
    assert summary["n_chunks"] == 2 and summary["chunks_resumed"] == 0
    # a directory with someone else's q.npy is not ours to overwrite
    (tmp_path / "theirs").mkdir()
    np.save(tmp_path / "theirs" / "q.npy", np.zeros(3))
    with pytest.raises(ValueError, match=r"not an ikml\.batch output"):
        run_batch(cfg_for(*base[:1], f"batch.output={tmp_path / 'theirs'}", "solver=lm"))


def test_resume_after_kill_9_keeps_every_finished_chunk(tmp_path, iiwa7):
    t, _ = sample_reachable(iiwa7, 24_000, torch.Generator().manual_seed(5))
    np.save(tmp_path / "t.npy", t.numpy())
    out = tmp_path / "killed"
    overrides = [
        f"batch.input={tmp_path / 't.npy'}",
        f"batch.output={out}",
        "solver=lm",
        "batch.chunk_size=500",
        "batch.keep_chunks=true",
        "batch.progress=false",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "ikml.batch", *overrides, "torch_threads=1"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if len(list((out / "chunks").glob("*.npz"))) >= 3:
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the run finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    before = {
        p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (out / "chunks").glob("*.npz")
    }
    assert 3 <= len(before) < 48 and not (out / "q.npy").exists()

    summary = run_batch(cfg_for(*overrides))
    assert summary["chunks_resumed"] == len(before)
    after = {
        p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (out / "chunks").glob("*.npz")
    }
    assert len(after) == 48 and all(after[name] == v for name, v in before.items())
    assert not list((out / "chunks").glob(".*.tmp"))
    # the resumed result is the uninterrupted one
    clean = tmp_path / "clean"
    run_batch(cfg_for(*[o.replace(str(out), str(clean)) for o in overrides]))
    for key in OUTPUTS:
        assert np.array_equal(np.load(out / f"{key}.npy"), np.load(clean / f"{key}.npy")), key


def test_entry_point_prints_the_summary_line(tmp_path, targets):
    np.save(tmp_path / "t.npy", targets[:200])
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "ikml.batch",
            f"batch.input={tmp_path / 't.npy'}",
            f"batch.output={tmp_path / 'o'}",
            "solver=lm",
            "torch_threads=1",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "ikml.batch: 200 targets with lm (local): success" in proc.stdout
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "ikml.batch",
            f"batch.input={tmp_path / 'nope.npy'}",
            f"batch.output={tmp_path / 'o2'}",
            "solver=lm",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode != 0 and "ikml.batch: batch.input: no such file" in bad.stderr
    assert "Traceback" not in bad.stderr


@pytest.mark.slow
def test_ray_engine_on_two_workers_gives_the_local_results(tmp_path, targets):
    pytest.importorskip("ray", reason="engine=ray needs pip install -e '.[cluster]'")
    np.save(tmp_path / "t.npy", targets)
    common = [f"batch.input={tmp_path / 't.npy'}", "solver=lm", "batch.chunk_size=400"]
    run_batch(cfg_for(*common, f"batch.output={tmp_path / 'local'}"))
    summary = run_batch(
        cfg_for(*common, f"batch.output={tmp_path / 'ray'}", "engine=ray", "engine.num_workers=2")
    )
    assert summary["engine"] == "ray" and summary["n_chunks"] == 7
    for key in OUTPUTS:
        assert np.array_equal(
            np.load(tmp_path / "ray" / f"{key}.npy"), np.load(tmp_path / "local" / f"{key}.npy")
        ), key


# ------------------------------------------------------------------ chunks prove their place
TAMPER = ["solver=lm", "solver.retries=[]", "batch.chunk_size=300", "batch.keep_chunks=true"]


@pytest.fixture(scope="module")
def clean(tmp_path_factory, targets) -> tuple[Path, Path]:
    """(input, output) of an untouched run: 900 rows in 3 chunks of 300, chunks kept."""
    root = tmp_path_factory.mktemp("clean")
    np.save(root / "t.npy", targets[:900])
    run_batch(cfg_for(f"batch.input={root / 't.npy'}", f"batch.output={root / 'out'}", *TAMPER))
    return root / "t.npy", root / "out"


def as_if_killed(src: Path, dst: Path) -> Path:
    """A copy of the finished output ``src`` in the state a kill before assembly leaves."""
    import shutil

    shutil.copytree(src, dst)
    record = json.loads((dst / "batch.json").read_text())
    (dst / "batch.json").write_text(json.dumps({**record, "complete": False}))
    for name in (*OUTPUTS, "summary"):
        for p in dst.glob(f"{name}.*"):
            p.unlink()
    return dst


def chunk_file(out: Path, index: int) -> Path:
    return out / "chunks" / f"{index:08d}.npz"


def rerun_matches_clean(path: Path, out: Path, clean_out: Path, iiwa7, resumed: int) -> None:
    """Rerun into ``out``: the outputs are the clean run's, every row marked solved is solved."""
    summary = run_batch(cfg_for(f"batch.input={path}", f"batch.output={out}", *TAMPER))
    got, ref = load_outputs(out), load_outputs(clean_out)
    t = np.load(path)
    err_mm = np.linalg.norm(iiwa7.fk(torch.from_numpy(got["q"])).numpy() - t, axis=1) * 1e3
    assert np.all(err_mm[got["success"]] < 1.0), "rows marked solved miss their target"
    for key in OUTPUTS:
        assert np.array_equal(got[key], ref[key]), key
    assert summary["chunks_resumed"] == resumed


def test_swapped_chunk_files_are_solved_again_not_assembled(tmp_path, clean, iiwa7):
    path, clean_out = clean
    out = as_if_killed(clean_out, tmp_path / "o")
    a, b = chunk_file(out, 1), chunk_file(out, 2)
    a.rename(tmp_path / "swap")
    b.rename(a)
    (tmp_path / "swap").rename(b)
    rerun_matches_clean(path, out, clean_out, iiwa7, resumed=1)


def test_a_chunk_with_zeroed_q_is_never_reported_solved(tmp_path, clean, iiwa7):
    path, clean_out = clean
    out = as_if_killed(clean_out, tmp_path / "o")
    with np.load(chunk_file(out, 1)) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["q"] = np.zeros_like(arrays["q"])
    with chunk_file(out, 1).open("wb") as f:
        np.savez(f, **arrays)
    rerun_matches_clean(path, out, clean_out, iiwa7, resumed=2)


@pytest.mark.parametrize("damage", ["flipped", "truncated", "not_npz"])
def test_a_damaged_chunk_file_is_solved_again(tmp_path, clean, iiwa7, damage):
    path, clean_out = clean
    out = as_if_killed(clean_out, tmp_path / "o")
    f = chunk_file(out, 1)
    data = bytearray(f.read_bytes())
    if damage == "flipped":  # inside the stored arrays: the zip's headers still read
        for k in range(len(data) // 3, len(data) // 3 + 16):
            data[k] ^= 0xFF
    elif damage == "truncated":
        data = data[: len(data) // 2]
    else:
        data = bytearray(b"not a zip file at all\n" * 10)
    f.write_bytes(bytes(data))
    rerun_matches_clean(path, out, clean_out, iiwa7, resumed=2)


def test_a_chunk_of_another_run_is_solved_again(tmp_path, clean, iiwa7):
    path, clean_out = clean
    other = tmp_path / "other"
    run_batch(cfg_for(f"batch.input={path}", f"batch.output={other}", *TAMPER, "batch.seed=1"))
    out = as_if_killed(clean_out, tmp_path / "o")
    chunk_file(out, 1).write_bytes(chunk_file(other, 1).read_bytes())
    rerun_matches_clean(path, out, clean_out, iiwa7, resumed=2)


def test_rows_edited_in_place_are_solved_again(tmp_path, clean, iiwa7):
    """An input rewritten with the same size and mtime: only the rows tell the chunks apart."""
    path, _ = clean
    moved = tmp_path / "t.npy"
    rows = np.load(path)
    rows[300:600] = rows[300:600][::-1]  # chunk 1's rows reversed
    np.save(moved, np.load(path))
    out = tmp_path / "o"
    run_batch(cfg_for(f"batch.input={moved}", f"batch.output={out}", *TAMPER))
    st = moved.stat()
    np.save(moved, rows)
    os.utime(moved, ns=(st.st_atime_ns, st.st_mtime_ns))
    (out / "summary.json").unlink()
    summary = run_batch(cfg_for(f"batch.input={moved}", f"batch.output={out}", *TAMPER))
    got = load_outputs(out)
    err_mm = np.linalg.norm(iiwa7.fk(torch.from_numpy(got["q"])).numpy() - rows, axis=1) * 1e3
    assert np.all(err_mm[got["success"]] < 1.0), "rows marked solved miss their target"
    assert got["success"][300:600].sum() > 200
    assert summary["chunks_resumed"] == 2


@pytest.mark.parametrize("kind", ["npy", "csv"])
def test_a_run_refused_for_bad_input_does_not_block_the_corrected_rerun(tmp_path, targets, kind):
    rows = targets[:200].copy()
    path = tmp_path / f"t.{kind}"
    bad = rows.copy()
    bad[150] = np.nan
    if kind == "npy":
        np.save(path, bad)
    else:
        np.savetxt(path, bad, delimiter=",", fmt="%.17g")
        path.write_text(path.read_text().replace("nan", "oops"))
    overrides = [f"batch.input={path}", f"batch.output={tmp_path / 'o'}", *COMMON]
    with pytest.raises(ValueError, match=r"non-finite targets in rows \[150\]|cannot parse"):
        run_batch(cfg_for(*overrides))
    time.sleep(0.01)  # the corrected file's mtime differs
    if kind == "npy":
        np.save(path, rows)
    else:
        np.savetxt(path, rows, delimiter=",", fmt="%.17g")
    summary = run_batch(cfg_for(*overrides))
    assert summary["n_targets"] == 200 and summary["chunks_resumed"] == 0


def _zero_q(out_dir, index: int) -> None:
    """Overwrite chunk ``index``'s q with zeros, its other arrays (and proof) kept."""
    with np.load(chunk_file(out_dir, index)) as z:
        old = {k: z[k] for k in z.files}
    with chunk_file(out_dir, index).open("wb") as f:
        np.savez(f, **{**old, "q": np.zeros_like(old["q"])})


def test_a_chunk_changed_during_the_run_is_caught_on_assembly(tmp_path, clean, iiwa7, monkeypatch):
    """Chunk 1 proves its place on resume, then its q is zeroed while chunk 2 is solved: the
    check on assembly solves it again."""
    from ikml.batch import store

    path, clean_out = clean
    out = as_if_killed(clean_out, tmp_path / "o")
    chunk_file(out, 2).unlink()
    write = store.write_chunk

    def write_then_tamper(out_dir, index, arrays, *proof):
        write(out_dir, index, arrays, *proof)
        if index == 2:
            _zero_q(out_dir, 1)

    monkeypatch.setattr(store, "write_chunk", write_then_tamper)
    rerun_matches_clean(path, out, clean_out, iiwa7, resumed=1)


def test_a_chunk_failing_its_check_right_after_being_solved_stops_the_run(
    tmp_path, clean, monkeypatch
):
    """Chunk 0 of this run is zeroed on disk while chunk 2 is solved: solving it once more
    would not help against whoever writes there, so the run stops instead of looping."""
    from ikml.batch import store

    path, _ = clean
    write = store.write_chunk

    def write_then_zero_chunk_0(out_dir, index, arrays, *proof):
        write(out_dir, index, arrays, *proof)
        if index == 2:
            _zero_q(out_dir, 0)

    monkeypatch.setattr(store, "write_chunk", write_then_zero_chunk_0)
    out = tmp_path / "o"
    with pytest.raises(ValueError, match=r"chunk 0 .* fails its check right after this run"):
        run_batch(cfg_for(f"batch.input={path}", f"batch.output={out}", *TAMPER))
    assert not (out / "q.npy").exists() and not (out / "summary.json").exists()


def test_the_record_of_a_run_that_finished_no_chunk_is_replaced(tmp_path, targets):
    """A run killed before its first chunk (or one an older version refused late) leaves only
    its record: a run with other settings replaces it; once a chunk exists it is refused."""
    np.save(tmp_path / "t.npy", targets[:100])
    out = tmp_path / "o"
    out.mkdir()
    record = {"format_version": 2, "input": {"kind": "npy", "path": "/elsewhere.npy"}}
    (out / "batch.json").write_text(json.dumps({**record, "complete": False}))
    overrides = [f"batch.input={tmp_path / 't.npy'}", f"batch.output={out}", *COMMON]
    assert run_batch(cfg_for(*overrides))["n_targets"] == 100
    assert json.loads((out / "batch.json").read_text())["input"]["path"] == str(tmp_path / "t.npy")
    (out / "chunks").mkdir()
    (out / "chunks" / "00000000.npz").write_bytes(b"a chunk of that run")
    (out / "batch.json").write_text(json.dumps({**record, "complete": False}))
    with pytest.raises(ValueError, match=r"holds a run with other settings \(.*input.*differ"):
        run_batch(cfg_for(*overrides))

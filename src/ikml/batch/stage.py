"""The batch stage: validate the options, open the source, resume or start the run in the
output folder, solve the missing chunks on the engine, assemble, summarise."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

import ikml.batch.record as record
import ikml.batch.store as store
from ikml.batch.assemble import StaleChunks, assemble
from ikml.batch.engines import Task
from ikml.batch.solve import ChunkSpec, resolve_device
from ikml.batch.sources import TargetSource, check_finite, chunk_bounds, open_source
from ikml.batch.verify import OutputRows, check_outputs, read_summary
from ikml.cli import failures, stage_options
from ikml.config import build, get_float, get_int
from ikml.extras import MissingExtra
from ikml.files import file_sha256, write_json_atomic
from ikml.method import pick_method
from ikml.registry import conf_dir

__all__ = ["format_summary", "main", "run_batch", "validate"]

log = logging.getLogger(__name__)


def _to_container(node: DictConfig) -> dict:
    return OmegaConf.to_container(node, resolve=True)  # type: ignore[return-value]


def validate(cfg: DictConfig) -> None:
    """Every batch option this stage reads, checked before anything runs (ValueError names it)."""
    bcfg = stage_options(cfg, "batch", flags=("overwrite", "keep_chunks", "progress"))
    if bcfg.get("output") is None:
        raise ValueError(
            "batch.output is required: python -m ikml.batch batch.input=targets.npy "
            "batch.output=DIR solver=lm"
        )
    if (bcfg.get("input") is None) == (bcfg.get("sampler") is None):
        raise ValueError(
            "give exactly one of batch.input=<file.npy|.csv|.parquet> or "
            "'batch.sampler={_target_:ikml.targets.ReachableSampler}' batch.n_targets=N"
        )
    if bcfg.get("sampler") is not None:
        if bcfg.get("n_targets") is None:
            raise ValueError("a sampler needs batch.n_targets=N")
        get_int(cfg, "batch.n_targets", 1)
    get_int(cfg, "batch.chunk_size", 1)
    get_int(cfg, "batch.seed", 0)
    get_float(cfg, "batch.tol_mm", positive=True)
    get_float(cfg, "batch.rot_tol_deg", positive=True)
    resolve_device(str(bcfg.device))
    if cfg.get("torch_threads") is not None:
        get_int(cfg, "torch_threads", 1)


def run_batch(cfg: DictConfig) -> dict[str, Any]:
    """Solve every chunk not yet finished in ``cfg.batch.output``, assemble, summarise.

    Returns:
        The summary (also written to DIR/summary.json): ``n_targets``, ``success_rate``,
        ``err_mm_p50``/``p95``/``max``, ``iterations_mean``, ``n_chunks``, ``chunks_resumed``,
        ``time_s`` (this run's wall time), ``targets_per_s`` (rows solved by this run per
        second), ``engine``, ``method``, ``output``.
    """
    from filelock import FileLock, Timeout

    validate(cfg)
    bcfg = cfg.batch
    out = Path(str(bcfg.output)).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise ValueError(f"batch.output {str(out)!r} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    # one run per output: a second one would interleave chunks and assemble half-written files
    lock = FileLock(str(out / ".batch.lock"), timeout=1.0)
    try:
        lock.acquire()
    except Timeout:
        raise ValueError(
            f"batch.output {str(out)!r} is being written by another ikml.batch run"
        ) from None
    try:
        return _run_batch(cfg, out)
    finally:
        lock.release()


def _run_batch(cfg: DictConfig, out: Path) -> dict[str, Any]:
    from ikml.robot import load_robot

    bcfg = cfg.batch
    # checkpoint paths must mean the same on every worker: make the root absolute first
    OmegaConf.update(cfg, "paths.root_dir", str(Path(str(cfg.paths.root_dir)).resolve()))
    group, node = pick_method(cfg, "batch")
    robot_cfg = _to_container(cfg.robot)
    robot = load_robot(robot_cfg)
    source, sampled = open_source(bcfg, robot)
    chunk_size = source.chunk_size
    n_chunks = math.ceil(source.n_rows / chunk_size)
    method_cfg = _to_container(node)
    manifest = {
        "format_version": store.FORMAT_VERSION,
        "input": source.fingerprint,
        "row_shape": list(source.row_shape),
        "robot": robot.name,
        "robot_hash": robot.hash,
        "method": method_cfg,
        "chunk_size": chunk_size,
        "n_chunks": n_chunks,
        "seed": int(bcfg.seed),
        "tol_mm": float(bcfg.tol_mm),
        "rot_tol_deg": float(bcfg.rot_tol_deg),
    }
    engine = build(cfg.engine, "engine")
    method_name = str(method_cfg.get("name", group))
    finished_run = record.check_record(out, manifest, bool(bcfg.overwrite))
    settings_sha256 = store.settings_digest(manifest)
    check = store.ChunkCheck(
        robot, settings_sha256, bcfg.tol_mm, bcfg.rot_tol_deg, source.row_shape, sampled
    )
    about = {"engine": engine.name, "method": method_name, "robot": robot.name}
    kept: OutputRows | None = None  # the finished run's rows that passed their re-check
    redo: list[int] | None = None  # the chunks whose rows there did not
    if finished_run is not None:
        verdict = check_outputs(out, source, n_chunks, check, finished_run)
        if verdict.intact and verdict.stats is not None:
            return _complete(out, manifest, finished_run, verdict.stats, about, n_chunks)
        shown = "; ".join(verdict.problems[:3]) + ("; ..." if len(verdict.problems) > 3 else "")
        log.warning(
            "%s: the finished run's outputs fail their re-check (%s): chunks %s are "
            "taken from chunk files or solved again",
            out,
            shown,
            verdict.bad,
        )
        kept, redo = verdict.rows, verdict.bad

    done = store.finished(out, n_chunks, check, source.chunk, indices=redo)
    resumed = len(done) + (0 if kept is None else len(kept.good))
    if resumed:
        log.info("resuming %s: %d of %d chunks already finished", out, resumed, n_chunks)
    else:
        check_finite(source, n_chunks)
    if kept is None:
        # the record only once the input has been read through: a refused input leaves none
        # behind; a repair keeps the finished run's record (and with it the digests its kept
        # rows are re-checked against) until the outputs are replaced
        record.write_record(out, manifest, complete=False)
    spec = ChunkSpec(
        robot=robot_cfg,
        method=method_cfg,
        tol_mm=float(bcfg.tol_mm),
        rot_tol_deg=float(bcfg.rot_tol_deg),
        seed=int(bcfg.seed),
        device=str(bcfg.device),
        torch_threads=cfg.get("torch_threads"),
    )
    label = f"batch {method_name} ({engine.name})" if bool(bcfg.progress) else None
    solve = _ChunkRun(out, source, sampled, engine, spec, check, label)
    start = time.perf_counter()
    todo = [i for i in range(n_chunks) if i not in done and not (kept is not None and kept.has(i))]
    solve(todo)
    solved = set(todo)
    while True:
        try:
            assembled = assemble(out, source, n_chunks, check, kept)
            break
        except StaleChunks as exc:
            ours = [i for i in exc.indices if i in solved]
            if ours:  # never loop: a chunk this run wrote must hold
                raise ValueError(
                    f"chunk {ours[0]} in {str(out)!r} fails its check right after this run "
                    "solved it; is another process writing there?"
                ) from None
            solve(exc.indices)
            solved.update(exc.indices)
    elapsed = time.perf_counter() - start

    summary = {
        **assembled.stats,
        "n_chunks": n_chunks,
        "chunk_size": chunk_size,
        "chunks_resumed": n_chunks - len(solved),
        "time_s": elapsed,
        "targets_per_s": solve.rows_solved / elapsed if elapsed > 0 else 0.0,
        **about,
        "output": str(out),
    }
    _write_summary(out, manifest, summary, assembled.record)
    if not bool(bcfg.keep_chunks):
        for i in range(n_chunks):
            store.chunk_path(out, i).unlink(missing_ok=True)
        try:
            (out / "chunks").rmdir()
        except OSError:
            pass
    return summary


def _write_summary(
    out: Path, manifest: dict, summary: dict[str, Any], outputs: dict[str, Any]
) -> None:
    """summary.json, then the finished run's record with the digests of both."""
    write_json_atomic(out / "summary.json", summary)
    digests = {**outputs, "summary_sha256": file_sha256(out / "summary.json")}
    record.write_record(out, manifest, complete=True, outputs=digests)


def _complete(
    out: Path,
    manifest: dict,
    finished_run: dict[str, Any],
    stats: dict[str, Any],
    about: dict[str, Any],
    n_chunks: int,
) -> dict[str, Any]:
    """The summary of a finished run whose outputs passed their re-check; summary.json is
    written again from the outputs when it is missing or not the one recorded."""
    summary = read_summary(out, finished_run)
    if summary is None:
        log.warning("%s: summary.json is missing or altered; written again from the outputs", out)
        summary = {
            **stats,
            "n_chunks": n_chunks,
            "chunk_size": manifest["chunk_size"],
            "chunks_resumed": n_chunks,
            "time_s": 0.0,
            "targets_per_s": 0.0,
            **about,
            "output": str(out),
        }
        outputs = {k: finished_run[k] for k in ("outputs", "chunk_sha256", "chunk_time_s")}
        _write_summary(out, manifest, summary, outputs)
    log.info("%s is already complete; nothing to do", out)
    return {**summary, "chunks_resumed": n_chunks, "time_s": 0.0, "targets_per_s": 0.0}


class _ChunkRun:
    """Solves chunks of one run on its engine and writes them with their proof of place;
    ``rows_solved`` counts the rows over all calls."""

    def __init__(
        self,
        out: Path,
        source: TargetSource,
        sampled: bool,
        engine: Any,
        spec: ChunkSpec,
        check: store.ChunkCheck,
        progress: str | None,
    ) -> None:
        self.out, self.source, self.sampled = out, source, sampled
        self.engine, self.spec, self.check = engine, spec, check
        self.progress = progress  # the progress bar's label; None: no bar
        self.rows_solved = 0

    def rows(self, index: int) -> int:
        start, stop = chunk_bounds(index, self.source.chunk_size, self.source.n_rows)
        return stop - start

    def _write(self, index: int, arrays: dict[str, np.ndarray], rows_sha256: str) -> None:
        store.write_chunk(self.out, index, arrays, rows_sha256, self.check.settings_sha256)
        self.check.note(self.out, index)

    def __call__(self, indices: list[int]) -> None:
        from tqdm.auto import tqdm

        if not indices:
            return
        digests: dict[int, str] = {}
        in_flight: dict[int, np.ndarray] = {}  # a sampler's targets, kept to be written out

        def tasks() -> Iterator[Task]:
            for i in indices:
                chunk = self.source.chunk(i)
                digests[i] = store.rows_digest(chunk)
                if self.sampled:
                    in_flight[i] = chunk
                yield i, chunk

        solved = success = 0
        # chunk files are written by one thread while the next chunk is solved (the kernels
        # release the GIL); at most two writes wait, so memory stays at a few chunks
        writes: list[Future] = []
        with (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="ikml-batch-writer") as pool,
            tqdm(
                total=self.source.n_rows,
                initial=self.source.n_rows - sum(self.rows(i) for i in indices),
                unit="target",
                unit_scale=True,
                desc=self.progress,
                disable=self.progress is None,
            ) as bar,
        ):
            for index, arrays in self.engine.map(self.spec, tasks()):
                _check_solved(index, arrays, self.spec)
                if self.sampled:
                    arrays = {**arrays, "targets": in_flight.pop(index)}
                writes.append(pool.submit(self._write, index, arrays, digests.pop(index)))
                while len(writes) > 2:
                    writes.pop(0).result()
                solved += self.rows(index)
                success += int(arrays["success"].sum())
                bar.update(self.rows(index))
                bar.set_postfix(success=f"{success / max(solved, 1):.4f}")
            for write in writes:
                write.result()
        self.rows_solved += solved


def _check_solved(index: int, arrays: dict[str, np.ndarray], spec: ChunkSpec) -> None:
    """Refuse a solver's non-finite q before it is written: the chunk check would reject the
    file as corrupt, and solving it again would give the same."""
    finite = np.isfinite(arrays["q"]).all(axis=1)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise ValueError(
            f"method {spec.method.get('name', spec.method.get('_target_'))!r} returned a "
            f"non-finite q for row {row} of chunk {index}; a damaged checkpoint? (a failed "
            "row must keep a finite best-effort q)"
        )


def format_summary(summary: dict[str, Any]) -> str:
    """The one summary line the stage prints."""
    return (
        f"ikml.batch: {summary['n_targets']:,} targets with {summary['method']} "
        f"({summary['engine']}): success {100 * summary['success_rate']:.3f} %, "
        f"err_mm p50 {summary['err_mm_p50']:.3g} p95 {summary['err_mm_p95']:.3g} "
        f"max {summary['err_mm_max']:.3g}, {summary['iterations_mean']:.2f} iterations; "
        f"{summary['time_s']:.1f} s ({summary['targets_per_s']:,.0f} targets/s), "
        f"{summary['chunks_resumed']} of {summary['n_chunks']} chunks resumed "
        f"-> {summary['output']}"
    )


@hydra.main(config_path=str(conf_dir()), config_name="batch", version_base="1.3")
def main(cfg: DictConfig) -> float:
    with failures("batch", cfg):  # bad input or config: one line, no traceback
        try:
            summary = run_batch(cfg)
        except MissingExtra as exc:
            raise ValueError(str(exc)) from None
    print(format_summary(summary))
    return float(summary["success_rate"])

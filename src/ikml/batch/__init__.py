"""`python -m ikml.batch`: solve a large set of targets in resumable chunks, locally or on Ray.

Examples:
    python -m ikml.batch batch.input=targets.npy batch.output=out/ solver=lm
    python -m ikml.batch batch.input=targets.csv batch.output=out/ hybrid=dtnr engine=ray
    python -m ikml.batch 'batch.sampler={_target_:ikml.targets.ReachableSampler}' \\
        batch.n_targets=1000000 batch.output=out/ solver=lm

Input: a ``.npy`` of (N, 3) positions [m] or (N, 4, 4) poses, a ``.csv`` or ``.parquet`` with
columns ``x, y, z`` [m] (a CSV without a header: exactly three columns), or a sampler from
`ikml.targets` with ``batch.n_targets``. Rows are split into chunks of ``batch.chunk_size``;
chunk i is solved with a generator seeded from (``batch.seed``, i) alone, so a chunk's result
does not depend on which engine or worker solved it, nor on the order.

Output, in ``batch.output`` (DIR):

- ``DIR/batch.json``: what the run is (input fingerprint, robot, method, chunking) and, once
  finished, the SHA-256 of every output (per file and per chunk of rows) and of the summary;
  checked as a schema on every run (one error naming the file and field). A rerun with the
  same settings resumes, one with other settings is refused; ``batch.overwrite=true`` starts
  the folder over whatever state it is in, removing only the stage's own files (the outputs,
  ``summary.json``, ``batch.json``, ``chunks/<i>.npz`` and their temp files).
- ``DIR/chunks/<i>.npz``: one finished chunk, written atomically; after a kill (even -9) a
  rerun solves only the chunks that are missing.
- ``DIR/q.npy`` (N, n) float64 [rad], ``err_mm.npy`` (N,) float64, ``success.npy`` (N,) bool,
  ``iterations.npy`` (N,) int64 (+ ``rot_err_deg.npy`` for poses, ``targets.npy`` for a sampler),
  in input order, assembled by streaming the chunks (memory bounded by one chunk), then
  ``summary.json``; the chunks are removed unless ``batch.keep_chunks=true``. A rerun of a
  finished run re-checks its outputs (present, shapes and dtypes, the recorded SHA-256s, every
  row marked solved solved by float64 FK); the rows missing or altered are assembled again
  from the chunk files, or their chunks solved again (`ikml.batch.verify`).

Every chunk file holds its index, a digest of its input rows and a digest of the run's
settings, and its q must be finite and reproduce its errors and success flags by FK; a chunk
that does not prove its place (swapped, of another run or input, damaged, tampered, NaN) is
solved again, never assembled (`ikml.batch.store`).

Engines (``engine=local|ray``) only decide where chunks are solved: `LocalEngine` in this
process, `RayEngine` on Ray actors (a local Ray started here when no address is given). The
driver alone reads the input and writes the output, so workers need no shared filesystem.

Modules: `sources` (the input, chunk by chunk), `solve` (the chunk solver), `engines` (local,
Ray), `store` (the chunk files with their proof), `record` (``batch.json``: schema, resume or
refuse, start over), `assemble` (outputs, statistics, digests), `verify` (the re-check of a
finished run's outputs), `stage` (options, the run, the entry point; ``__main__`` runs it).
"""

from ikml.batch.engines import LocalEngine, RayEngine
from ikml.batch.solve import ChunkSolver, ChunkSpec
from ikml.batch.sources import (
    CsvSource,
    NpySource,
    ParquetSource,
    SamplerSource,
    TargetSource,
    chunk_seed,
    open_source,
)
from ikml.batch.stage import format_summary, main, run_batch, validate

__all__ = [
    "ChunkSolver",
    "ChunkSpec",
    "CsvSource",
    "LocalEngine",
    "NpySource",
    "ParquetSource",
    "RayEngine",
    "SamplerSource",
    "TargetSource",
    "chunk_seed",
    "format_summary",
    "main",
    "open_source",
    "run_batch",
    "validate",
]

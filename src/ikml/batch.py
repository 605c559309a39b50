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

- ``DIR/batch.json``: what the run is (input fingerprint, robot, method, chunking); a rerun
  with the same settings resumes, one with other settings is refused.
- ``DIR/chunks/<i>.npz``: one finished chunk, written atomically; after a kill (even -9) a
  rerun solves only the chunks that are missing.
- ``DIR/q.npy`` (N, n) float64 [rad], ``err_mm.npy`` (N,) float64, ``success.npy`` (N,) bool,
  ``iterations.npy`` (N,) int64 (+ ``rot_err_deg.npy`` for poses, ``targets.npy`` for a sampler),
  in input order, assembled by streaming the chunks (memory bounded by one chunk), then
  ``summary.json``; the chunks are removed unless ``batch.keep_chunks=true``.

Engines (``engine=local|ray``) only decide where chunks are solved: `LocalEngine` in this
process, `RayEngine` on Ray actors (a local Ray started here when no address is given). The
driver alone reads the input and writes the output, so workers need no shared filesystem.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
import warnings
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ikml import cli
from ikml.config import build, get_float, get_int
from ikml.extras import MissingExtra, require
from ikml.files import atomic_path, remove_stale, write_json_atomic
from ikml.method import pick_method
from ikml.registry import check_name, conf_dir
from ikml.robot import Robot

__all__ = [
    "ChunkSolver",
    "ChunkSpec",
    "CsvSource",
    "LocalEngine",
    "NpySource",
    "ParquetSource",
    "RayEngine",
    "SamplerSource",
    "chunk_seed",
    "main",
    "open_source",
    "run_batch",
    "validate",
]

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
RESULT_KEYS = ("q", "err_mm", "success", "iterations")
_OUTPUT_FILES = (*RESULT_KEYS, "rot_err_deg", "targets")
_POSITION_COLUMNS = (("x", "y", "z"), ("x_m", "y_m", "z_m"))


def chunk_seed(seed: int, index: int, stream: int = 0) -> int:
    """A 63-bit seed for chunk ``index`` of a run seeded ``seed``; ``stream`` separates uses
    (0: the solver's generator, 1: a sampler's targets). Independent of chunk order."""
    state = np.random.SeedSequence([int(seed), int(stream), int(index)]).generate_state(
        1, np.uint64
    )
    return int(state[0] >> np.uint64(1))


# ---------------------------------------------------------------------------------- sources
class TargetSource(Protocol):
    """Rows of targets, read one chunk at a time.

    ``n_rows``: N. ``row_shape``: (3,) positions or (4, 4) poses. ``fingerprint``: a JSON-able
    identity (changes when the input does). ``chunk(i)``: rows [i·C, min((i+1)·C, N)) as a
    float64 array (m, *row_shape).
    """

    n_rows: int
    chunk_size: int
    row_shape: tuple[int, ...]
    fingerprint: dict[str, Any]

    def chunk(self, index: int) -> np.ndarray: ...


def _file_fingerprint(path: Path, kind: str) -> dict[str, Any]:
    st = path.stat()
    return {"kind": kind, "path": str(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _chunk_bounds(index: int, chunk_size: int, n_rows: int) -> tuple[int, int]:
    if not 0 <= index < max(1, math.ceil(n_rows / chunk_size)):
        raise IndexError(f"chunk {index} out of range for {n_rows} rows of {chunk_size}")
    start = index * chunk_size
    return start, min(start + chunk_size, n_rows)


class NpySource:
    """A ``.npy`` file of (N, 3) positions [m] or (N, 4, 4) poses, read chunk by chunk with
    seek + read (no memory map: resident memory stays one chunk whatever N is). C and Fortran
    order both work (a transposed tensor saves as Fortran order)."""

    def __init__(self, path: str | os.PathLike, chunk_size: int) -> None:
        self.path = Path(path)
        self.chunk_size = int(chunk_size)
        with self.path.open("rb") as f:
            try:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
                elif version == (2, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
                else:
                    raise ValueError(f"unsupported .npy format version {version}")
            except ValueError as exc:
                raise ValueError(f"{str(self.path)!r} is not a readable .npy file: {exc}") from exc
            self._offset = f.tell()
        if dtype.hasobject or dtype.kind not in "fiu":
            raise ValueError(f"{str(self.path)!r}: targets must be real numbers, got dtype {dtype}")
        positions = len(shape) == 2 and shape[1] == 3
        if not positions and not (len(shape) == 3 and shape[1:] == (4, 4)):
            raise ValueError(
                f"{str(self.path)!r}: targets must be (N, 3) positions [m] or (N, 4, 4) poses, "
                f"got {shape}"
            )
        self.n_rows = int(shape[0])
        self.row_shape = tuple(int(s) for s in shape[1:])
        self._dtype = dtype
        self._fortran = bool(fortran)
        self._row_bytes = dtype.itemsize * int(np.prod(self.row_shape))
        self.fingerprint = {**_file_fingerprint(self.path, "npy"), "shape": list(shape)}

    def chunk(self, index: int) -> np.ndarray:
        start, stop = _chunk_bounds(index, self.chunk_size, self.n_rows)
        m, width = stop - start, int(np.prod(self.row_shape))
        item = self._dtype.itemsize
        with self.path.open("rb") as f:
            if not self._fortran:
                f.seek(self._offset + start * self._row_bytes)
                flat = np.fromfile(f, dtype=self._dtype, count=m * width)
                parts = [flat]
            else:  # element (i, k) of the flattened rows lies at k·N + i: one read per k
                parts = []
                for k in range(width):
                    f.seek(self._offset + (k * self.n_rows + start) * item)
                    parts.append(np.fromfile(f, dtype=self._dtype, count=m))
        if sum(p.size for p in parts) != m * width:
            raise ValueError(f"{str(self.path)!r} is truncated (chunk {index}: rows {start}..)")
        if not self._fortran:
            arr = parts[0].reshape(m, *self.row_shape)
        else:
            nd = len(self.row_shape)
            arr = np.stack(parts, axis=1).reshape(m, *self.row_shape[::-1])
            arr = arr.transpose(0, *range(nd, 0, -1))
        return np.ascontiguousarray(arr, dtype=np.float64)


def _position_columns(names: list[str], where: str) -> list[int]:
    lowered = [n.strip().lower() for n in names]
    for cols in _POSITION_COLUMNS:
        if all(c in lowered for c in cols):
            return [lowered.index(c) for c in cols]
    raise ValueError(f"{where}: needs columns x, y, z (or x_m, y_m, z_m) [m]; got columns {names}")


class CsvSource:
    """A CSV of positions [m]: a header naming ``x, y, z`` (other columns ignored), or no
    header and exactly three columns. One indexing pass records where each chunk starts, so a
    chunk is parsed on its own (blank lines are skipped)."""

    def __init__(self, path: str | os.PathLike, chunk_size: int) -> None:
        self.path = Path(path)
        self.chunk_size = int(chunk_size)
        self.row_shape = (3,)
        with self.path.open("rb") as f:
            first = f.readline()
            while first and not first.strip():
                first = f.readline()
            if not first:
                raise ValueError(f"{str(self.path)!r} is empty")
            fields = first.decode("utf-8", errors="replace").strip().split(",")
            try:
                [float(v) for v in fields]
                header = None
            except ValueError:
                header = fields
            if header is None:
                if len(fields) != 3:
                    raise ValueError(
                        f"{str(self.path)!r}: a CSV without a header needs exactly 3 columns "
                        f"(x, y, z [m]), got {len(fields)}; or add a header naming x, y, z"
                    )
                self._cols = [0, 1, 2]
                f.seek(0)
            else:
                self._cols = _position_columns(header, str(self.path))
            pos = f.tell()
            offsets: list[int] = []
            rows = 0
            for line in f:
                if line.strip():
                    if rows % self.chunk_size == 0:
                        offsets.append(pos)
                    rows += 1
                pos += len(line)
        if rows == 0:
            raise ValueError(f"{str(self.path)!r} has a header but no rows")
        self._offsets = offsets
        self.n_rows = rows
        self.fingerprint = {**_file_fingerprint(self.path, "csv"), "n_rows": rows}

    def chunk(self, index: int) -> np.ndarray:
        start, stop = _chunk_bounds(index, self.chunk_size, self.n_rows)
        with self.path.open("rb") as f:
            f.seek(self._offsets[index])
            try:
                with warnings.catch_warnings():
                    # blank lines not counting as rows is what the index assumes
                    warnings.filterwarnings("ignore", "Input line", UserWarning)
                    arr = np.loadtxt(
                        f,
                        delimiter=",",
                        usecols=self._cols,
                        max_rows=stop - start,
                        ndmin=2,
                        dtype=np.float64,
                        comments=None,
                    )
            except ValueError as exc:
                raise ValueError(
                    f"{str(self.path)!r}: cannot parse the rows from {start} on "
                    f"(row numbers in the message count from there): {exc}"
                ) from None
        if arr.shape != (stop - start, 3):
            raise ValueError(
                f"{str(self.path)!r}: chunk {index} read {arr.shape}, expected ({stop - start}, 3)"
            )
        return arr


class ParquetSource:
    """A Parquet file with columns ``x, y, z`` [m], read by row groups (needs pyarrow)."""

    def __init__(self, path: str | os.PathLike, chunk_size: int) -> None:
        pq = require("pyarrow.parquet", "cluster", "reading .parquet targets")
        self.path = Path(path)
        self.chunk_size = int(chunk_size)
        self.row_shape = (3,)
        try:
            self._file = pq.ParquetFile(str(self.path))
        except Exception as exc:  # pyarrow raises its own error types
            raise ValueError(f"{str(self.path)!r} is not a readable Parquet file: {exc}") from None
        names = list(self._file.schema_arrow.names)
        self._names = [names[i] for i in _position_columns(names, str(self.path))]
        meta = self._file.metadata
        self._group_rows = [meta.row_group(g).num_rows for g in range(meta.num_row_groups)]
        self._group_start = np.concatenate([[0], np.cumsum(self._group_rows)]).astype(np.int64)
        self.n_rows = int(meta.num_rows)
        self.fingerprint = {**_file_fingerprint(self.path, "parquet"), "n_rows": self.n_rows}

    def chunk(self, index: int) -> np.ndarray:
        start, stop = _chunk_bounds(index, self.chunk_size, self.n_rows)
        first = int(np.searchsorted(self._group_start, start, side="right") - 1)
        last = int(np.searchsorted(self._group_start, stop, side="left"))
        table = self._file.read_row_groups(list(range(first, last)), columns=self._names)
        offset = start - int(self._group_start[first])
        cols = [
            table.column(n).to_numpy().astype(np.float64)[offset : offset + stop - start]
            for n in self._names
        ]
        return np.stack(cols, axis=1)


class SamplerSource:
    """``n_rows`` targets from a `ikml.targets` sampler, chunk i drawn from its own seeded
    generator: reproducible chunk by chunk, never held in memory as a whole."""

    def __init__(self, sampler: Any, robot: Robot, n_rows: int, chunk_size: int, seed: int) -> None:
        if isinstance(n_rows, bool) or int(n_rows) != n_rows or int(n_rows) < 1:
            raise ValueError(f"batch.n_targets must be a positive integer, got {n_rows!r}")
        self.sampler, self.robot = sampler, robot
        self.n_rows, self.chunk_size, self.seed = int(n_rows), int(chunk_size), int(seed)
        self.row_shape = (3,)
        self.fingerprint = {
            "kind": "sampler",
            "sampler": f"{type(sampler).__module__}.{type(sampler).__qualname__}",
            "sampler_repr": repr(sampler),
            "n_rows": self.n_rows,
        }

    def chunk(self, index: int) -> np.ndarray:
        start, stop = _chunk_bounds(index, self.chunk_size, self.n_rows)
        gen = torch.Generator().manual_seed(chunk_seed(self.seed, index, stream=1))
        t = self.sampler.sample(self.robot, stop - start, generator=gen, dtype=torch.float64)
        return t.cpu().numpy()


def open_source(bcfg: DictConfig, robot: Robot) -> tuple[TargetSource, bool]:
    """The target source of a ``batch`` config node, and whether it is a sampler."""
    chunk_size = int(bcfg.chunk_size)
    if chunk_size < 1:
        raise ValueError(f"batch.chunk_size must be >= 1, got {chunk_size}")
    has_input, has_sampler = bcfg.get("input") is not None, bcfg.get("sampler") is not None
    if has_input == has_sampler:
        raise ValueError(
            "give exactly one of batch.input=<file.npy|.csv|.parquet> or "
            "'batch.sampler={_target_:ikml.targets.ReachableSampler}' batch.n_targets=N"
        )
    if has_sampler:
        sampler = build(bcfg.sampler, "batch.sampler")
        if not hasattr(sampler, "sample"):
            raise ValueError(f"batch.sampler built a {type(sampler).__name__}, not a sampler")
        if bcfg.get("n_targets") is None:
            raise ValueError("a sampler needs batch.n_targets=N")
        return SamplerSource(sampler, robot, bcfg.n_targets, chunk_size, int(bcfg.seed)), True
    path = Path(str(bcfg.input)).expanduser().resolve()
    if not path.is_file():
        raise ValueError(f"batch.input: no such file {str(path)!r}")
    readers = {".npy": NpySource, ".csv": CsvSource, ".parquet": ParquetSource}
    reader = readers.get(path.suffix.lower())
    if reader is None:
        raise ValueError(
            f"batch.input {str(path)!r}: unknown file type {path.suffix!r}; use one of "
            f"{sorted(readers)}"
        )
    source = reader(path, chunk_size)
    if source.n_rows == 0:
        raise ValueError(f"batch.input {str(path)!r} has no rows")
    return source, False


# ---------------------------------------------------------------------------------- solving
@dataclass(frozen=True)
class ChunkSpec:
    """Everything a worker needs to solve any chunk: plain data, picklable, engine-agnostic.

    ``robot`` and ``method`` are resolved config containers (``_target_`` nodes).
    """

    robot: dict
    method: dict
    tol_mm: float
    rot_tol_deg: float
    seed: int
    device: str = "auto"
    torch_threads: int | None = None


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"batch.device must be auto, cpu or cuda[:i], got {name!r}") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"batch.device={name} but torch sees no CUDA device")
    return device


class ChunkSolver:
    """Builds the robot and the solver once, then solves chunks: ``solve(i, targets)``.

    Runs in the driver (`LocalEngine`) or as a Ray actor (`RayEngine`).
    """

    def __init__(self, spec: ChunkSpec) -> None:
        from ikml.robot import load_robot
        from ikml.solvers import Solver

        if spec.torch_threads:
            torch.set_num_threads(int(spec.torch_threads))
            # compiled CPU kernels have their own pool; a worker given one CPU must not start
            # a thread per core
            numba = sys.modules.get("numba")
            if numba is not None:
                numba.set_num_threads(
                    min(int(spec.torch_threads), int(numba.config.NUMBA_NUM_THREADS))
                )
        self.spec = spec
        self.device = _device(spec.device)
        self.robot = load_robot(dict(spec.robot))
        self.solver = build(OmegaConf.create(spec.method), "method", _convert_="partial")
        if not isinstance(self.solver, Solver):
            raise ValueError(f"method config built a {type(self.solver).__name__}, not a Solver")

    def solve(self, index: int, targets: np.ndarray) -> tuple[int, dict[str, np.ndarray]]:
        """targets (m, 3) [m] or (m, 4, 4) -> (index, {q (m, n), err_mm (m,), success (m,),
        iterations (m,), [rot_err_deg (m,)], time_s ()})."""
        from ikml.problem import IKProblem

        # a copy: Ray hands over read-only views of its object store
        t = torch.from_numpy(np.array(targets, dtype=np.float64)).to(self.device)
        problem = IKProblem(
            self.robot, t, tol_mm=self.spec.tol_mm, rot_tol_deg=self.spec.rot_tol_deg
        )
        gen = torch.Generator(self.device).manual_seed(chunk_seed(self.spec.seed, index))
        start = time.perf_counter()
        res = self.solver.solve(problem, generator=gen)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        elapsed = time.perf_counter() - start
        out = {
            "q": res.q.detach().to(torch.float64).cpu().numpy(),
            "err_mm": res.err_mm.detach().to(torch.float64).cpu().numpy(),
            "success": res.success.detach().cpu().numpy().astype(bool),
            "iterations": res.iterations.detach().cpu().numpy().astype(np.int64),
            "time_s": np.float64(elapsed),
        }
        if res.rot_err_deg is not None:
            out["rot_err_deg"] = res.rot_err_deg.detach().to(torch.float64).cpu().numpy()
        return index, out


Task = tuple[int, np.ndarray]


class LocalEngine:
    """Solve the chunks one after another in this process."""

    name = "local"

    def map(self, spec: ChunkSpec, tasks: Iterable[Task]) -> Iterator[tuple[int, dict]]:
        worker = ChunkSolver(spec)
        for index, targets in tasks:
            yield worker.solve(index, targets)


class RayEngine:
    """Solve the chunks on Ray actors, each holding one built solver.

    Without ``address`` a local Ray with ``num_workers · cpus_per_worker`` CPUs is started (and
    shut down after); ``address="auto"`` or ``"ray://head:10001"`` joins a running cluster. At
    most ``2 · num_workers`` chunks are in flight, so the driver's memory stays bounded.

    Args:
        address: a Ray cluster address, or None for a local Ray.
        num_workers: actors (parallel chunks).
        cpus_per_worker, gpus_per_worker: Ray resources per actor.
        threads_per_worker: torch intra-op threads per actor (1: the actors are the parallelism).
        runtime_env: a Ray runtime_env for the cluster's workers (e.g. ``pip: [ikml]``).
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        num_workers: int = 2,
        cpus_per_worker: float = 1,
        gpus_per_worker: float = 0,
        threads_per_worker: int | None = 1,
        runtime_env: dict | None = None,
    ) -> None:
        if int(num_workers) < 1:
            raise ValueError(f"engine.num_workers must be >= 1, got {num_workers}")
        self.address = address
        self.num_workers = int(num_workers)
        self.cpus_per_worker = float(cpus_per_worker)
        self.gpus_per_worker = float(gpus_per_worker)
        self.threads_per_worker = threads_per_worker
        self.runtime_env = dict(runtime_env) if runtime_env else None

    def map(self, spec: ChunkSpec, tasks: Iterable[Task]) -> Iterator[tuple[int, dict]]:
        ray = require("ray", "cluster", "engine=ray")
        from ray.util import ActorPool

        started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
            if self.runtime_env:
                kwargs["runtime_env"] = self.runtime_env
            if self.address:
                ray.init(address=self.address, **kwargs)
            else:
                cpus = max(1, math.ceil(self.num_workers * self.cpus_per_worker))
                ray.init(num_cpus=cpus, **kwargs)
            started = True
        actor_cls = ray.remote(num_cpus=self.cpus_per_worker, num_gpus=self.gpus_per_worker)(
            ChunkSolver
        )
        worker_spec = ChunkSpec(**{**asdict(spec), "torch_threads": self.threads_per_worker})
        actors = [actor_cls.remote(worker_spec) for _ in range(self.num_workers)]
        pool = ActorPool(actors)
        try:
            window = 2 * self.num_workers
            in_flight = 0
            for task in tasks:
                if in_flight >= window:
                    yield pool.get_next_unordered()
                    in_flight -= 1
                pool.submit(lambda actor, t: actor.solve.remote(*t), task)
                in_flight += 1
            while in_flight:
                yield pool.get_next_unordered()
                in_flight -= 1
        finally:
            for actor in actors:
                ray.kill(actor)
            if started:
                ray.shutdown()


# ---------------------------------------------------------------------------------- output
def _chunk_path(out: Path, index: int) -> Path:
    return out / "chunks" / f"{index:08d}.npz"


def _write_chunk(out: Path, index: int, arrays: dict[str, np.ndarray]) -> None:
    with atomic_path(_chunk_path(out, index)) as tmp, tmp.open("wb") as f:
        np.savez(f, **arrays)


def _read_chunk(out: Path, index: int, rows: int) -> dict[str, np.ndarray] | None:
    """A finished chunk, or None when it is missing or does not hold ``rows`` rows."""
    path = _chunk_path(out, index)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        log.warning("chunk %s is unreadable (%s); solving it again", path, exc)
        return None
    if any(k not in arrays or arrays[k].shape[:1] != (rows,) for k in RESULT_KEYS):
        log.warning("chunk %s does not hold %d rows; solving it again", path, rows)
        return None
    return arrays


def _chunk_rows(path: Path) -> dict[str, tuple[int, ...]] | None:
    """The shapes of the arrays in a chunk file from their headers alone (no data read), or
    None when it cannot be read."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            shapes = {}
            for name in z.namelist():
                with z.open(name) as f:
                    version = np.lib.format.read_magic(f)
                    read = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    shapes[name.removesuffix(".npy")] = read(f)[0]
            return shapes
    except (OSError, ValueError, zipfile.BadZipFile):
        return None


def _finished(out: Path, n_chunks: int, chunk_size: int, n_rows: int) -> set[int]:
    """Indices of the chunks already in ``out/chunks``; removes temp files a kill left."""
    done: set[int] = set()
    chunk_dir = out / "chunks"
    if not chunk_dir.is_dir():
        return done
    remove_stale(chunk_dir, ".*.tmp")  # a killed writer's; a live writer's are left alone
    for i in range(n_chunks):
        path = _chunk_path(out, i)
        if not path.is_file():
            continue
        start, stop = _chunk_bounds(i, chunk_size, n_rows)
        shapes = _chunk_rows(path)
        if shapes is None or any(shapes.get(k, ())[:1] != (stop - start,) for k in RESULT_KEYS):
            log.warning("chunk %s is unreadable or incomplete; solving it again", path)
            continue
        done.add(i)
    return done


def _prepare_output(out: Path, manifest: dict, overwrite: bool) -> bool:
    """Create or check ``out``; returns True when it holds a finished run of this manifest."""
    path = out / "batch.json"
    if out.exists() and not out.is_dir():
        raise ValueError(f"batch.output {str(out)!r} exists and is not a directory")
    ours = [out / f"{k}.npy" for k in _OUTPUT_FILES] + [out / "summary.json", out / "chunks"]
    if overwrite:
        for p in ours:
            if p.is_dir():
                for child in p.glob("*.npz"):
                    child.unlink()
            elif p.exists():
                p.unlink()
        path.unlink(missing_ok=True)
    if path.is_file():
        import json

        old = json.loads(path.read_text())
        differ = sorted(k for k in manifest if k != "complete" and old.get(k) != manifest[k])
        if differ:
            raise ValueError(
                f"batch.output {str(out)!r} holds a run with other settings ({', '.join(differ)} "
                "differ); use another batch.output, or batch.overwrite=true to start over"
            )
        return bool(old.get("complete"))
    clash = [p.name for p in ours if p.exists()]
    if clash:
        raise ValueError(
            f"batch.output {str(out)!r} holds {clash} but no batch.json: not an ikml.batch "
            "output; use another directory"
        )
    write_json_atomic(path, {**manifest, "complete": False})
    return False


class _Histogram:
    """Streaming histogram of errors [mm] on a log scale, for percentiles in bounded memory:
    bins of 0.5 % relative width from 1e-9 mm to 1e5 mm (plus one below and one above)."""

    _LO, _HI, _BINS = -9.0, 5.0, 6400

    def __init__(self) -> None:
        self.counts = np.zeros(self._BINS + 2, dtype=np.int64)

    def add(self, err_mm: np.ndarray) -> None:
        # the bin index from the logarithm directly: a search over the edges costs 10x more
        x = np.log10(np.maximum(np.asarray(err_mm, dtype=np.float64), 1e-300))
        scaled = (x - self._LO) * (self._BINS / (self._HI - self._LO))
        idx = np.clip(np.floor(scaled), -1, self._BINS).astype(np.int64) + 1
        self.counts += np.bincount(idx, minlength=self.counts.size)

    def percentile(self, p: float) -> float:
        """The upper edge of the bin holding the p-th percentile [mm]."""
        total = int(self.counts.sum())
        if total == 0:
            return float("nan")
        k = int(np.searchsorted(np.cumsum(self.counts), math.ceil(p / 100 * total)))
        k = min(max(k, 1), self._BINS)
        return float(10.0 ** (self._LO + k * (self._HI - self._LO) / self._BINS))


def _assemble(out: Path, source: TargetSource, n_chunks: int, sampled: bool) -> dict[str, Any]:
    """Stream the chunks into DIR/<key>.npy in input order; returns the summary statistics."""
    first = _read_chunk(out, 0, _chunk_bounds(0, source.chunk_size, source.n_rows)[1])
    assert first is not None
    keys = [k for k in (*RESULT_KEYS, "rot_err_deg") if k in first]
    if sampled:
        keys.append("targets")
    hist = _Histogram()
    n_success = 0
    iterations_sum = 0
    err_max = 0.0
    solve_time_s = 0.0
    with ExitStack() as stack:
        files = {}
        for key in keys:
            sample = first[key]
            tmp = stack.enter_context(atomic_path(out / f"{key}.npy"))
            f = stack.enter_context(tmp.open("wb"))
            header = {
                "descr": np.lib.format.dtype_to_descr(sample.dtype),
                "fortran_order": False,
                "shape": (source.n_rows, *sample.shape[1:]),
            }
            np.lib.format.write_array_header_2_0(f, header)
            files[key] = f
        for i in range(n_chunks):
            start, stop = _chunk_bounds(i, source.chunk_size, source.n_rows)
            arrays = first if i == 0 else _read_chunk(out, i, stop - start)
            if arrays is None:
                raise ValueError(f"chunk {i} vanished from {str(out)!r} while assembling")
            for key in keys:
                files[key].write(np.ascontiguousarray(arrays[key]).tobytes())
            hist.add(arrays["err_mm"])
            n_success += int(arrays["success"].sum())
            iterations_sum += int(arrays["iterations"].sum())
            err_max = max(err_max, float(arrays["err_mm"].max()))
            solve_time_s += float(arrays["time_s"])
    n = source.n_rows
    return {
        "n_targets": n,
        "n_success": n_success,
        "success_rate": n_success / n,
        "err_mm_p50": min(hist.percentile(50), err_max),
        "err_mm_p95": min(hist.percentile(95), err_max),
        "err_mm_max": err_max,
        "iterations_mean": iterations_sum / n,
        "solve_time_s": solve_time_s,
    }


def _to_container(node: DictConfig) -> dict:
    return OmegaConf.to_container(node, resolve=True)  # type: ignore[return-value]


def validate(cfg: DictConfig) -> None:
    """Every batch option this stage reads, checked before anything runs (ValueError names it)."""
    pick_method(cfg, "batch")
    check_name(OmegaConf.select(cfg, "robot.name"), "robot")
    bcfg = cfg.get("batch")
    if not isinstance(bcfg, DictConfig):
        raise ValueError(f"batch must be a mapping of options, got {bcfg!r}")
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
    for flag in ("overwrite", "keep_chunks", "progress"):
        if not isinstance(bcfg.get(flag), bool):
            raise ValueError(f"batch.{flag} must be true or false, got {bcfg.get(flag)!r}")
    _device(str(bcfg.device))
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
    from tqdm.auto import tqdm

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
        "format_version": FORMAT_VERSION,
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
    complete = _prepare_output(out, manifest, bool(bcfg.overwrite))
    if complete and (out / "summary.json").is_file():
        import json

        summary = json.loads((out / "summary.json").read_text())
        log.info("%s is already complete; nothing to do", out)
        return {**summary, "chunks_resumed": n_chunks, "time_s": 0.0, "targets_per_s": 0.0}

    done = _finished(out, n_chunks, chunk_size, source.n_rows)
    todo = [i for i in range(n_chunks) if i not in done]
    if done:
        log.info("resuming %s: %d of %d chunks already finished", out, len(done), n_chunks)
    if not done:
        _check_finite(source, n_chunks)
    spec = ChunkSpec(
        robot=robot_cfg,
        method=method_cfg,
        tol_mm=float(bcfg.tol_mm),
        rot_tol_deg=float(bcfg.rot_tol_deg),
        seed=int(bcfg.seed),
        device=str(bcfg.device),
        torch_threads=cfg.get("torch_threads"),
    )

    def rows(i: int) -> int:
        start, stop = _chunk_bounds(i, chunk_size, source.n_rows)
        return stop - start

    in_flight: dict[int, np.ndarray] = {}  # a sampler's targets, kept to be written out

    def tasks() -> Iterator[Task]:
        for i in todo:
            chunk = source.chunk(i)
            if sampled:
                in_flight[i] = chunk
            yield i, chunk

    solved_rows = 0
    success_rows = 0
    start = time.perf_counter()
    # chunk files are written by one thread while the next chunk is solved (the kernels release
    # the GIL); at most two writes wait, so memory stays at a few chunks
    writes: list[Future] = []
    with (
        ThreadPoolExecutor(max_workers=1, thread_name_prefix="ikml-batch-writer") as pool,
        tqdm(
            total=source.n_rows,
            initial=sum(rows(i) for i in done),
            unit="target",
            unit_scale=True,
            desc=f"batch {method_name} ({engine.name})",
            disable=not bool(bcfg.progress),
        ) as bar,
    ):
        for index, arrays in engine.map(spec, tasks()):
            if sampled:
                arrays = {**arrays, "targets": in_flight.pop(index)}
            writes.append(pool.submit(_write_chunk, out, index, arrays))
            while len(writes) > 2:
                writes.pop(0).result()
            solved_rows += rows(index)
            success_rows += int(arrays["success"].sum())
            bar.update(rows(index))
            bar.set_postfix(success=f"{success_rows / max(solved_rows, 1):.4f}")
        for write in writes:
            write.result()
    elapsed = time.perf_counter() - start

    stats = _assemble(out, source, n_chunks, sampled)
    summary = {
        **stats,
        "n_chunks": n_chunks,
        "chunk_size": chunk_size,
        "chunks_resumed": len(done),
        "time_s": elapsed,
        "targets_per_s": solved_rows / elapsed if elapsed > 0 else 0.0,
        "engine": engine.name,
        "method": method_name,
        "robot": robot.name,
        "output": str(out),
    }
    write_json_atomic(out / "summary.json", summary)
    write_json_atomic(out / "batch.json", {**manifest, "complete": True})
    if not bool(bcfg.keep_chunks):
        for i in range(n_chunks):
            _chunk_path(out, i).unlink(missing_ok=True)
        try:
            (out / "chunks").rmdir()
        except OSError:
            pass
    return summary


def _check_finite(source: TargetSource, n_chunks: int) -> None:
    """Refuse non-finite targets before any work, naming the first bad rows."""
    if isinstance(source, SamplerSource):
        return
    for i in range(n_chunks):
        chunk = source.chunk(i)
        ok = np.isfinite(chunk.reshape(chunk.shape[0], -1)).all(axis=1)
        if not ok.all():
            bad = (np.flatnonzero(~ok) + i * source.chunk_size)[:10].tolist()
            raise ValueError(f"batch.input has non-finite targets in rows {bad}")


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
    with cli.failures("batch", cfg):  # bad input or config: one line, no traceback
        try:
            summary = run_batch(cfg)
        except MissingExtra as exc:
            raise ValueError(str(exc)) from None
    print(format_summary(summary))
    return float(summary["success_rate"])


if __name__ == "__main__":
    cli.run(main, "batch", "batch", validate)

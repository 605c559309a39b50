"""Where a batch's targets come from, read one chunk at a time: ``.npy``, ``.csv`` and
``.parquet`` files, or a seeded sampler; and how rows split into chunks and chunk seeds."""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from omegaconf import DictConfig

from ikml.config import build
from ikml.extras import require
from ikml.robot import Robot

__all__ = [
    "CsvSource",
    "NpySource",
    "ParquetSource",
    "SamplerSource",
    "TargetSource",
    "check_finite",
    "chunk_bounds",
    "chunk_seed",
    "open_source",
]

_POSITION_COLUMNS = (("x", "y", "z"), ("x_m", "y_m", "z_m"))


def chunk_seed(seed: int, index: int, stream: int = 0) -> int:
    """A 63-bit seed for chunk ``index`` of a run seeded ``seed``; ``stream`` separates uses
    (0: the solver's generator, 1: a sampler's targets). Independent of chunk order."""
    state = np.random.SeedSequence([int(seed), int(stream), int(index)]).generate_state(
        1, np.uint64
    )
    return int(state[0] >> np.uint64(1))


def npy_header(f) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran order, dtype) of the .npy file open at its start in ``f``, which is left
    at its data; ValueError for a format version other than 1.0 and 2.0."""
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(f)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(f)
    raise ValueError(f"unsupported .npy format version {version}")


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


def chunk_bounds(index: int, chunk_size: int, n_rows: int) -> tuple[int, int]:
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
                shape, fortran, dtype = npy_header(f)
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
        start, stop = chunk_bounds(index, self.chunk_size, self.n_rows)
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
        start, stop = chunk_bounds(index, self.chunk_size, self.n_rows)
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
        start, stop = chunk_bounds(index, self.chunk_size, self.n_rows)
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
        start, stop = chunk_bounds(index, self.chunk_size, self.n_rows)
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


def check_finite(source: TargetSource, n_chunks: int) -> None:
    """Refuse non-finite targets before any work, naming the first bad rows (a file source is
    read once through; a sampler's rows are finite by construction)."""
    if isinstance(source, SamplerSource):
        return
    for i in range(n_chunks):
        chunk = source.chunk(i)
        ok = np.isfinite(chunk.reshape(chunk.shape[0], -1)).all(axis=1)
        if not ok.all():
            bad = (np.flatnonzero(~ok) + i * source.chunk_size)[:10].tolist()
            raise ValueError(f"batch.input has non-finite targets in rows {bad}")

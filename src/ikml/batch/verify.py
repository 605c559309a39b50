"""Re-checking a finished batch run's outputs on every rerun: each output present with its
shape and dtype, its bytes the ones recorded at assembly (SHA-256 per file and per chunk of
rows), and every row it marks solved solved by float64 FK against its target
(`ikml.batch.store.ChunkCheck.results_mismatch`, the check a chunk file passes).

The chunks whose rows fail are named (`Verdict.bad`); the rows of the others can be taken from
the outputs when the stage assembles them again (`OutputRows`), so only what was lost or
altered comes from the chunk files, or is solved again.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ikml.batch.assemble import Stats, chunk_bytes, chunk_sha256, output_layout
from ikml.batch.sources import TargetSource, chunk_bounds, npy_header
from ikml.batch.store import ChunkCheck

__all__ = ["OutputRows", "Verdict", "check_outputs", "read_summary"]

_MAX_SUMMARY_BYTES = 1 << 20


@dataclass(frozen=True)
class _Output:
    """An output file whose header is the one assembly writes: where its rows start."""

    path: Path
    offset: int
    dtype: np.dtype
    row_shape: tuple[int, ...]

    @property
    def row_bytes(self) -> int:
        return self.dtype.itemsize * math.prod(self.row_shape)


def _open_output(out: Path, key: str, shape: tuple[int, ...], descr: str) -> _Output | str:
    """The output ``<key>.npy`` if it holds exactly an array of ``shape`` and ``descr`` in C
    order (read from its header; no data is read), else what is wrong with it."""
    path = out / f"{key}.npy"
    if path.is_dir():  # assembly could not replace it: say so before solving anything
        raise ValueError(
            f"{str(path)!r} is a directory where ikml.batch writes its output; move it away"
        )
    if not path.is_file():
        return f"{path.name} is missing"
    try:
        with path.open("rb") as f:
            found, fortran, dtype = npy_header(f)
            offset = f.tell()
    except (OSError, ValueError, EOFError) as exc:
        return f"{path.name} is unreadable ({exc})"
    if tuple(found) != tuple(shape) or fortran or dtype != np.dtype(descr):
        return f"{path.name} holds {tuple(found)} {dtype}, not {tuple(shape)} {np.dtype(descr)}"
    output = _Output(path, offset, dtype, tuple(shape[1:]))
    size, want = path.stat().st_size, offset + shape[0] * output.row_bytes
    if size != want:
        return f"{path.name} is {size} bytes, not {want}"
    return output


class OutputRows:
    """The rows of a finished run's outputs, chunk by chunk: those of the chunks in ``good``
    passed the re-check and may be assembled again instead of a chunk file (`Salvaged`)."""

    def __init__(
        self,
        outputs: dict[str, _Output],
        chunk_size: int,
        n_rows: int,
        chunk_digests: list[str],
        chunk_times: list[float],
    ) -> None:
        self.outputs, self.chunk_size, self.n_rows = outputs, chunk_size, n_rows
        self.digests, self.times = chunk_digests, chunk_times
        self.good: set[int] = set()

    def read(self, index: int) -> dict[str, np.ndarray] | None:
        """Chunk ``index``'s rows of every output, or None when a file got shorter."""
        start, stop = chunk_bounds(index, self.chunk_size, self.n_rows)
        arrays = {}
        for key, o in self.outputs.items():
            try:
                with o.path.open("rb") as f:
                    f.seek(o.offset + start * o.row_bytes)
                    data = bytearray(f.read((stop - start) * o.row_bytes))
            except OSError:
                return None
            if len(data) != (stop - start) * o.row_bytes:
                return None
            arrays[key] = np.frombuffer(data, dtype=o.dtype).reshape(stop - start, *o.row_shape)
        return arrays

    def has(self, index: int) -> bool:
        return index in self.good

    def load(self, index: int) -> tuple[dict[str, np.ndarray], float] | None:
        """Chunk ``index``'s rows and solve time if they are still the re-checked ones (their
        digest is the recorded one), else None, and the chunk is good no more."""
        arrays = self.read(index) if index in self.good else None
        if arrays is None or chunk_sha256(arrays, list(self.outputs)) != self.digests[index]:
            self.good.discard(index)
            return None
        return arrays, float(self.times[index])


@dataclass
class Verdict:
    """What `check_outputs` found.

    Attributes:
        problems: what is wrong, in words (empty: the outputs are intact).
        bad: the chunks whose rows in the outputs are missing or fail the re-check.
        rows: the outputs' rows, ``rows.good`` the chunks that passed.
        stats: the summary statistics of the outputs (when intact).
    """

    problems: list[str]
    bad: list[int]
    rows: OutputRows
    stats: dict[str, Any] | None

    @property
    def intact(self) -> bool:
        return not self.problems


def _recorded(record: dict, layout: dict, n_chunks: int) -> str | None:
    """Why ``record`` holds no usable digests of outputs laid out as ``layout``, or None."""
    outputs = record.get("outputs")
    if not isinstance(outputs, dict) or set(outputs) != set(layout):
        return "batch.json records no digests of the outputs"
    for key, (shape, descr) in layout.items():
        entry = outputs[key]
        if entry.get("shape") != list(shape) or entry.get("dtype") != descr:
            return f"batch.json records {key}.npy with another shape or dtype"
    digests, times = record.get("chunk_sha256"), record.get("chunk_time_s")
    if not (isinstance(digests, list) and isinstance(times, list)):
        return "batch.json records no digests of the chunks' rows"
    if len(digests) != n_chunks or len(times) != n_chunks:
        return f"batch.json records digests of {len(digests)} chunks, not {n_chunks}"
    return None


def check_outputs(
    out: Path, source: TargetSource, n_chunks: int, check: ChunkCheck, record: dict[str, Any]
) -> Verdict:
    """Re-check the outputs of the finished run ``record`` (its schema checked) in ``out``
    against it and the input rows, streaming one chunk of rows at a time."""
    layout = output_layout(check, source.n_rows)
    problems: list[str] = []
    outputs = {}
    for key, (shape, descr) in layout.items():
        found = _open_output(out, key, shape, descr)
        if isinstance(found, str):
            problems.append(found)
        else:
            outputs[key] = found
    unrecorded = _recorded(record, layout, n_chunks)
    if unrecorded is not None:
        problems.append(unrecorded)
    digests = record.get("chunk_sha256") if unrecorded is None else []
    times = record.get("chunk_time_s") if unrecorded is None else []
    rows = OutputRows(outputs, source.chunk_size, source.n_rows, digests, times)
    if problems:  # without every file and its digests no chunk's rows can be trusted
        return Verdict(problems, list(range(n_chunks)), rows, None)
    file_sha = {}
    for key, o in outputs.items():
        with o.path.open("rb") as f:
            file_sha[key] = hashlib.sha256(f.read(o.offset))
    stats = Stats()
    bad: list[int] = []
    for i in range(n_chunks):
        arrays = rows.read(i)
        if arrays is None:
            problems.append(f"an output got shorter while chunk {i} was read")
            bad.append(i)
            continue
        for key in outputs:
            file_sha[key].update(chunk_bytes(arrays, key))
        if chunk_sha256(arrays, list(outputs)) != digests[i]:
            reason = "is not what was assembled (its SHA-256 differs)"
        else:
            targets = source.chunk(i)
            if check.sampled and not np.array_equal(arrays["targets"], targets):
                reason = "holds other targets than the sampler draws"
            else:
                reason = check.results_mismatch(arrays, targets)
        if reason is not None:
            problems.append(f"the outputs' chunk {i} {reason}")
            bad.append(i)
            continue
        rows.good.add(i)
        stats.add(arrays, float(times[i]))
    for key in outputs:
        if file_sha[key].hexdigest() != record["outputs"][key]["sha256"]:
            problems.append(f"{key}.npy is not the file assembled (SHA-256 differs)")
    return Verdict(problems, bad, rows, None if problems else stats.result())


def read_summary(out: Path, record: dict[str, Any]) -> dict[str, Any] | None:
    """``out/summary.json`` if it is the one the finished run ``record`` wrote, else None."""
    path = out / "summary.json"
    if not path.is_file() or path.stat().st_size > _MAX_SUMMARY_BYTES:
        return None
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != record.get("summary_sha256"):
        return None
    try:
        summary = json.loads(data)
    except ValueError:
        return None
    return summary if isinstance(summary, dict) else None

"""Assembling a batch's output: the checked chunks streamed into one ``.npy`` per result in
input order (memory bounded by one chunk), with the summary statistics and the SHA-256 digests
a rerun re-checks the outputs against (`ikml.batch.verify`) on the way."""

from __future__ import annotations

import hashlib
import io
import math
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ikml.batch.sources import TargetSource
from ikml.batch.store import OUTPUT_FILES, ChunkCheck
from ikml.files import atomic_path

__all__ = ["Assembled", "StaleChunks", "Stats", "assemble", "output_layout"]


class StaleChunks(Exception):
    """Chunks that failed their check while assembling (nothing was written): solve them again.

    Attributes:
        indices: the chunks' indices, ascending.
    """

    def __init__(self, indices: list[int]) -> None:
        super().__init__(f"chunks {indices} fail their check")
        self.indices = sorted(indices)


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
        scaled[np.isnan(scaled)] = np.inf  # NaN (the checks keep it out) casts to a negative bin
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


class Stats:
    """The summary statistics, accumulated chunk by chunk."""

    def __init__(self) -> None:
        self.hist = _Histogram()
        self.n_rows = self.n_success = self.iterations_sum = 0
        self.err_max = self.solve_time_s = 0.0

    def add(self, arrays: dict[str, np.ndarray], time_s: float) -> None:
        """One chunk's checked results (err_mm (m,) finite, success (m,), iterations (m,))."""
        self.hist.add(arrays["err_mm"])
        self.n_rows += int(arrays["err_mm"].shape[0])
        self.n_success += int(arrays["success"].sum())
        self.iterations_sum += int(arrays["iterations"].sum())
        self.err_max = max(self.err_max, float(arrays["err_mm"].max()))
        self.solve_time_s += float(time_s)

    def result(self) -> dict[str, Any]:
        n = self.n_rows
        return {
            "n_targets": n,
            "n_success": self.n_success,
            "success_rate": self.n_success / n,
            "err_mm_p50": min(self.hist.percentile(50), self.err_max),
            "err_mm_p95": min(self.hist.percentile(95), self.err_max),
            "err_mm_max": self.err_max,
            "iterations_mean": self.iterations_sum / n,
            "solve_time_s": self.solve_time_s,
        }


def output_layout(check: ChunkCheck, n_rows: int) -> dict[str, tuple[tuple[int, ...], str]]:
    """{key: (shape, dtype)} of the output files ``<key>.npy`` of a run of ``n_rows`` rows, in
    the order chunks are digested."""
    layout = check.layout(1)
    return {k: ((n_rows, *layout[k][0][1:]), layout[k][1]) for k in OUTPUT_FILES if k in layout}


def npy_header(shape: tuple[int, ...], descr: str) -> bytes:
    """The .npy (format 2.0) header of a C-ordered array: what `assemble` writes."""
    buf = io.BytesIO()
    header = {"descr": descr, "fortran_order": False, "shape": tuple(shape)}
    np.lib.format.write_array_header_2_0(buf, header)
    return buf.getvalue()


def chunk_bytes(arrays: dict[str, np.ndarray], key: str) -> bytes:
    return np.ascontiguousarray(arrays[key]).tobytes()


def chunk_sha256(arrays: dict[str, np.ndarray], keys: list[str]) -> str:
    """SHA-256 of one chunk's rows in every output, ``keys`` in order."""
    h = hashlib.sha256()
    for key in keys:
        h.update(chunk_bytes(arrays, key))
    return h.hexdigest()


@dataclass
class Assembled:
    """What `assemble` wrote: ``stats`` (the summary statistics) and ``record`` (what the
    finished run's outputs must be, for ``batch.json``: per output its shape, dtype and
    SHA-256, per chunk the SHA-256 of its rows and its solve time)."""

    stats: dict[str, Any]
    record: dict[str, Any]


class Salvaged(Protocol):
    """Chunks whose rows can be taken from the outputs of a finished run instead of a chunk
    file: ``has(i)``; ``load(i)``: the arrays and the solve time, or None (no longer valid)."""

    def has(self, index: int) -> bool: ...

    def load(self, index: int) -> tuple[dict[str, np.ndarray], float] | None: ...


def assemble(
    out: Path,
    source: TargetSource,
    n_chunks: int,
    check: ChunkCheck,
    salvage: Salvaged | None = None,
) -> Assembled:
    """Stream the chunks into ``out/<key>.npy`` in input order, each checked against its input
    rows first (`ChunkCheck.load`), or taken from the verified outputs of the finished run
    (``salvage``); returns the statistics and the outputs' digests.

    Raises:
        StaleChunks: naming every chunk that fails its check; no output file is replaced.
    """
    layout = output_layout(check, source.n_rows)
    keys = list(layout)
    stats = Stats()
    stale: list[int] = []
    file_sha = {key: hashlib.sha256() for key in keys}
    chunk_digests: list[str] = []
    chunk_times: list[float] = []
    with ExitStack() as stack:
        files = {}
        for key in keys:
            tmp = stack.enter_context(atomic_path(out / f"{key}.npy"))
            f = stack.enter_context(tmp.open("wb"))
            header = npy_header(*layout[key])
            f.write(header)
            file_sha[key].update(header)
            files[key] = f
        for i in range(n_chunks):
            got = salvage.load(i) if salvage is not None and salvage.has(i) else None
            if got is None:
                arrays = check.load(out, i, source.chunk(i))
                got = None if arrays is None else (arrays, float(arrays["time_s"]))
            if got is None:
                stale.append(i)
            if stale:  # nothing will be written: only the checks of the rest are worth doing
                continue
            arrays, time_s = got
            digest = hashlib.sha256()
            for key in keys:
                data = chunk_bytes(arrays, key)
                files[key].write(data)
                file_sha[key].update(data)
                digest.update(data)
            chunk_digests.append(digest.hexdigest())
            chunk_times.append(time_s)
            stats.add(arrays, time_s)
        if stale:
            raise StaleChunks(stale)  # inside the stack: the temporary outputs are dropped
    outputs = {
        key: {"sha256": file_sha[key].hexdigest(), "shape": list(shape), "dtype": descr}
        for key, (shape, descr) in layout.items()
    }
    record = {"outputs": outputs, "chunk_sha256": chunk_digests, "chunk_time_s": chunk_times}
    return Assembled(stats.result(), record)

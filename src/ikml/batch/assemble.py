"""Assembling a batch's output: the checked chunks streamed into one ``.npy`` per result in
input order (memory bounded by one chunk), and the summary statistics on the way."""

from __future__ import annotations

import math
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from ikml.batch.sources import TargetSource
from ikml.batch.store import RESULT_KEYS, ChunkCheck
from ikml.files import atomic_path

__all__ = ["StaleChunks", "assemble"]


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


def assemble(out: Path, source: TargetSource, n_chunks: int, check: ChunkCheck) -> dict[str, Any]:
    """Stream the chunks into ``out/<key>.npy`` in input order, each checked against its input
    rows first (`ChunkCheck.load`); returns the summary statistics.

    Raises:
        StaleChunks: naming every chunk that fails its check; no output file is replaced.
    """
    layout = check.layout(source.chunk_size)
    keys = [k for k in (*RESULT_KEYS, "rot_err_deg", "targets") if k in layout]
    hist = _Histogram()
    n_success = 0
    iterations_sum = 0
    err_max = 0.0
    solve_time_s = 0.0
    stale: list[int] = []
    with ExitStack() as stack:
        files = {}
        for key in keys:
            shape, descr = layout[key]
            tmp = stack.enter_context(atomic_path(out / f"{key}.npy"))
            f = stack.enter_context(tmp.open("wb"))
            header = {
                "descr": descr,
                "fortran_order": False,
                "shape": (source.n_rows, *shape[1:]),
            }
            np.lib.format.write_array_header_2_0(f, header)
            files[key] = f
        for i in range(n_chunks):
            arrays = check.load(out, i, source.chunk(i))
            if arrays is None:
                stale.append(i)
            if stale:  # nothing will be written: only the checks of the rest are worth doing
                continue
            for key in keys:
                files[key].write(np.ascontiguousarray(arrays[key]).tobytes())
            hist.add(arrays["err_mm"])
            n_success += int(arrays["success"].sum())
            iterations_sum += int(arrays["iterations"].sum())
            err_max = max(err_max, float(arrays["err_mm"].max()))
            solve_time_s += float(arrays["time_s"])
        if stale:
            raise StaleChunks(stale)  # inside the stack: the temporary outputs are dropped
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

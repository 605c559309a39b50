"""The chunk files of a batch run (its record, ``batch.json``, is `ikml.batch.record`'s).

A chunk file proves that it belongs to its place before it is resumed or assembled: it holds
its index, a digest of the input rows it solved and a digest of the run's settings (the
record), and its q must be finite and reproduce its own errors and success flags by FK. A file
that is missing, unreadable (flipped bytes, truncated, not an npz), of another place, run or
input, or whose q does not solve the rows it marks solved is not finished: it is solved again.
The FK re-check runs once per content: a file this run wrote, or checked on resume, is not
re-checked on assembly while its members' CRC-32s are the ones it had.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import zipfile
import zlib
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ikml.files import atomic_path, remove_stale
from ikml.robot import Robot

__all__ = [
    "FORMAT_VERSION",
    "OUTPUT_FILES",
    "RESULT_KEYS",
    "ChunkCheck",
    "chunk_path",
    "finished",
    "read_chunk",
    "rows_digest",
    "settings_digest",
    "write_chunk",
]

log = logging.getLogger(__name__)

# 2: chunks carry index, rows_sha256 and settings_sha256
FORMAT_VERSION = 2
RESULT_KEYS = ("q", "err_mm", "success", "iterations")
OUTPUT_FILES = (*RESULT_KEYS, "rot_err_deg", "targets")
_PROOF_KEYS = ("index", "rows_sha256", "settings_sha256")
_DIGEST = np.dtype("<U64")
# slack of the FK re-check: the solver's errors are the float64 FK of this very q, so only
# rounding between FK formulations (~1e-13 mm) separates them; a tampered q is off by mm
_ERR_ABS_MM, _ERR_REL = 1e-6, 1e-9


def chunk_path(out: Path, index: int) -> Path:
    return out / "chunks" / f"{index:08d}.npz"


def rows_digest(rows: np.ndarray) -> str:
    """SHA-256 of a chunk's input rows (m, 3) or (m, 4, 4) as float64, shape included."""
    a = np.ascontiguousarray(rows, dtype=np.float64)
    h = hashlib.sha256(repr(a.shape).encode())
    h.update(a.tobytes())
    return h.hexdigest()


def settings_digest(manifest: dict[str, Any]) -> str:
    """SHA-256 of a run's settings: its manifest (the record without ``complete`` and what the
    finished run's outputs must be)."""
    settings = {k: v for k, v in manifest.items() if k != "complete"}
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


def write_chunk(
    out: Path, index: int, arrays: dict[str, np.ndarray], rows_sha256: str, settings_sha256: str
) -> None:
    """Write chunk ``index`` atomically, with its proof of place."""
    proof = {
        "index": np.int64(index),
        "rows_sha256": np.array(rows_sha256, dtype=_DIGEST),
        "settings_sha256": np.array(settings_sha256, dtype=_DIGEST),
    }
    with atomic_path(chunk_path(out, index)) as tmp, tmp.open("wb") as f:
        np.savez(f, **arrays, **proof)


def _headers(path: Path) -> tuple[dict[str, tuple[tuple[int, ...], np.dtype]], tuple]:
    """(shape, dtype) of every array in an npz from its headers alone (no data read), and the
    CRC-32 of every member from the zip's directory."""
    layout = {}
    with zipfile.ZipFile(path) as z:
        crcs = tuple(sorted((info.filename, info.CRC) for info in z.infolist()))
        for name in z.namelist():
            with z.open(name) as f:
                version = np.lib.format.read_magic(f)
                read = (
                    np.lib.format.read_array_header_1_0
                    if version == (1, 0)
                    else np.lib.format.read_array_header_2_0
                )
                shape, _, dtype = read(f)
                layout[name.removesuffix(".npy")] = (tuple(shape), dtype)
    return layout, crcs


# what reading a damaged npz raises: bad zip structure or CRC, bad npy header, short data
_DAMAGED = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)


def read_chunk(
    path: Path, layout: dict[str, tuple[tuple[int, ...], str]]
) -> tuple[dict[str, np.ndarray], tuple] | None:
    """The arrays of a chunk file whose headers match ``layout`` ({key: (shape, dtype)}) key
    for key, and its members' CRC-32s; or None (logged) when it is missing, damaged or laid out
    otherwise. The headers are checked before any data is read, so a damaged header cannot ask
    for a huge array; reading the data checks it against the CRCs."""
    if not path.is_file():
        return None
    try:
        found, crcs = _headers(path)
        want = {k: (tuple(s), np.dtype(d)) for k, (s, d) in layout.items()}
        if found != want:
            log.warning("chunk %s does not hold the arrays of its place; solving it again", path)
            return None
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}, crcs
    except _DAMAGED as exc:
        log.warning("chunk %s is unreadable (%s); solving it again", path, exc)
        return None


class ChunkCheck:
    """Checks that a chunk file belongs to its place in this run (see the module).

    Args:
        robot: the run's arm (for the FK re-check).
        settings_sha256: `settings_digest` of the run's record.
        tol_mm, rot_tol_deg: the run's success thresholds.
        row_shape: (3,) positions or (4, 4) poses. sampled: the chunks carry their targets.
    """

    def __init__(
        self,
        robot: Robot,
        settings_sha256: str,
        tol_mm: float,
        rot_tol_deg: float,
        row_shape: tuple[int, ...],
        sampled: bool,
    ) -> None:
        self.robot, self.settings_sha256 = robot, settings_sha256
        self.tol_mm, self.rot_tol_deg = float(tol_mm), float(rot_tol_deg)
        self.row_shape, self.sampled = tuple(row_shape), bool(sampled)
        # member CRC-32s of the chunk files whose content this run wrote or FK-checked
        self._known: dict[int, tuple] = {}

    def layout(self, m: int) -> dict[str, tuple[tuple[int, ...], str]]:
        """{key: (shape, dtype)} of a chunk file of m rows."""
        layout = {
            "q": ((m, self.robot.dof), "<f8"),
            "err_mm": ((m,), "<f8"),
            "success": ((m,), "|b1"),
            "iterations": ((m,), "<i8"),
            "time_s": ((), "<f8"),
            "index": ((), "<i8"),
            "rows_sha256": ((), _DIGEST.str),
            "settings_sha256": ((), _DIGEST.str),
        }
        if self.row_shape == (4, 4):
            layout["rot_err_deg"] = ((m,), "<f8")
        if self.sampled:
            layout["targets"] = ((m, *self.row_shape), "<f8")
        return layout

    def note(self, out: Path, index: int) -> None:
        """Chunk ``index`` was just written by this run from the solver's own results: its
        content needs no FK re-check while it stays byte for byte the same."""
        try:
            self._known[index] = _headers(chunk_path(out, index))[1]
        except _DAMAGED:  # unreadable already: `load` will say so
            self._known.pop(index, None)

    def load(self, out: Path, index: int, rows: np.ndarray) -> dict[str, np.ndarray] | None:
        """The arrays of chunk ``index`` if it is readable and proves its place for ``rows``
        (m, *row_shape) float64, else None (logged with the reason). The FK re-check runs once
        per content: not again for a file this run wrote (`note`) or checked before, unless
        its bytes changed since."""
        path = chunk_path(out, index)
        read = read_chunk(path, self.layout(rows.shape[0]))
        if read is None:
            return None
        arrays, crcs = read
        reason = self.mismatch(arrays, index, rows, fk=self._known.get(index) != crcs)
        if reason is not None:
            log.warning("chunk %s %s; solving it again", path, reason)
            self._known.pop(index, None)
            return None
        self._known[index] = crcs
        return arrays

    def mismatch(
        self, arrays: dict[str, np.ndarray], index: int, rows: np.ndarray, fk: bool = True
    ) -> str | None:
        """Why ``arrays`` are not chunk ``index`` of this run for ``rows`` (with ``fk``: or
        why their q does not reproduce their errors and success flags), or None."""
        if int(arrays["index"]) != index:
            return f"is chunk {int(arrays['index'])}, not chunk {index}"
        if str(arrays["settings_sha256"]) != self.settings_sha256:
            return "belongs to a run with other settings"
        if str(arrays["rows_sha256"]) != rows_digest(rows):
            return "was solved for other input rows"
        if self.sampled and not np.array_equal(arrays["targets"], rows):
            return "holds other targets than its sampler draws"
        time_s = float(arrays["time_s"])
        if not (math.isfinite(time_s) and time_s >= 0):
            return f"reports a solve time of {time_s} s"
        return self.results_mismatch(arrays, rows) if fk else None

    def results_mismatch(self, arrays: dict[str, np.ndarray], rows: np.ndarray) -> str | None:
        """Why the results ``arrays`` (q (m, n) [rad], err_mm (m,), success (m,), iterations
        (m,), [rot_err_deg (m,)]) are not what solving ``rows`` gave, or None: q must be finite
        (no solver returns NaN; a failed row keeps its best finite q) and reproduce the errors
        by float64 FK, and every row marked solved must meet the tolerances and the limits."""
        from ikml.scoring import pose_errors  # the compiled FK: loaded by the first check only

        q_np = arrays["q"]
        if not np.isfinite(q_np).all():
            row = int(np.flatnonzero(~np.isfinite(q_np).all(axis=1))[0])
            return f"holds a non-finite q in row {row}"
        if (arrays["iterations"] < 0).any():
            row = int(np.flatnonzero(arrays["iterations"] < 0)[0])
            return f"reports {int(arrays['iterations'][row])} iterations for row {row}"
        q = torch.from_numpy(np.ascontiguousarray(q_np))
        err_m, rot_rad = pose_errors(self.robot, q, torch.from_numpy(rows))
        err_mm = err_m.numpy() * 1e3
        reason = _differs("err_mm", arrays["err_mm"], err_mm)
        if reason is not None:
            return reason
        ok = err_mm < self.tol_mm * (1 + _ERR_REL) + _ERR_ABS_MM
        if rot_rad is not None:
            rot_deg = np.degrees(rot_rad.numpy())
            reason = _differs("rot_err_deg", arrays["rot_err_deg"], rot_deg)
            if reason is not None:
                return reason
            ok &= rot_deg < self.rot_tol_deg * (1 + _ERR_REL) + _ERR_ABS_MM
        ok &= self.robot.within_limits(q).numpy()
        claimed = arrays["success"]
        if (claimed & ~ok).any():
            row = int(np.flatnonzero(claimed & ~ok)[0])
            return f"marks row {row} solved, but its q misses the target or a limit"
        return None


def _differs(name: str, stored: np.ndarray, fk: np.ndarray) -> str | None:
    """Why the ``stored`` errors are not the ``fk`` ones (finite: from a finite q), or None."""
    same = np.abs(stored - fk) <= _ERR_ABS_MM + _ERR_REL * np.abs(fk)  # False for NaN
    if same.all():
        return None
    row = int(np.flatnonzero(~same)[0])
    return f"reports {name} {stored[row]:.6g} for row {row}, its q gives {fk[row]:.6g}"


def finished(
    out: Path,
    n_chunks: int,
    check: ChunkCheck,
    rows: Callable[[int], np.ndarray],
    indices: Iterable[int] | None = None,
) -> set[int]:
    """Indices of the chunks in ``out/chunks`` that prove their place (``rows(i)``: chunk i's
    input rows), of ``indices`` (default: all); removes the temp files a kill left."""
    done: set[int] = set()
    chunk_dir = out / "chunks"
    if not chunk_dir.is_dir():
        return done
    remove_stale(chunk_dir, ".*.tmp")  # a killed writer's; a live writer's are left alone
    for i in range(n_chunks) if indices is None else sorted(indices):
        if chunk_path(out, i).is_file() and check.load(out, i, rows(i)) is not None:
            done.add(i)
    return done

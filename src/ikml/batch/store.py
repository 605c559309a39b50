"""The output folder of a batch run: its record (``batch.json``) and its chunk files.

A chunk file proves that it belongs to its place before it is resumed or assembled: it holds
its index, a digest of the input rows it solved and a digest of the run's settings (the
record), and its q must reproduce its own errors and success flags by FK. A file that is
missing, unreadable (flipped bytes, truncated, not an npz), of another place, run or input,
or whose q does not solve the rows it marks solved is not finished: it is solved again.
The FK re-check runs once per content: a file this run wrote, or checked on resume, is not
re-checked on assembly while its members' CRC-32s are the ones it had.
"""

from __future__ import annotations

import hashlib
import json
import logging
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ikml.files import atomic_path, remove_stale, write_json_atomic
from ikml.robot import Robot

__all__ = [
    "FORMAT_VERSION",
    "OUTPUT_FILES",
    "RESULT_KEYS",
    "ChunkCheck",
    "check_record",
    "chunk_path",
    "finished",
    "read_chunk",
    "rows_digest",
    "settings_digest",
    "write_chunk",
    "write_record",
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
    """SHA-256 of a run's settings: its record without the ``complete`` flag."""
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
        return self._fk_mismatch(arrays, rows) if fk else None

    def _fk_mismatch(self, arrays: dict[str, np.ndarray], rows: np.ndarray) -> str | None:
        """Why q does not reproduce the chunk's errors and success flags, or None."""
        from ikml.scoring import pose_errors  # the compiled FK: loaded by the first check only

        q = torch.from_numpy(np.ascontiguousarray(arrays["q"]))
        err_m, rot_rad = pose_errors(self.robot, q, torch.from_numpy(rows))
        err_mm = err_m.numpy() * 1e3
        stored = arrays["err_mm"]
        same = np.abs(stored - err_mm) <= _ERR_ABS_MM + _ERR_REL * np.abs(err_mm)
        same |= np.isnan(stored) & np.isnan(err_mm)
        if not same.all():
            row = int(np.flatnonzero(~same)[0])
            return f"reports err_mm {stored[row]:.6g} for row {row}, its q gives {err_mm[row]:.6g}"
        ok = err_mm < self.tol_mm * (1 + _ERR_REL) + _ERR_ABS_MM
        if rot_rad is not None:
            ok &= np.degrees(rot_rad.numpy()) < self.rot_tol_deg * (1 + _ERR_REL) + _ERR_ABS_MM
        ok &= self.robot.within_limits(q).numpy()
        claimed = arrays["success"]
        if (claimed & ~ok).any():
            row = int(np.flatnonzero(claimed & ~ok)[0])
            return f"marks row {row} solved, but its q misses the target or a limit"
        return None


def finished(
    out: Path, n_chunks: int, check: ChunkCheck, rows: Callable[[int], np.ndarray]
) -> set[int]:
    """Indices of the chunks in ``out/chunks`` that prove their place (``rows(i)``: chunk i's
    input rows); removes the temp files a kill left."""
    done: set[int] = set()
    chunk_dir = out / "chunks"
    if not chunk_dir.is_dir():
        return done
    remove_stale(chunk_dir, ".*.tmp")  # a killed writer's; a live writer's are left alone
    for i in range(n_chunks):
        if chunk_path(out, i).is_file() and check.load(out, i, rows(i)) is not None:
            done.add(i)
    return done


def _ours(out: Path) -> list[Path]:
    return [out / f"{k}.npy" for k in OUTPUT_FILES] + [out / "summary.json", out / "chunks"]


def _has_chunks(out: Path) -> bool:
    return (out / "chunks").is_dir() and any((out / "chunks").glob("*.npz"))


def check_record(out: Path, manifest: dict, overwrite: bool) -> bool:
    """Check ``out`` against the run ``manifest`` (nothing is written but what ``overwrite``
    discards); returns True when it holds a finished run of this manifest.

    A record of other settings refuses the run, unless it is of a run that never finished a
    chunk (it stopped on a bad input, or was killed early): nothing of it is lost by
    replacing it.
    """
    path = out / "batch.json"
    if out.exists() and not out.is_dir():
        raise ValueError(f"batch.output {str(out)!r} exists and is not a directory")
    if overwrite:
        for p in _ours(out):
            if p.is_dir():
                for child in p.glob("*.npz"):
                    child.unlink()
            elif p.exists():
                p.unlink()
        path.unlink(missing_ok=True)
    if path.is_file():
        old = json.loads(path.read_text())
        differ = sorted(k for k in manifest if k != "complete" and old.get(k) != manifest[k])
        if not differ:
            return bool(old.get("complete"))
        produced = old.get("complete") or _has_chunks(out)
        produced = produced or any(p.exists() for p in _ours(out) if p.name != "chunks")
        if produced:
            raise ValueError(
                f"batch.output {str(out)!r} holds a run with other settings ({', '.join(differ)} "
                "differ); use another batch.output, or batch.overwrite=true to start over"
            )
        log.info("replacing the record of a run in %s that finished no chunk", out)
        return False
    clash = [p.name for p in _ours(out) if p.exists()]
    if clash:
        raise ValueError(
            f"batch.output {str(out)!r} holds {clash} but no batch.json: not an ikml.batch "
            "output; use another directory"
        )
    return False


def write_record(out: Path, manifest: dict, complete: bool) -> None:
    """Write ``out/batch.json``: what the run is, and whether it finished."""
    write_json_atomic(out / "batch.json", {**manifest, "complete": bool(complete)})

"""The record of a batch run (``DIR/batch.json``): read and checked as a schema, compared with
the run asked for, written atomically, and how ``batch.overwrite=true`` starts a folder over.

The record holds the run's settings (what `ikml.batch.store.settings_digest` proves chunks
against) and, once the run finished, what its outputs must be: per output file its shape, dtype
and SHA-256, per chunk the SHA-256 of its rows in all outputs and its solve time, and the
SHA-256 of ``summary.json``. A rerun re-checks the outputs against these (`ikml.batch.verify`).
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ikml.batch.store import OUTPUT_FILES
from ikml.files import glob_escape, write_json_atomic

__all__ = ["check_record", "read_record", "start_over", "write_record"]

log = logging.getLogger(__name__)

RECORD = "batch.json"
SUMMARY = "summary.json"
# a record is a few kB plus ~100 B per chunk; anything far larger is not one
_MAX_RECORD_BYTES = 1 << 30
_HEX64 = re.compile(r"[0-9a-f]{64}")
_CHUNK_NAME = re.compile(r"\d{8}\.npz")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (_is_int(v) or isinstance(v, float)) and math.isfinite(v)


def _is_hex(v: Any) -> bool:
    return isinstance(v, str) and _HEX64.fullmatch(v) is not None


def _output_entry(v: Any) -> str | None:
    if not isinstance(v, dict):
        return "an object {sha256, shape, dtype}"
    if not _is_hex(v.get("sha256")):
        return "an object whose sha256 is 64 hex digits"
    shape = v.get("shape")
    if not (isinstance(shape, list) and all(_is_int(s) and s >= 0 for s in shape)):
        return "an object whose shape is a list of integers >= 0"
    if not isinstance(v.get("dtype"), str):
        return "an object whose dtype is a string"
    return None


def _outputs(v: Any) -> str | None:
    if not isinstance(v, dict):
        return "an object {output name: {sha256, shape, dtype}}"
    for name, entry in v.items():
        if name not in OUTPUT_FILES:
            return f"an object keyed by output names {list(OUTPUT_FILES)}, not {_short(name)}"
        problem = _output_entry(entry)
        if problem is not None:
            return f"an object whose {name!r} is {problem}"
    return None


def _kind(test: Callable[[Any], bool], what: str) -> Callable[[Any], str | None]:
    return lambda v: None if test(v) else what


# every field a record may hold, and what it must be; a record lacking some (of an older
# version, or of a run stopped early) is compared field by field, so it differs, never passes
_SCHEMA: dict[str, Callable[[Any], str | None]] = {
    "format_version": _kind(_is_int, "an integer"),
    "input": _kind(lambda v: isinstance(v, dict), "an object"),
    "row_shape": _kind(
        lambda v: isinstance(v, list) and all(_is_int(s) and s > 0 for s in v),
        "a list of positive integers",
    ),
    "robot": _kind(lambda v: isinstance(v, str), "a string"),
    "robot_hash": _kind(lambda v: isinstance(v, str), "a string"),
    "method": _kind(lambda v: isinstance(v, dict), "an object"),
    "chunk_size": _kind(lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "n_chunks": _kind(lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "seed": _kind(_is_int, "an integer"),
    "tol_mm": _kind(_is_number, "a finite number"),
    "rot_tol_deg": _kind(_is_number, "a finite number"),
    "complete": _kind(lambda v: isinstance(v, bool), "true or false"),
    "outputs": _outputs,
    "chunk_sha256": _kind(
        lambda v: isinstance(v, list) and all(_is_hex(h) for h in v),
        "a list of SHA-256 hex digests",
    ),
    "chunk_time_s": _kind(
        lambda v: isinstance(v, list) and all(_is_number(t) and t >= 0 for t in v),
        "a list of finite numbers >= 0",
    ),
    "summary_sha256": _kind(_is_hex, "a SHA-256 hex digest"),
}


def _invalid(path: Path, problem: str) -> ValueError:
    return ValueError(
        f"{str(path)!r} is not a valid ikml.batch record: {problem}; fix or remove it, or pass "
        "batch.overwrite=true to start this folder over"
    )


def read_record(out: Path) -> dict[str, Any] | None:
    """``out/batch.json`` checked against the record's schema, or None when there is none.

    Raises:
        ValueError: naming the file and the first bad field (or why it is no JSON object).
    """
    path = out / RECORD
    if not path.exists() and not path.is_symlink():
        return None
    if not path.is_file():
        raise _invalid(path, "it is not a regular file")
    if path.stat().st_size > _MAX_RECORD_BYTES:
        raise _invalid(path, f"it is larger than {_MAX_RECORD_BYTES} bytes")
    try:
        record = json.loads(path.read_bytes().decode("utf-8"))
    except (ValueError, RecursionError) as exc:  # JSONDecodeError and UnicodeDecodeError
        raise _invalid(path, f"not JSON ({type(exc).__name__}: {exc})") from None
    if not isinstance(record, dict):
        raise _invalid(path, f"it holds a JSON {type(record).__name__}, not an object")
    for field, check in _SCHEMA.items():
        if field in record:
            problem = check(record[field])
            if problem is not None:
                raise _invalid(
                    path, f"field {field!r} must be {problem}, got {_short(record[field])}"
                )
    return record


def _our_names() -> list[str]:
    return [*(f"{k}.npy" for k in OUTPUT_FILES), SUMMARY, RECORD]


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        raise ValueError(
            f"{str(path)!r} is a directory where ikml.batch writes a file; it is not the "
            "batch stage's to remove: move it away"
        )
    path.unlink(missing_ok=True)


def start_over(out: Path) -> None:
    """Remove every file of a batch run from ``out`` (``batch.overwrite=true``), whatever state
    the run left: its outputs, ``summary.json``, ``batch.json``, ``chunks/<index>.npz`` and the
    temp files of their writers. Nothing else is touched: a file of another name stays, and so
    does ``chunks/`` while it holds one."""
    for name in _our_names():
        _remove(out / name)
        for tmp in out.glob(f".{glob_escape(name)}.*.tmp"):
            _remove(tmp)
    chunks = out / "chunks"
    if chunks.is_symlink() or (chunks.exists() and not chunks.is_dir()):
        chunks.unlink()  # the entry at the stage's name only, never what a link points to
    elif chunks.is_dir():
        for entry in chunks.iterdir():
            name = entry.name
            ours = _CHUNK_NAME.fullmatch(name) or (
                name.startswith(".") and name.endswith(".tmp") and _CHUNK_NAME.match(name[1:])
            )
            if ours and not (entry.is_dir() and not entry.is_symlink()):
                entry.unlink()
        try:
            chunks.rmdir()
        except OSError:  # holds files that are not ours
            log.warning("kept %s: it holds files that ikml.batch did not write", chunks)


def _has_chunks(out: Path) -> bool:
    return (out / "chunks").is_dir() and any((out / "chunks").glob("*.npz"))


def check_record(out: Path, manifest: dict, overwrite: bool) -> dict[str, Any] | None:
    """Check ``out`` against the run ``manifest`` (nothing is written but what ``overwrite``
    discards); returns the record when it is of a finished run of this manifest, else None.

    A record of other settings refuses the run, unless it is of a run that never finished a
    chunk (it stopped on a bad input, or was killed early): nothing of it is lost by
    replacing it.

    Raises:
        ValueError: a record of other settings next to its results, a record that fails its
            schema, or results of no record (`start_over` with ``overwrite``).
    """
    if out.exists() and not out.is_dir():
        raise ValueError(f"batch.output {str(out)!r} exists and is not a directory")
    if overwrite:
        start_over(out)
        return None
    old = read_record(out)
    outputs = [out / name for name in _our_names() if name != RECORD]
    if old is not None:
        differ = sorted(k for k in manifest if k != "complete" and old.get(k) != manifest[k])
        if not differ:
            return old if old.get("complete") else None
        produced = old.get("complete") or _has_chunks(out) or any(p.exists() for p in outputs)
        if produced:
            raise ValueError(
                f"batch.output {str(out)!r} holds a run with other settings ({', '.join(differ)} "
                "differ); use another batch.output, or batch.overwrite=true to start over"
            )
        log.info("replacing the record of a run in %s that finished no chunk", out)
        return None
    # an empty chunks/ is what an interrupted start-over leaves: nothing to keep
    clash = [p.name for p in outputs if p.exists()] + (["chunks"] if _has_chunks(out) else [])
    if clash:
        raise ValueError(
            f"batch.output {str(out)!r} holds {clash} but no {RECORD}: not an ikml.batch "
            "output; use another directory, or batch.overwrite=true to remove them"
        )
    return None


def write_record(
    out: Path, manifest: dict, complete: bool, outputs: dict[str, Any] | None = None
) -> None:
    """Write ``out/batch.json``: what the run is, whether it finished, and (``outputs``: the
    assembly's `ikml.batch.assemble.Assembled.record`) what its outputs must be."""
    write_json_atomic(out / RECORD, {**manifest, **(outputs or {}), "complete": bool(complete)})

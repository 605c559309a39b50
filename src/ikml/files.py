"""Files that are never half-written: temp file + rename, CSV tables upserted by key under a lock,
and the leftovers of killed writers recognised and removed by the next run.

Every temporary name carries its writer's tag (a host digest and the process id), so a later run
can tell a dead writer's leftover from a live writer's work in progress: on the same host a
leftover is stale once its process is gone; an untagged one, or one from another host, once it is
older than `STALE_AFTER_S`.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
import shutil
import socket
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = [
    "STALE_AFTER_S",
    "atomic_path",
    "file_lock",
    "file_sha256",
    "glob_escape",
    "is_stale",
    "remove_stale",
    "upsert_csv",
    "write_content_addressed",
    "write_json_atomic",
    "writer_tag",
]

STALE_AFTER_S = 3600.0
# the tag is its own "."- or "-"-delimited part of a name
_TAG = re.compile(r"(?:^|[.-])([0-9a-f]{6})-(\d+)(?=[.-]|$)")
_LOCK_TIMEOUT_S = 600.0


def _host_digest() -> str:
    return hashlib.sha256(socket.gethostname().encode()).hexdigest()[:6]


def writer_tag() -> str:
    """``<host digest>-<pid>``: what temporary names carry to identify their writer."""
    return f"{_host_digest()}-{os.getpid()}"


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    except OSError:
        return True
    return True


def is_stale(path: Path, max_age_s: float = STALE_AFTER_S) -> bool:
    """Whether the temporary ``path`` was left by a writer that is gone (see the module doc)."""
    match = _TAG.search(path.name)
    # os.kill(pid, 0) probes a process on POSIX only (on Windows signal 0 is a Ctrl-C)
    if match and match.group(1) == _host_digest() and os.name == "posix":
        return not _pid_alive(int(match.group(2)))
    try:
        age_s = time.time() - path.lstat().st_mtime
    except FileNotFoundError:
        return False
    return age_s > max_age_s


def remove_stale(folder: Path, pattern: str) -> list[Path]:
    """Delete the stale entries (files or folders) of ``folder`` matching the glob ``pattern``;
    returns what was removed. Entries of live writers are left alone."""
    removed = []
    if not folder.is_dir():
        return removed
    for entry in folder.glob(pattern):
        if not is_stale(entry):
            continue
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except FileNotFoundError:  # another run cleaned it first
            continue
        removed.append(entry)
    return removed


def glob_escape(name: str) -> str:
    """``name`` with glob metacharacters escaped."""
    return re.sub(r"([*?\[])", r"[\1]", name)


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    Temporary files of dead writers of the same ``path`` are removed first."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path.parent, f".{glob_escape(path.name)}.*.tmp")
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.{writer_tag()}.", suffix=".tmp", dir=path.parent
    )
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp makes 0600 files; give the result the permissions a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_content_addressed(
    folder: str | os.PathLike, stem: str, suffix: str, write: Callable[[Path], None]
) -> tuple[str, str]:
    """Write a file through ``write(tmp_path)`` and name it after its content:
    ``<stem>.<first 12 hex of its SHA-256><suffix>`` in ``folder``. Returns (name, sha256).

    A new version never replaces an old one in place, so whatever refers to the old name stays
    valid until it is pointed elsewhere."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    remove_stale(folder, f".{glob_escape(stem)}*.tmp")
    fd, tmp = tempfile.mkstemp(prefix=f".{stem}{suffix}.{writer_tag()}.", suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        write(Path(tmp))
        digest = file_sha256(tmp)
        name = f"{stem}.{digest[:12]}{suffix}"
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, folder / name)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return name, digest


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` via temp file + os.replace."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


@contextmanager
def file_lock(path: str | os.PathLike, timeout_s: float = _LOCK_TIMEOUT_S) -> Iterator[None]:
    """Hold an exclusive inter-process lock tied to ``path`` (the lock file is the hidden
    ``.<name>.lock`` beside it; the OS releases it when a holder dies)."""
    from filelock import FileLock, Timeout

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(path.with_name(f".{path.name}.lock")), timeout=timeout_s)
    try:
        with lock:
            yield
    except Timeout as exc:
        raise OSError(f"could not lock {path} within {timeout_s:.0f} s: {exc}") from exc


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def upsert_csv(
    path: str | os.PathLike,
    row: dict[str, Any],
    key: Sequence[str],
    columns: Sequence[str],
    key_defaults: dict[str, str] | None = None,
) -> None:
    """Insert ``row`` into the CSV table at ``path``, replacing the row with the same ``key``
    values; columns are ``columns`` in that order. Read-modify-write under `file_lock`, so
    concurrent writers never lose each other's rows; written atomically. ``key_defaults``: the
    value a key column has in rows written before it existed (empty there)."""
    path = Path(path)
    defaults = key_defaults or {}

    def key_of(r: dict[str, Any]) -> tuple:
        return tuple(str(r.get(k) or defaults.get(k, "")) for k in key)

    with file_lock(path):
        rows: list[dict[str, Any]] = []
        if path.is_file():
            with path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f) if key_of(r) != key_of(row)]
        rows.append({c: row.get(c, "") for c in columns})
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
        with atomic_path(path) as tmp:
            tmp.write_text(buf.getvalue())

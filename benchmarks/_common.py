"""What the benchmark scripts share (run as ``python benchmarks/<script>.py``: this folder is on
``sys.path``)."""

from __future__ import annotations

import datetime
import os
import shlex
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = ["core_hog", "run_meta", "write_result"]

REPO = Path(__file__).resolve().parents[1]


@contextmanager
def core_hog(enabled: bool = True):
    """A background process busy on one core for the duration of the block: a user's machine
    is never idle, and a figure that only holds on a quiet one does not hold."""
    if not enabled:
        yield
        return
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    time.sleep(0.5)
    try:
        yield
    finally:
        proc.kill()
        proc.wait()


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                             text=True, timeout=10, check=True)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine() or "unknown"


def _command() -> str:
    argv = list(sys.argv)
    if argv:
        script = Path(argv[0]).resolve()
        if script.is_relative_to(REPO):
            argv[0] = str(script.relative_to(REPO))
    return shlex.join(["python", *argv])


def run_meta() -> dict[str, Any]:
    """Where a figure comes from: the command that measured it, the commit, the machine (CPU
    model and core count) and the date, so the docs' performance page can say so."""
    return {
        "command": _command(),
        "commit": _commit(),
        "machine": {"cpu": _cpu_model(), "cores": os.cpu_count()},
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def write_result(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write a benchmark's result as JSON atomically, its ``meta`` block gaining `run_meta`
    (the run's own keys kept beside it; the standard ones win). Returns the path."""
    from ikml.files import write_json_atomic

    if not isinstance(payload, dict):
        raise TypeError(f"payload must be a dict, got {type(payload).__name__}")
    out = Path(path)
    meta = {**(payload.get("meta") or {}), **run_meta()}
    write_json_atomic(out, {**payload, "meta": meta})
    return out

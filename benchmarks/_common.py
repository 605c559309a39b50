"""What the benchmark scripts share (run as ``python benchmarks/<script>.py``: this folder is on
``sys.path``)."""

from __future__ import annotations

import subprocess
import sys
import time
from contextlib import contextmanager

__all__ = ["core_hog"]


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

"""Compiled CPU kernels (numba) and the one thread policy of the kernel and torch paths.

numba is imported only when a kernel is first used, so ``import ikml`` stays light. Compiled code
is cached on disk (numba's ``cache=True``, in ``__pycache__`` beside these files, or
``$NUMBA_CACHE_DIR``): the first call after an install compiles (seconds); later processes load it.

Thread policy (`threads_for`), the same for the compiled kernel and torch's intra-op threads:

1. an explicit count (a solver's ``threads`` option) wins;
2. else ``$IKML_NUM_THREADS``;
3. else: batches below `PARALLEL_MIN_ROWS` rows run on one thread, larger ones on every physical
   core this process may use.

Small batches stay on one thread because waking a pool costs more than they take, and because on a
busy machine a pool's threads wait on each other at every barrier: torch's default two intra-op
threads, with one other process busy on a core, make small ops 10-50x slower.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from functools import lru_cache

__all__ = [
    "PARALLEL_MIN_ROWS",
    "available",
    "physical_cores",
    "require",
    "run_chunks",
    "threads_for",
    "torch_threads",
]

PARALLEL_MIN_ROWS = 256
_ENV = "IKML_NUM_THREADS"


@lru_cache(maxsize=1)
def available() -> bool:
    """Whether numba imports (the compiled backend can run)."""
    try:
        import numba  # noqa: F401
    except Exception:  # an ImportError, or numba refusing this numpy
        return False
    return True


def require(who: str) -> None:
    """ValueError naming the fix when numba is missing."""
    if not available():
        raise ValueError(
            f"{who}: backend 'kernel' needs numba (pip install numba), or use backend='torch'"
        )


@lru_cache(maxsize=1)
def physical_cores() -> int:
    """Physical cores among the CPUs this process may run on (hyper-threads counted once)."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return max(1, (os.cpu_count() or 2) // 2)
    cores = set()
    for cpu in cpus:
        base = f"/sys/devices/system/cpu/cpu{cpu}/topology/"
        try:
            with open(base + "physical_package_id") as f1, open(base + "core_id") as f2:
                cores.add((f1.read().strip(), f2.read().strip()))
        except OSError:
            cores.add(("?", str(cpu)))
    return max(1, len(cores))


def _env_threads() -> int | None:
    raw = os.environ.get(_ENV)
    if raw is None or raw.strip() == "":
        return None
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"${_ENV} must be a positive integer, got {raw!r}") from None
    if value < 1:
        raise ValueError(f"${_ENV} must be a positive integer, got {raw!r}")
    return value


def threads_for(n_rows: int, requested: int | None = None) -> int:
    """Threads for a batch of ``n_rows`` rows under the policy above."""
    if n_rows <= 1:  # nothing to split
        return 1
    if requested is not None:
        return int(requested)
    env = _env_threads()
    if env is not None:
        return env
    return 1 if n_rows < PARALLEL_MIN_ROWS else physical_cores()


@contextmanager
def torch_threads(n: int):
    """Run a block with ``n`` torch intra-op threads, restoring the caller's count after."""
    import torch

    before = torch.get_num_threads()
    if n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool(n: int) -> ThreadPoolExecutor:
    """A process-wide pool of at least n threads, made on first use (never at import)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < n:
            old, _POOL = _POOL, ThreadPoolExecutor(max_workers=n, thread_name_prefix="ikml")
            if old is not None:
                old.shutdown(wait=False)
        return _POOL


def run_chunks(fn: Callable[[int, int], None], n_rows: int, n_threads: int) -> None:
    """Call ``fn(lo, hi)`` over consecutive chunks of ``range(n_rows)`` on ``n_threads`` threads.

    ``fn`` must release the GIL (the kernels are ``nogil``) and write disjoint outputs. Chunks are
    handed out one at a time to whichever thread is free, so a thread that shares its core with
    another process simply takes fewer: there is no barrier per chunk, only one at the end.
    """
    if n_threads <= 1 or n_rows < 2:
        fn(0, n_rows)
        return
    n_chunks = min(n_rows, 8 * n_threads)
    bounds = [i * n_rows // n_chunks for i in range(n_chunks + 1)]
    lock = threading.Lock()
    next_chunk = [0]

    def worker() -> None:
        while True:
            with lock:
                c = next_chunk[0]
                next_chunk[0] += 1
            if c >= n_chunks:
                return
            fn(bounds[c], bounds[c + 1])

    # the calling thread works too: one thread fewer to wake, and no idle wait in the caller
    futures = [_pool(n_threads - 1).submit(worker) for _ in range(n_threads - 1)]
    try:
        worker()
    finally:
        for f in futures:
            f.result()

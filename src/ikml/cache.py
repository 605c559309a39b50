"""The caches of things built per key: `KeyedCache` (solvers per config, kernel constants per
robot and tolerances), bounded and emptied whole when full, since its keys are few and cheap to
rebuild, and an unbounded cache keyed by user input would grow without end; and `LastProblem`,
the identity cache of the last small problem (`ikml.IK`'s repeated one-target calls)."""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any, Generic, TypeVar

__all__ = ["KeyedCache", "LastProblem"]

T = TypeVar("T")


class KeyedCache(Generic[T]):
    """``cache.get(key, make, *args)``: the value built for ``key``, building it by
    ``make(*args)`` on a miss. A None from ``make`` is returned and not kept (ask again later:
    a checkpoint not trained yet)."""

    def __init__(self, max_entries: int = 64) -> None:
        self.max_entries = max_entries
        self._items: dict[Hashable, T] = {}

    def get(self, key: Hashable, make: Callable[..., T | None], *args: Any) -> T | None:
        hit = self._items.get(key)
        if hit is None:
            hit = make(*args)
            if hit is not None:
                if len(self._items) >= self.max_entries:
                    self._items.clear()
                self._items[key] = hit
        return hit

    def clear(self) -> None:
        self._items.clear()

    def __len__(self) -> int:
        return len(self._items)


class LastProblem(Generic[T]):
    """The value built for the last small problem, found by identity: ``get(problem, dep)``
    returns it while the same objects come back, ``put(problem, value, dep)`` replaces it
    (``dep``: one more object the value was built from, a predictor; None if none).

    `ikml.IK` hands its solver the same stand-in problem on every call, so an identity check
    is all a repeated one-target call pays (a key lookup costs a good share of a solve). Only
    problems of at most ``max_targets`` targets are kept: this holds them alive, and a big
    batch's targets would stay in memory.
    """

    __slots__ = ("_dep", "_max", "_problem", "_value")

    def __init__(self, max_targets: int = 8) -> None:
        self._max = max_targets
        self._problem: Any = None
        self._dep: Any = None
        self._value: T | None = None

    def get(self, problem: Any, dep: Any = None) -> T | None:
        if problem is self._problem and dep is self._dep:
            return self._value
        return None

    def put(self, problem: Any, value: T, dep: Any = None) -> None:
        if problem.batch_size <= self._max:
            self._problem, self._value, self._dep = problem, value, dep

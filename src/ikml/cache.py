"""`KeyedCache`: the one cache of things built per key (solvers per config, kernel constants per
robot and tolerances). Bounded: emptied whole when full, since its keys are few and cheap to
rebuild, and an unbounded cache keyed by user input would grow without end."""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any, Generic, TypeVar

__all__ = ["KeyedCache"]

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

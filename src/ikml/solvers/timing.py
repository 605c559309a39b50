"""Wall-clock timing of solver stages that waits for queued CUDA work, so GPU times are real."""

from __future__ import annotations

import time

import torch

__all__ = ["Stopwatch"]


class Stopwatch:
    """Wall-clock timing that waits for queued CUDA work, so GPU times are real.

    ``with watch("key"): ...`` adds the block's time to ``times_s["key"]``.
    """

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.device = device
        self.times_s: dict[str, float] = {}
        self._open: list[list] = []  # [key, start] of the blocks being timed (they may nest)

    def __call__(self, key: str) -> Stopwatch:
        self._open.append([key, 0.0])
        return self

    def __enter__(self) -> Stopwatch:
        if self.cuda:
            torch.cuda.synchronize(self.device)
        self._open[-1][1] = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        if self.cuda:
            torch.cuda.synchronize(self.device)
        key, start = self._open.pop()
        self.times_s[key] = self.times_s.get(key, 0.0) + time.perf_counter() - start

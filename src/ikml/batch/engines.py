"""Engines decide where chunks are solved: `LocalEngine` in this process, `RayEngine` on Ray
actors. Both yield ``(index, arrays)`` as chunks finish, in any order."""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import asdict
from typing import Any

import numpy as np

from ikml.batch.solve import ChunkSolver, ChunkSpec
from ikml.extras import require

__all__ = ["LocalEngine", "RayEngine", "Task"]

Task = tuple[int, np.ndarray]  # (chunk index, its rows (m, 3) [m] or (m, 4, 4))


class LocalEngine:
    """Solve the chunks one after another in this process."""

    name = "local"

    def map(self, spec: ChunkSpec, tasks: Iterable[Task]) -> Iterator[tuple[int, dict]]:
        worker = ChunkSolver(spec)
        for index, targets in tasks:
            yield worker.solve(index, targets)


class RayEngine:
    """Solve the chunks on Ray actors, each holding one built solver.

    Without ``address`` a local Ray with ``num_workers · cpus_per_worker`` CPUs is started (and
    shut down after); ``address="auto"`` or ``"ray://head:10001"`` joins a running cluster. At
    most ``2 · num_workers`` chunks are in flight, so the driver's memory stays bounded.

    Args:
        address: a Ray cluster address, or None for a local Ray.
        num_workers: actors (parallel chunks).
        cpus_per_worker, gpus_per_worker: Ray resources per actor.
        threads_per_worker: torch intra-op threads per actor (1: the actors are the parallelism).
        runtime_env: a Ray runtime_env for the cluster's workers (e.g. ``pip: [ikml]``).
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        num_workers: int = 2,
        cpus_per_worker: float = 1,
        gpus_per_worker: float = 0,
        threads_per_worker: int | None = 1,
        runtime_env: dict | None = None,
    ) -> None:
        if int(num_workers) < 1:
            raise ValueError(f"engine.num_workers must be >= 1, got {num_workers}")
        self.address = address
        self.num_workers = int(num_workers)
        self.cpus_per_worker = float(cpus_per_worker)
        self.gpus_per_worker = float(gpus_per_worker)
        self.threads_per_worker = threads_per_worker
        self.runtime_env = dict(runtime_env) if runtime_env else None

    def map(self, spec: ChunkSpec, tasks: Iterable[Task]) -> Iterator[tuple[int, dict]]:
        ray = require("ray", "cluster", "engine=ray")
        from ray.util import ActorPool

        started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
            if self.runtime_env:
                kwargs["runtime_env"] = self.runtime_env
            if self.address:
                ray.init(address=self.address, **kwargs)
            else:
                cpus = max(1, math.ceil(self.num_workers * self.cpus_per_worker))
                ray.init(num_cpus=cpus, **kwargs)
            started = True
        actor_cls = ray.remote(num_cpus=self.cpus_per_worker, num_gpus=self.gpus_per_worker)(
            ChunkSolver
        )
        worker_spec = ChunkSpec(**{**asdict(spec), "torch_threads": self.threads_per_worker})
        actors = [actor_cls.remote(worker_spec) for _ in range(self.num_workers)]
        pool = ActorPool(actors)
        try:
            window = 2 * self.num_workers
            in_flight = 0
            for task in tasks:
                if in_flight >= window:
                    yield pool.get_next_unordered()
                    in_flight -= 1
                pool.submit(lambda actor, t: actor.solve.remote(*t), task)
                in_flight += 1
            while in_flight:
                yield pool.get_next_unordered()
                in_flight -= 1
        finally:
            for actor in actors:
                ray.kill(actor)
            if started:
                ray.shutdown()

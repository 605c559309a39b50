"""The chunk solver: what a worker holds (robot and solver, built once) and how it solves one
chunk of rows with that chunk's own generator."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
from omegaconf import OmegaConf

from ikml.batch.sources import chunk_seed
from ikml.config import build
from ikml.inputs import check_device

__all__ = ["ChunkSolver", "ChunkSpec", "resolve_device"]


@dataclass(frozen=True)
class ChunkSpec:
    """Everything a worker needs to solve any chunk: plain data, picklable, engine-agnostic.

    ``robot`` and ``method`` are resolved config containers (``_target_`` nodes).
    """

    robot: dict
    method: dict
    tol_mm: float
    rot_tol_deg: float
    seed: int
    device: str = "auto"
    torch_threads: int | None = None


def resolve_device(name: str) -> torch.device:
    """``batch.device`` as a torch device: auto (CUDA when present), cpu or cuda[:i]."""
    return check_device(name, "batch.device")


class ChunkSolver:
    """Builds the robot and the solver once, then solves chunks: ``solve(i, targets)``.

    Runs in the driver (`LocalEngine`) or as a Ray actor (`RayEngine`).
    """

    def __init__(self, spec: ChunkSpec) -> None:
        from ikml.robot import load_robot
        from ikml.solvers import Solver

        if spec.torch_threads:
            torch.set_num_threads(int(spec.torch_threads))
            # compiled CPU kernels have their own pool; a worker given one CPU must not start
            # a thread per core
            numba = sys.modules.get("numba")
            if numba is not None:
                numba.set_num_threads(
                    min(int(spec.torch_threads), int(numba.config.NUMBA_NUM_THREADS))
                )
        self.spec = spec
        self.device = resolve_device(spec.device)
        self.robot = load_robot(dict(spec.robot))
        self.solver = build(OmegaConf.create(spec.method), "method", _convert_="partial")
        if not isinstance(self.solver, Solver):
            raise ValueError(f"method config built a {type(self.solver).__name__}, not a Solver")

    def solve(self, index: int, targets: np.ndarray) -> tuple[int, dict[str, np.ndarray]]:
        """targets (m, 3) [m] or (m, 4, 4) -> (index, {q (m, n), err_mm (m,), success (m,),
        iterations (m,), [rot_err_deg (m,)], time_s ()})."""
        from ikml.problem import IKProblem

        # a copy: Ray hands over read-only views of its object store
        t = torch.from_numpy(np.array(targets, dtype=np.float64)).to(self.device)
        problem = IKProblem(
            self.robot, t, tol_mm=self.spec.tol_mm, rot_tol_deg=self.spec.rot_tol_deg
        )
        gen = torch.Generator(self.device).manual_seed(chunk_seed(self.spec.seed, index))
        start = time.perf_counter()
        res = self.solver.solve(problem, generator=gen)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        elapsed = time.perf_counter() - start
        out = {
            "q": res.q.detach().to(torch.float64).cpu().numpy(),
            "err_mm": res.err_mm.detach().to(torch.float64).cpu().numpy(),
            "success": res.success.detach().cpu().numpy().astype(bool),
            "iterations": res.iterations.detach().cpu().numpy().astype(np.int64),
            "time_s": np.float64(elapsed),
        }
        if res.rot_err_deg is not None:
            out["rot_err_deg"] = res.rot_err_deg.detach().to(torch.float64).cpu().numpy()
        return index, out

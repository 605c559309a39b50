"""Timed solves of the eval stage: each target or path alone, or all in one batched call.

Per-target timing is the paper's; untimed warm-up solves come first, and the device is
synchronised around every timed call.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from torch import Tensor
from tqdm.auto import tqdm

from ikml.problem import IKProblem
from ikml.robot import Robot
from ikml.solvers import Solver
from ikml.tables.table5 import pad_histories

__all__ = ["solve_batch", "solve_per_target", "sync", "time_paths"]


def sync(device: torch.device) -> None:
    """Wait for the device's queued work, so that a wall clock around a call times the call."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def solve_per_target(solver: Solver, robot: Robot, targets: Tensor, ecfg, q_current=None,
                     scene=None) -> dict:  # fmt: skip
    """Each of the B targets solved and timed alone, with generator ``solve_seed + i``.

    Args:
        targets: (B, ...) targets on the eval device.
        ecfg: the ``eval`` config (``tol_mm``, ``rot_tol_deg``, ``warmup``, ``solve_seed``).
        q_current: (B, n) [rad] or None.

    Returns:
        ``q`` (B, n) float64, ``iterations`` (B,), ``time_s`` (B,) [s], ``history_mm`` (T, B)
        or None, ``solutions`` (B, K, n) or None.
    """
    device = targets.device
    extra = (lambda i: {}) if q_current is None else (lambda i: {"q_current": q_current[i : i + 1]})
    problems = [
        IKProblem(
            robot, targets[i : i + 1], ecfg.tol_mm, ecfg.rot_tol_deg, history=True, scene=scene
        )
        for i in range(targets.shape[0])
    ]
    for _ in range(int(ecfg.warmup)):
        solver.solve(problems[0], generator=torch.Generator(device).manual_seed(0), **extra(0))
    qs, its, times, hists, cands = [], [], [], [], []
    for i, problem in enumerate(tqdm(problems, desc="targets", leave=False)):
        gen = torch.Generator(device).manual_seed(int(ecfg.solve_seed) + i)
        sync(device)
        start = time.perf_counter()
        res = solver.solve(problem, generator=gen, **extra(i))
        sync(device)
        times.append(time.perf_counter() - start)
        qs.append(res.q.detach().double())
        its.append(res.iterations)
        cands.append(res.solutions)
        if res.history_mm is not None:
            hists.append(res.history_mm[:, 0])
    return {
        "q": torch.cat(qs),
        "iterations": torch.cat(its),
        "time_s": torch.tensor(times, dtype=torch.float64),
        "history_mm": pad_histories(hists) if len(hists) == len(problems) else None,
        "solutions": None if cands[0] is None else torch.cat(cands),
    }


def solve_batch(solver: Solver, robot: Robot, targets: Tensor, ecfg, q_current=None,
                scene=None) -> dict:  # fmt: skip
    """All B targets in one batched call with generator ``solve_seed``, timed as a whole.

    Returns:
        As `solve_per_target`, with ``time_s`` (1,) [s] the call's time.
    """
    device = targets.device
    problem = IKProblem(robot, targets, ecfg.tol_mm, ecfg.rot_tol_deg, history=True, scene=scene)
    extra = {} if q_current is None else {"q_current": q_current}
    for _ in range(int(ecfg.warmup)):
        solver.solve(problem, generator=torch.Generator(device).manual_seed(0), **extra)
    gen = torch.Generator(device).manual_seed(int(ecfg.solve_seed))
    sync(device)
    start = time.perf_counter()
    res = solver.solve(problem, generator=gen, **extra)
    sync(device)
    elapsed = time.perf_counter() - start
    return {
        "q": res.q.detach().double(),
        "iterations": res.iterations,
        "time_s": torch.tensor([elapsed], dtype=torch.float64),
        "history_mm": None if res.history_mm is None else res.history_mm.detach().double().cpu(),
        "solutions": res.solutions,
    }


def time_paths(
    solve: Callable, targets: Tensor, q0: Tensor, batch: bool, warmup: int
) -> tuple[Tensor, Tensor, Tensor]:
    """P paths of T waypoints solved by ``solve(targets, q0) -> PathResult``: all in one call
    (``batch``) or each path alone, timed alone, its time shared by its waypoints.

    Args:
        targets: (P, T, ...) on the eval device.
        q0: (P, n) [rad] each path's first joints.
        warmup: untimed solves of the first path's first two waypoints.

    Returns:
        q (P, T, n) [rad], flips (P, T - 1) bool, time_s [s]: (1,) the call's (batch) or
        (P * T,) per waypoint.
    """
    device, n_paths, n_way = targets.device, targets.shape[0], targets.shape[1]
    for _ in range(warmup):
        solve(targets[0, :2], q0[0])
    if batch:
        sync(device)
        res = solve(targets, q0)
        sync(device)
        return res.q, res.flips, torch.tensor([res.time_s], dtype=torch.float64)
    qs, flips, times = [], [], []
    for i in tqdm(range(n_paths), desc="paths", leave=False):
        sync(device)
        start = time.perf_counter()
        res = solve(targets[i], q0[i])
        sync(device)
        times.append(time.perf_counter() - start)
        qs.append(res.q)
        flips.append(res.flips)
    time_s = torch.tensor(times, dtype=torch.float64).repeat_interleave(n_way) / n_way
    return torch.stack(qs), torch.stack(flips), time_s

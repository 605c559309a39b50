"""`python -m ikml.warmup`: compile every kernel once, so later processes load them from disk.

The first solve after an install compiles the kernels it needs (seconds); run this once (in a
Docker build, after ``pip install``) to move that cost out of the first real solve. Prints the
time of each step and where the cache lives.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def warm(dtypes: tuple[str, ...] = ("float64",)) -> list[tuple[str, float]]:
    """Compile (or load) the Newton kernel for every target kind, the scoring kernel, the tree
    walk and the MLP forward pass; returns (what, seconds) per step."""
    from ikml.kernels.mlp import mlp_forward, pack
    from ikml.problem import IKProblem
    from ikml.robot import load_robot
    from ikml.solvers.newton import LevenbergMarquardt

    robot = load_robot("iiwa7")
    q = robot.sample_q(2, torch.Generator().manual_seed(0))
    pose = robot.fk_pose(q)
    targets = {
        "position": pose[:, :3, 3],
        "pose": pose,
        "axis": torch.cat([pose[:, :3, 3], pose[:, :3, 2]], dim=1),
    }
    steps = []
    for dtype in dtypes:
        solver = LevenbergMarquardt(backend="kernel", dtype=dtype, retries=[])
        for kind, t in targets.items():
            start = time.perf_counter()
            solver.solve(IKProblem(robot, t))
            steps.append((f"newton {dtype} {kind}", time.perf_counter() - start))
    start = time.perf_counter()
    IKProblem(robot, targets["position"]).errors(q)
    steps.append(("scoring float64", time.perf_counter() - start))
    start = time.perf_counter()
    from sklearn.tree import DecisionTreeRegressor

    from ikml.kernels.tree import tree_arrays, tree_predict

    x = np.random.default_rng(0).random((16, 3))
    fitted = DecisionTreeRegressor(max_depth=3).fit(x, x[:, :2]).tree_
    ones, zeros = np.ones(3), np.zeros(3)
    tree_predict(x, tree_arrays(fitted, zeros, ones, zeros[:2], ones[:2]))
    steps.append(("tree walk", time.perf_counter() - start))
    start = time.perf_counter()
    layers = [(np.zeros((4, 3), np.float32), np.zeros(4, np.float32))]
    mlp_forward(np.zeros((1, 3)), *pack(layers), 0)
    steps.append(("mlp float32", time.perf_counter() - start))
    return steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--float32", action="store_true", help="also the float32 variants")
    args = parser.parse_args()
    start = time.perf_counter()
    import numba

    print(f"import numba {numba.__version__}: {time.perf_counter() - start:.2f} s")
    for what, seconds in warm(("float64", "float32") if args.float32 else ("float64",)):
        print(f"{what:28s} {seconds:6.2f} s")
    from ikml.kernels import newton

    print(f"cache: {numba.config.CACHE_DIR or 'beside ' + newton.__file__}")


if __name__ == "__main__":
    main()

"""Batch solving: a large batch of reachable positions through one ikml.solve call, and with
``--stage`` the same targets through the resumable ``python -m ikml.batch`` stage in a temp folder.

Usage: python examples/batch_solve.py [--n 100000] [--stage]
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import ikml

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--n", type=int, default=100_000, help="targets")
parser.add_argument("--stage", action="store_true", help="also run python -m ikml.batch")
args = parser.parse_args()

robot = ikml.load_robot("iiwa7")
targets, _ = ikml.sample_reachable(robot, args.n, torch.Generator().manual_seed(0))  # (n, 3) [m]
ikml.solve(targets[:64], method="lm")  # the first call compiles or loads the kernel: untimed
start = time.perf_counter()
res = ikml.solve(targets, method="lm")  # one call, parallel over the targets
elapsed_s = time.perf_counter() - start
print(f"ikml.solve: {args.n} targets, success {res.success_rate:.4f}, "
      f"{elapsed_s / args.n * 1e6:.2f} us per target")  # fmt: skip

if args.stage:
    with tempfile.TemporaryDirectory() as tmp:
        np.save(Path(tmp) / "targets.npy", targets.numpy())
        # chunks of a quarter of the input: each is written as it finishes, so a killed run
        # resumes from the chunks it has
        cmd = [sys.executable, "-m", "ikml.batch", f"batch.input={tmp}/targets.npy",
               f"batch.output={tmp}/out", "solver=lm", f"batch.chunk_size={max(args.n // 4, 1)}",
               "batch.progress=false", f"paths.root_dir={tmp}"]  # fmt: skip
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        summary = json.loads((Path(tmp) / "out" / "summary.json").read_text())
        q = np.load(Path(tmp) / "out" / "q.npy")
        print(f"ikml.batch: q.npy {q.shape}, summary: "
              f"{ {k: v for k, v in summary.items() if 'success' in k} }")  # fmt: skip

"""The host-row layout: targets as the compiled kernels and host predictors read them.

One layout, one place. A target of each kind is one float64 row:

- position (B, 3): ``[x, y, z]`` [m];
- pose (B, 12): the top three rows ``[R | p]`` of the (4, 4) pose, flattened row-major, so the
  position sits at columns 3, 7, 11 and the rotation's columns at (0, 4, 8), (1, 5, 9), (2, 6, 10);
- axis (B, 6): ``[x, y, z, dx, dy, dz]``, the position then the unit direction the tool axis
  must point along.

The kinds' integer codes (`KIND_CODES`) are the compiled kernels' own
(`ikml.kernels.chain.KIND_POS`, ``KIND_POSE``, ``KIND_AXIS``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ikml.kernels.codes import KIND_AXIS, KIND_POS, KIND_POSE

__all__ = [
    "INPUT_COLUMNS",
    "INPUT_WIDTHS",
    "KIND_CODES",
    "POSE_FEATURE_COLUMNS",
    "POSITION_COLUMNS",
    "ROW_WIDTHS",
    "host_targets",
    "pose_rows",
    "position_of_rows",
    "predictor_input",
    "tensor_targets",
]

KIND_CODES = {"position": KIND_POS, "pose": KIND_POSE, "axis": KIND_AXIS}
ROW_WIDTHS = {"position": 3, "pose": 12, "axis": 6}
#: the position's columns in a row of each kind
POSITION_COLUMNS = {"position": (0, 1, 2), "pose": (3, 7, 11), "axis": (0, 1, 2)}
#: a pose row's position, then its rotation's first two columns: a pose predictor's nine inputs
#: (the third column is their cross product, so it carries nothing more)
POSE_FEATURE_COLUMNS = (3, 7, 11, 0, 4, 8, 1, 5, 9)
#: what a predictor of each input kind reads of a row: the columns, and the row widths it takes
#: (a pose predictor also whole (4, 4) poses flattened: the same first twelve columns)
INPUT_COLUMNS = {"position": (0, 1, 2), "pose": POSE_FEATURE_COLUMNS}
INPUT_WIDTHS = {"position": (3,), "pose": (12, 16)}


def pose_rows(poses: np.ndarray) -> np.ndarray:
    """Poses (B, 4, 4) (or their top rows (B, 3, 4)) -> rows (B, 12), C-contiguous."""
    return np.ascontiguousarray(poses[:, :3, :]).reshape(poses.shape[0], 12)


def host_targets(targets: Tensor) -> np.ndarray:
    """Targets (B, 3) / (B, 4, 4) / (B, 6) as the compiled kernels take them: float64 numpy
    rows (B, 3), (B, 12) or (B, 6), C-contiguous."""
    t = targets.detach()
    if t.ndim == 3:
        t = t[:, :3, :].reshape(t.shape[0], 12)
    if t.device.type != "cpu" or t.dtype != torch.float64:
        t = t.to("cpu", torch.float64)
    return np.ascontiguousarray(t.numpy())


def tensor_targets(rows: np.ndarray, kind: str) -> Tensor:
    """The inverse of `host_targets`: rows (B, 3) / (B, 12) / (B, 6) -> a float64 CPU tensor of
    the kind's shape ((B, 4, 4) for poses)."""
    t = torch.from_numpy(rows)
    if kind != "pose":
        return t
    bottom = t.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(t.shape[0], 1, 4)
    return torch.cat([t.reshape(-1, 3, 4), bottom], dim=1)


def predictor_input(rows: np.ndarray, inputs: str) -> Tensor:
    """A predictor's host rows as the tensor its ``predict`` takes: positions (B, 3) as they
    are, pose rows (B, 12) (or whole poses flattened, (B, 16)) as poses (B, 4, 4); float64."""
    rows = np.ascontiguousarray(rows, dtype=np.float64).reshape(rows.shape[0], -1)
    if inputs == "pose":
        return tensor_targets(np.ascontiguousarray(rows[:, :12]), "pose")
    return torch.from_numpy(rows)


def position_of_rows(rows: np.ndarray, kind: str) -> np.ndarray:
    """The positions (B, 3) [m] of rows of ``kind`` (the rows themselves for positions)."""
    if kind == "position":
        return rows
    return np.ascontiguousarray(rows[:, list(POSITION_COLUMNS[kind])])

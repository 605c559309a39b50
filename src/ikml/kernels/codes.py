"""The constants the compiled kernels share with the Python around them, in plain Python (no
numba import): the target kinds' codes and the rigidity bound of pose targets."""

from __future__ import annotations

__all__ = ["KIND_AXIS", "KIND_POS", "KIND_POSE", "RIGID_TO_ROUNDING"]

KIND_POS, KIND_POSE, KIND_AXIS = 0, 1, 2
# a float64 pose whose rotation block deviates from orthonormal by at most this is rigid to
# rounding: re-projecting it would only add rounding of its own
RIGID_TO_ROUNDING = 1e-13

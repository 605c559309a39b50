"""A feed-forward network's forward pass, compiled (numba), for small batches on a CPU.

torch runs a 13-layer MLP on one row as ~40 ops of a few microseconds each; the arithmetic is
~0.2 MFLOP. This loop runs it row by row from one flat float32 parameter array.

Layout of ``params``: for each layer l (n_in = dims[l], n_out = dims[l + 1]), the weight
(n_out, n_in) row-major, then the bias (n_out,). ``act``: `ACTIVATIONS` code of the activation
between layers (none after the last).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["ACTIVATIONS", "mlp_forward", "pack"]

ACTIVATIONS = {"torch.nn.SiLU": 0, "torch.nn.ReLU": 1, "torch.nn.Tanh": 2}


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _forward(x, params, dims, act, out):
    n_layers = dims.shape[0] - 1
    for b in range(x.shape[0]):
        h = x[b].copy()
        off = 0
        for layer in range(n_layers):
            n_in, n_out = dims[layer], dims[layer + 1]
            w = params[off : off + n_out * n_in].reshape((n_out, n_in))
            off += n_out * n_in
            h = np.dot(w, h) + params[off : off + n_out]  # BLAS gemv
            off += n_out
            if layer < n_layers - 1:
                for o in range(n_out):
                    s = h[o]
                    if act == 0:
                        h[o] = s / (1.0 + math.exp(-s))
                    elif act == 1:
                        h[o] = max(s, 0.0)
                    else:
                        h[o] = math.tanh(s)
        for o in range(dims[n_layers]):
            out[b, o] = h[o]


def pack(layers: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """[(weight (n_out, n_in), bias (n_out,)), ...] -> (params (P,) float32, dims (L + 1,))."""
    dims = [layers[0][0].shape[1]] + [w.shape[0] for w, _ in layers]
    flat = np.concatenate([np.concatenate([w.ravel(), b.ravel()]) for w, b in layers])
    return np.ascontiguousarray(flat, dtype=np.float32), np.asarray(dims, dtype=np.int64)


def mlp_forward(x: np.ndarray, params: np.ndarray, dims: np.ndarray, act: int) -> np.ndarray:
    """x (B, dims[0]) -> (B, dims[-1]) float32."""
    out = np.empty((x.shape[0], int(dims[-1])), dtype=np.float32)
    _forward(np.ascontiguousarray(x, dtype=np.float32), params, dims, act, out)
    return out

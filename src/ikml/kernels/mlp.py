"""A feed-forward network's forward pass, compiled (numba), for CPU inference off torch.

torch runs a small MLP on one row as a few dozen ops of a few microseconds each; the arithmetic
is ~0.05-0.2 MFLOP. This loop runs it row by row from one flat float32 parameter array, with the
feature gather and both standardisations in the same call (one dispatch per batch), batches
split over threads by `ikml.kernels.run_chunks`.

Layout of ``params``: for each layer l (n_in = dims[l], n_out = dims[l + 1]), the weight
(n_out, n_in) row-major with each row padded with zeros to a multiple of 8 (a 9-wide input
row costs two SIMD steps, not nine scalar ones), then the bias (n_out,). ``act``:
`ACTIVATIONS` code of the activation between layers (none after the last).

The compiled loop itself is in `ikml.kernels.chain` (``_predict``), beside the refinement that
a fused predict-rank-refine call runs it with (see there why compiled code shares one file).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ikml.kernels import run_chunks, threads_for
from ikml.kernels.chain import _PAD, _predict

__all__ = ["ACTIVATIONS", "MLP", "mlp_forward", "mlp_predict", "pack", "pack_mlp"]

ACTIVATIONS = {"torch.nn.SiLU": 0, "torch.nn.ReLU": 1, "torch.nn.Tanh": 2}


def pack(layers: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """[(weight (n_out, n_in), bias (n_out,)), ...] -> (params (P,) float32, dims (L + 1,))."""
    dims = [layers[0][0].shape[1]] + [w.shape[0] for w, _ in layers]
    parts = []
    for w, b in layers:
        n_out, n_in = w.shape
        padded = np.zeros((n_out, -(-n_in // _PAD) * _PAD), dtype=np.float32)
        padded[:, :n_in] = w
        parts += [padded.ravel(), np.asarray(b, dtype=np.float32).ravel()]
    flat = np.concatenate(parts)
    return np.ascontiguousarray(flat, dtype=np.float32), np.asarray(dims, dtype=np.int64)


class MLP(NamedTuple):
    """A packed net with its input gather and standardisations (`pack_mlp`)."""

    spec: np.ndarray  # (2 + L + 1 + D,) int64: activation code, L, dims, input columns
    norm: np.ndarray  # (2 D + 2 K,) float64: in mean, in std, out mean, out std
    params: np.ndarray  # (P,) float32, `pack`'s layout
    n_out: int  # K

    def bind_seeded(self, *args, **kwargs):
        """`ikml.kernels.newton.bind_seeded` of this net: its heads ranked and refined in one
        compiled call (the `ikml.solvers.protocol.SeedNet` entry)."""
        from ikml.kernels.newton import bind_seeded

        return bind_seeded(self, *args, **kwargs)

    def with_cols(self, cols: np.ndarray) -> MLP:
        """The same net reading other input columns (D,)."""
        n_layers = int(self.spec[1])
        head = self.spec[: 3 + n_layers]
        return self._replace(spec=np.concatenate([head, np.asarray(cols, dtype=np.int64)]))


def pack_mlp(
    layers: list[tuple[np.ndarray, np.ndarray]],
    act: int,
    cols: np.ndarray,
    in_mean: np.ndarray,
    in_std: np.ndarray,
    out_mean: np.ndarray,
    out_std: np.ndarray,
) -> MLP:
    """Everything `mlp_predict` needs, packed once: the layers as `pack` takes them, the input
    columns (D,), the input standardisation (D,) and the output one (K,) (K = the last layer's
    width; a net with M heads of n joints repeats the (n,) joint statistics M times)."""
    params, dims = pack(layers)
    cols = np.ascontiguousarray(cols, dtype=np.int64)
    stats = [np.asarray(v, dtype=np.float64).ravel() for v in (in_mean, in_std, out_mean, out_std)]
    d, k = int(dims[0]), int(dims[-1])
    if cols.shape != (d,) or [s.shape[0] for s in stats] != [d, d, k, k]:
        raise ValueError(
            f"pack_mlp: a {d} -> {k} net needs {d} columns and (D, D, K, K) statistics, got "
            f"{cols.shape[0]} and {[s.shape[0] for s in stats]}"
        )
    spec = np.concatenate([[int(act), dims.shape[0] - 1], dims, cols]).astype(np.int64)
    return MLP(spec, np.ascontiguousarray(np.concatenate(stats)), params, k)


def mlp_predict(x: np.ndarray, net: MLP, threads: int | None = None) -> np.ndarray:
    """x (B, C) float64 -> (B, K) float64: ``net((x[:, cols] - in_mean) / in_std) * out_std +
    out_mean``, the net in float32 (as torch runs it). ``threads``: None = `threads_for`."""
    if x.dtype != np.float64 or not x.flags.c_contiguous:
        x = np.ascontiguousarray(x, dtype=np.float64)
    n = x.shape[0]
    out = np.empty((n, net.n_out), dtype=np.float64)
    spec, norm, params = net.spec, net.norm, net.params
    n_threads = 1 if n <= 1 else threads_for(n, threads)
    if n_threads <= 1:
        _predict(x, spec, norm, params, out)
    else:
        run_chunks(lambda lo, hi: _predict(x[lo:hi], spec, norm, params, out[lo:hi]), n,
                   n_threads)  # fmt: skip
    return out


def mlp_forward(x: np.ndarray, params: np.ndarray, dims: np.ndarray, act: int) -> np.ndarray:
    """x (B, dims[0]) -> (B, dims[-1]) float32: the bare net, no standardisation."""
    d, k = int(dims[0]), int(dims[-1])
    norm = np.concatenate([np.zeros(d), np.ones(d), np.zeros(k), np.ones(k)])
    spec = np.concatenate([[int(act), len(dims) - 1], dims, np.arange(d)]).astype(np.int64)
    net = MLP(spec, norm, params, k)
    return mlp_predict(x, net).astype(np.float32)

"""A feed-forward network's forward pass, compiled (numba), for CPU inference off torch.

torch runs a small MLP on one row as a few dozen ops of a few microseconds each; the arithmetic
is ~0.05-0.2 MFLOP. This loop runs it row by row from one flat float32 parameter array, with the
feature gather and both standardisations in the same call (one dispatch per batch), batches
split over threads by `ikml.kernels.run_chunks`.

Layout of ``params``: for each layer l (n_in = dims[l], n_out = dims[l + 1]), the weight
(n_out, n_in) row-major with each row padded with zeros to a multiple of 8 (a 9-wide input
row costs two SIMD steps, not nine scalar ones), then the bias (n_out,). ``act``:
`ACTIVATIONS` code of the activation between layers (none after the last).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ikml.kernels import run_chunks, threads_for

__all__ = ["ACTIVATIONS", "MLP", "mlp_forward", "mlp_predict", "pack", "pack_mlp"]

ACTIVATIONS = {"torch.nn.SiLU": 0, "torch.nn.ReLU": 1, "torch.nn.Tanh": 2}
_PAD = 8  # weight rows padded with zeros to a multiple of 8 floats: no scalar tail loops


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _affine(h, params, off, n_in, n_out, g):
    """g[:n_out] = W h[:n_in] + b, W (n_out, n_in) and b at ``params[off:]`` (n_in: the padded
    row length, `pack`).

    Four outputs per pass: each input is loaded once for four weight rows. The rows are slices,
    so the inner index is the loop's own (a computed index defeats SIMD here)."""
    bias = off + n_in * n_out
    o = 0
    while o + 4 <= n_out:
        w0 = params[off + o * n_in : off + (o + 1) * n_in]
        w1 = params[off + (o + 1) * n_in : off + (o + 2) * n_in]
        w2 = params[off + (o + 2) * n_in : off + (o + 3) * n_in]
        w3 = params[off + (o + 3) * n_in : off + (o + 4) * n_in]
        s0 = s1 = s2 = s3 = np.float32(0.0)
        for i in range(n_in):
            hi = h[i]
            s0 += w0[i] * hi
            s1 += w1[i] * hi
            s2 += w2[i] * hi
            s3 += w3[i] * hi
        g[o] = s0 + params[bias + o]
        g[o + 1] = s1 + params[bias + o + 1]
        g[o + 2] = s2 + params[bias + o + 2]
        g[o + 3] = s3 + params[bias + o + 3]
        o += 4
    while o < n_out:
        w0 = params[off + o * n_in : off + (o + 1) * n_in]
        s0 = np.float32(0.0)
        for i in range(n_in):
            s0 += w0[i] * h[i]
        g[o] = s0 + params[bias + o]
        o += 1


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _predict(x, spec, norm, params, out):
    """out (B, K) float64 = decode(net(encode(x[:, cols]))).

    x (B, C) float64 rows; spec (2 + L + 1 + D,) int64: the activation code, L, dims (L + 1,),
    then cols (D,), the columns of x that are the net's D = dims[0] inputs; norm (2 D + 2 K,)
    float64: input mean, input std, output mean, output std (K = dims[L]). Few arguments: each
    array argument costs a share of the call's fixed cost, which is much of a one-row call.
    """
    act, n_layers = spec[0], spec[1]
    dims = spec[2 : 3 + n_layers]
    cols = spec[3 + n_layers :]
    d_in, k_out = dims[0], dims[n_layers]
    width = 0
    for layer in range(n_layers + 1):
        width = max(width, _padded(dims[layer]))
    h = np.zeros(width, dtype=np.float32)  # the padding stays 0: padded weight columns meet 0
    g = np.zeros(width, dtype=np.float32)
    one = np.float32(1.0)
    for b in range(x.shape[0]):
        for d in range(d_in):
            h[d] = np.float32((x[b, cols[d]] - norm[d]) / norm[d_in + d])
        off = 0
        for layer in range(n_layers):
            n_in, n_out = _padded(dims[layer]), dims[layer + 1]
            bias = off + n_in * n_out
            _affine(h, params, off, n_in, n_out, g)
            off = bias + n_out
            # the activation writes the next layer's input: one pass, and a branch per layer,
            # not per element
            if layer == n_layers - 1:
                for o in range(n_out):
                    h[o] = g[o]
            elif act == 0:
                for o in range(n_out):
                    s = g[o]
                    h[o] = s / (one + np.exp(-s))
            elif act == 1:
                for o in range(n_out):
                    h[o] = max(g[o], np.float32(0.0))
            else:
                for o in range(n_out):
                    h[o] = np.tanh(g[o])
            for o in range(n_out, _padded(n_out)):  # a wider layer's values, met by 0 weights
                h[o] = 0.0
        m0, s0_ = 2 * d_in, 2 * d_in + k_out
        for o in range(k_out):
            out[b, o] = np.float64(h[o]) * norm[s0_ + o] + norm[m0 + o]


@njit(cache=True, nogil=True)
def _padded(n):
    """A weight row's stored length: n rounded up to a multiple of `_PAD`."""
    return (n + _PAD - 1) // _PAD * _PAD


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

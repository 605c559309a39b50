"""The paper's network: a plain MLP (3 inputs, 7 outputs, 13 linear layers by default), with its
layout bounds and the closed set of activations a config or a checkpoint may name."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

from torch import Tensor, nn

from ikml.options import option_int

__all__ = ["ACTIVATIONS", "FFNN", "activation_class", "check_layout"]

# the closed set of activations a config or a checkpoint may name: nothing else is imported
ACTIVATIONS: dict[str, type[nn.Module]] = {
    f"torch.nn.{cls.__name__}": cls
    for cls in (
        nn.SiLU,
        nn.ReLU,
        nn.GELU,
        nn.Tanh,
        nn.ELU,
        nn.LeakyReLU,
        nn.Sigmoid,
        nn.Softplus,
        nn.Mish,
    )
}
# bounds on a layout, checked before anything is allocated (the paper's net: 12 x <= 128)
_MAX_WIDTH = 8192
_MAX_HIDDEN_LAYERS = 64
_MAX_PARAMETERS = 50_000_000  # 200 MB of float32


def activation_class(name: str) -> type[nn.Module]:
    """The activation class a name (a key of `ACTIVATIONS`) stands for; ValueError otherwise."""
    if name not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {name!r}")
    return ACTIVATIONS[name]


def check_layout(hidden: Sequence[Any], in_dim: int = 3, out_dim: int = 7) -> list[int]:
    """Validated hidden widths: integers in [1, 8192], at most 64 layers, at most 5e7
    parameters in all; ValueError naming the bound otherwise."""
    if isinstance(hidden, str | bytes) or not isinstance(hidden, Sequence):
        raise ValueError(f"hidden must be a list of layer widths, got {hidden!r}")
    if not 1 <= len(hidden) <= _MAX_HIDDEN_LAYERS:
        raise ValueError(f"hidden must have 1 to {_MAX_HIDDEN_LAYERS} widths, got {len(hidden)}")
    widths = [option_int("hidden width", h, 1, _MAX_WIDTH) for h in hidden]
    dims = [in_dim, *widths, out_dim]
    n_params = sum((a + 1) * b for a, b in itertools.pairwise(dims))
    if n_params > _MAX_PARAMETERS:
        raise ValueError(
            f"hidden={widths} has {n_params:,} parameters, more than {_MAX_PARAMETERS:,}"
        )
    return widths


class FFNN(nn.Module):
    """A plain MLP: ``len(hidden) + 1`` linear layers with an activation between them.

    Args:
        hidden: widths of the hidden layers (12 widths give the paper's 13 layers).
        activation: a key of `ACTIVATIONS` (``"torch.nn.SiLU"``).
        in_dim: inputs (3: x, y, z). out_dim: outputs (7 joints).

    Shapes: x (B, in_dim) -> (B, out_dim).
    """

    def __init__(
        self,
        hidden: Sequence[int],
        activation: str = "torch.nn.SiLU",
        in_dim: int = 3,
        out_dim: int = 7,
    ) -> None:
        super().__init__()
        widths = [int(in_dim), *check_layout(hidden, int(in_dim), int(out_dim)), int(out_dim)]
        if any(w < 1 for w in widths):
            raise ValueError(f"layer widths must be positive, got {widths}")
        act = activation_class(activation)
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(act())
        self.layers = nn.Sequential(*layers)

    @property
    def n_linear(self) -> int:
        return sum(isinstance(m, nn.Linear) for m in self.layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)

"""The multilayer perceptron every model here is built from."""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from fusiondrive.models.dropout import Dropout


def mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int,
    *,
    activation: type[nn.Module] = nn.ReLU,
    layer_norm: bool = False,
    dropout: float = 0.0,
    output_activation: type[nn.Module] | None = None,
) -> nn.Sequential:
    """``in_dim -> hidden... -> out_dim``; LayerNorm/dropout after each hidden linear when asked."""
    layers: list[nn.Module] = []
    width = in_dim
    for size in hidden:
        layers.append(nn.Linear(width, size))
        if layer_norm:
            layers.append(nn.LayerNorm(size))
        layers.append(activation())
        if dropout > 0:
            layers.append(Dropout(dropout))
        width = size
    layers.append(nn.Linear(width, out_dim))
    if output_activation is not None:
        layers.append(output_activation())
    return nn.Sequential(*layers)

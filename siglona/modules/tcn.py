"""Causal dilated temporal convolution network (Bai, Kolter & Koltun 2018, "TCN").

Each level is a residual block of ``convs_per_block`` causal ``Conv1d`` layers of dilation
``2**level`` (left padding only, so the output at ``t`` depends on inputs ``<= t``), each
followed by the activation and dropout; a 1x1 convolution maps the block input to the
block's channels for the residual when they differ; the activation follows the sum.
(Weight normalisation of the original paper is left out.)

Input ``[*B, T, F]`` (time second to last, any number of leading batch dims). :meth:`forward`
returns the feature of the last time step ``[*B, C_last]``; :meth:`forward_sequence` returns
all steps ``[*B, T, C_last]``.

Receptive field: ``1 + convs_per_block * (kernel_size - 1) * (2**levels - 1)``; with the
SigLoMa setting (channels [32, 32, 32], kernel 5, two convolutions a block) that is 57 steps,
more than the 10-frame long window, so the last output sees the whole window.

Example:
    >>> import torch
    >>> tcn = TCN(21, [32, 32, 32], kernel_size=5, dropout=0.1)
    >>> tcn(torch.randn(4, 7, 10, 21)).shape
    torch.Size([4, 7, 32])
    >>> tcn.receptive_field
    57
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["TCN", "TemporalBlock", "make_activation"]

_ACTIVATIONS = {
    "elu": nn.ELU,
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "silu": nn.SiLU,
    "gelu": nn.GELU,
    "leaky_relu": nn.LeakyReLU,
}


def make_activation(name: str) -> nn.Module:
    """An activation module by name (elu, relu, tanh, silu, gelu, leaky_relu)."""
    try:
        return _ACTIVATIONS[str(name).lower()]()
    except KeyError:
        raise ValueError(f"activation: unknown name {name!r}, expected one of {sorted(_ACTIVATIONS)}") from None


class _CausalConv1d(nn.Conv1d):
    """Conv1d on ``[N, C, T]`` padded on the left by ``(k - 1) * dilation``: causal, same length."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, dilation: int) -> None:
        super().__init__(in_channels, out_channels, kernel_size, dilation=dilation)
        self.left_pad = (kernel_size - 1) * dilation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(F.pad(x, (self.left_pad, 0)))


class TemporalBlock(nn.Module):
    """Residual block of causal dilated convolutions on ``[N, C_in, T]`` -> ``[N, C_out, T]``."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        dilation: int,
        dropout: float,
        activation: str = "elu",
        convs: int = 2,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for _ in range(convs):
            layers += [_CausalConv1d(c, out_channels, kernel_size, dilation), make_activation(activation)]
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
            c = out_channels
        self.net = nn.Sequential(*layers)
        self.downsample = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        self.out_act = make_activation(activation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out_act(self.net(x) + self.downsample(x))


class TCN(nn.Module):
    """Causal dilated TCN over ``[*B, T, F]``; returns the last step's feature ``[*B, C_last]``.

    Args:
        in_features: ``F``, the feature size of one time step.
        channels: output channels of each level; level ``i`` has dilation ``2**i``.
        kernel_size: convolution kernel size (>= 1).
        dropout: dropout after each convolution (active in ``train()`` mode only).
        activation: activation name (see :func:`make_activation`).
        convs_per_block: causal convolutions per residual block (2 in Bai et al.).
    """

    def __init__(
        self,
        in_features: int,
        channels: Sequence[int] = (32, 32, 32),
        kernel_size: int = 5,
        dropout: float = 0.1,
        activation: str = "elu",
        convs_per_block: int = 2,
    ) -> None:
        super().__init__()
        channels = [int(c) for c in channels]
        if in_features <= 0:
            raise ValueError(f"in_features must be > 0, got {in_features}")
        if not channels or any(c <= 0 for c in channels):
            raise ValueError(f"channels must be a non-empty list of positive ints, got {channels}")
        if kernel_size < 1:
            raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        if convs_per_block < 1:
            raise ValueError(f"convs_per_block must be >= 1, got {convs_per_block}")
        self.in_features = int(in_features)
        self.channels = channels
        self.kernel_size = int(kernel_size)
        self.convs_per_block = int(convs_per_block)
        blocks = []
        c_in = self.in_features
        for i, c_out in enumerate(channels):
            blocks.append(TemporalBlock(c_in, c_out, kernel_size, 2**i, dropout, activation, convs_per_block))
            c_in = c_out
        self.blocks = nn.Sequential(*blocks)

    @property
    def out_features(self) -> int:
        return self.channels[-1]

    @property
    def receptive_field(self) -> int:
        """Number of time steps (the current one included) the output at ``t`` depends on."""
        return 1 + self.convs_per_block * (self.kernel_size - 1) * (2 ** len(self.channels) - 1)

    def forward_sequence(self, x: torch.Tensor) -> torch.Tensor:
        """``[*B, T, F]`` -> ``[*B, T, C_last]`` (output at ``t`` sees inputs ``<= t`` only)."""
        if not torch.jit.is_tracing() and (x.ndim < 2 or x.shape[-1] != self.in_features):
            raise ValueError(f"expected [*B, T, {self.in_features}], got {tuple(x.shape)}")
        lead = x.shape[:-2]
        y = self.blocks(x.reshape(-1, x.shape[-2], x.shape[-1]).transpose(-1, -2))
        return y.transpose(-1, -2).reshape(*lead, x.shape[-2], self.out_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[*B, T, F]`` -> ``[*B, C_last]``, the feature of the last time step."""
        if not torch.jit.is_tracing() and (x.ndim < 2 or x.shape[-1] != self.in_features):
            raise ValueError(f"expected [*B, T, {self.in_features}], got {tuple(x.shape)}")
        lead = x.shape[:-2]
        y = self.blocks(x.reshape(-1, x.shape[-2], x.shape[-1]).transpose(-1, -2))
        return y[..., -1].reshape(*lead, self.out_features)

"""Causal dilated temporal convolution network (Bai, Kolter & Koltun 2018, "TCN").

Each level is a residual block of ``convs_per_block`` causal ``Conv1d`` layers of dilation
``2**level`` (left padding only, so the output at ``t`` depends on inputs ``<= t``), each
followed by the activation and dropout; a 1x1 convolution maps the block input to the
block's channels for the residual when they differ; the activation follows the sum.
(Weight normalisation of the original paper is left out.)

Two computations of the same network (same parameters, same results): ``impl="conv"`` runs each
layer as ``Conv1d`` on ``[N, C, T]``; ``impl="gemm"`` keeps ``[N, T, C]`` and runs each causal
convolution as one matrix product over its stacked taps (taps that only ever read the left
padding of a short window are skipped). ``"auto"`` (the default) picks ``gemm`` for CUDA inputs,
where cuDNN's 1-D convolutions of these small sizes cost layout conversions, and ``conv`` elsewhere
(oneDNN's convolution is the faster one on CPU). ``benchmarks/tcn_impl.py`` times both.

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

    def forward_ntc(self, x: torch.Tensor) -> torch.Tensor:
        """The same convolution on ``[N, T, C_in]`` -> ``[N, T, C_out]`` as one matrix product:
        ``y[n, t] = b + sum_j W[:, :, j] x[n, t - (k - 1 - j) d]``, over the taps ``j`` that can
        reach ``t >= 0`` inside a window of ``T`` steps."""
        T, k, d = x.shape[-2], self.kernel_size[0], self.dilation[0]
        j0 = max(0, k - 1 - (T - 1) // d)  # taps below j0 read only the zero padding
        pad = (k - 1 - j0) * d
        xp = F.pad(x, (0, 0, pad, 0)) if pad else x
        taps = [xp[..., (j - j0) * d:(j - j0) * d + T, :] for j in range(j0, k)]
        taps = taps[0] if len(taps) == 1 else torch.cat(taps, dim=-1)
        w = self.weight[:, :, j0:].permute(0, 2, 1).reshape(self.out_channels, -1)
        return F.linear(taps, w, self.bias)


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

    def forward_ntc(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` on ``[N, T, C_in]`` -> ``[N, T, C_out]`` (see ``TCN(impl="gemm")``)."""
        y = x
        for layer in self.net:
            y = layer.forward_ntc(y) if isinstance(layer, _CausalConv1d) else layer(y)
        if isinstance(self.downsample, nn.Conv1d):
            res = F.linear(x, self.downsample.weight.squeeze(-1), self.downsample.bias)
        else:
            res = x
        return self.out_act(y + res)


class TCN(nn.Module):
    """Causal dilated TCN over ``[*B, T, F]``; returns the last step's feature ``[*B, C_last]``.

    Args:
        in_features: ``F``, the feature size of one time step.
        channels: output channels of each level; level ``i`` has dilation ``2**i``.
        kernel_size: convolution kernel size (>= 1).
        dropout: dropout after each convolution (active in ``train()`` mode only).
        activation: activation name (see :func:`make_activation`).
        convs_per_block: causal convolutions per residual block (2 in Bai et al.).
        impl: ``"auto"``, ``"conv"`` or ``"gemm"``: how the layers are computed (module docstring).
    """

    IMPLS = ("auto", "conv", "gemm")

    def __init__(
        self,
        in_features: int,
        channels: Sequence[int] = (32, 32, 32),
        kernel_size: int = 5,
        dropout: float = 0.1,
        activation: str = "elu",
        convs_per_block: int = 2,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        if impl not in self.IMPLS:
            raise ValueError(f"impl must be one of {self.IMPLS}, got {impl!r}")
        self.impl = impl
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

    def _use_gemm(self, x: torch.Tensor) -> bool:
        return self.impl == "gemm" or (self.impl == "auto" and x.is_cuda)

    def _run(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, T, F]`` -> ``[N, T, C_last]`` by either computation."""
        if self._use_gemm(x):
            for block in self.blocks:
                x = block.forward_ntc(x)
            return x
        return self.blocks(x.transpose(-1, -2)).transpose(-1, -2)

    def _check(self, x: torch.Tensor) -> None:
        if not torch.jit.is_tracing() and (x.ndim < 2 or x.shape[-1] != self.in_features):
            raise ValueError(f"expected [*B, T, {self.in_features}], got {tuple(x.shape)}")

    def forward_sequence(self, x: torch.Tensor) -> torch.Tensor:
        """``[*B, T, F]`` -> ``[*B, T, C_last]`` (output at ``t`` sees inputs ``<= t`` only)."""
        self._check(x)
        lead = x.shape[:-2]
        y = self._run(x.reshape(-1, x.shape[-2], x.shape[-1]))
        return y.reshape(*lead, x.shape[-2], self.out_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[*B, T, F]`` -> ``[*B, C_last]``, the feature of the last time step."""
        self._check(x)
        lead = x.shape[:-2]
        y = self._run(x.reshape(-1, x.shape[-2], x.shape[-1]))
        return y[:, -1].reshape(*lead, self.out_features)

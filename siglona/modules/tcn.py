"""Causal dilated temporal convolution network (Bai, Kolter & Koltun 2018, "TCN").

Each level is a residual block of ``convs_per_block`` causal ``Conv1d`` layers of dilation
``2**level`` (left padding only, so the output at ``t`` depends on inputs ``<= t``), each
followed by the activation and dropout; a 1x1 convolution maps the block input to the
block's channels for the residual when they differ; the activation follows the sum.
(Weight normalisation of the original paper is left out.)

Three computations of the same network (same parameters, same results up to float round-off):
``impl="conv"`` runs each layer as ``Conv1d`` on ``[N, C, T]``; ``impl="gemm"`` keeps ``[N, T, C]``
and runs each causal convolution as one matrix product over its stacked taps (taps that only ever
read the left padding of a short window are skipped). ``"auto"`` (the default) picks ``gemm`` for
CUDA inputs, where cuDNN's 1-D convolutions of these small sizes cost layout conversions, and
``conv`` elsewhere (oneDNN's convolution is the faster one on CPU). ``impl="last"`` is ``gemm``
whose :meth:`forward` computes only the time steps the last output depends on: with the SigLoMa
setting (10 steps, dilations 1, 2, 4, kernel 5) 27 of the 60 step-convolutions, 45 % of them
(``forward_sequence`` computes every step). ``"auto"`` uses it for :meth:`forward` on the CPU,
where it measured 2.0x (forward) and 2.3x (forward + backward) faster than ``gemm`` and 1.7x /
2.9x faster than ``conv``, all at the default ``matmul_precision=high``
(``benchmarks/tcn_impl.py --device cpu --no-compile --batch 4096``); on
CUDA it is opt-in until a GPU times it. ``benchmarks/tcn_impl.py`` times all three.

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
        return F.linear(taps, self._tap_weight(j0), self.bias)

    def forward_rows(self, x: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        """The convolution at chosen output steps (``TCN(impl="last")``): ``x`` [N, S_in, C_in]
        holds some input steps, ``table`` [S_out, k] the row of ``x`` that each output step reads
        at each tap (``S_in``: the zero padding) -> [N, S_out, C_out]."""
        taps = F.pad(x, (0, 0, 0, 1))[:, table]  # [N, S_out, k, C_in], the added last row zeros
        return F.linear(taps.flatten(-2), self._tap_weight(0), self.bias)

    def _tap_weight(self, j0: int) -> torch.Tensor:
        """The weight of taps ``j0..k-1`` as one matrix [C_out, (k - j0) C_in], tap-major."""
        return self.weight[:, :, j0:].permute(0, 2, 1).reshape(self.out_channels, -1)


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
        return self.out_act(y + self._residual(x))

    def forward_rows(self, x: torch.Tensor, tables, res: torch.Tensor) -> torch.Tensor:
        """The block at chosen output steps (``TCN(impl="last")``): ``x`` [N, S_in, C_in] some
        input steps, ``tables`` one per convolution (:meth:`_CausalConv1d.forward_rows`), ``res``
        the rows of ``x`` at the output steps -> [N, S_out, C_out]."""
        y, convs = x, iter(tables)
        for layer in self.net:
            y = layer.forward_rows(y, next(convs)) if isinstance(layer, _CausalConv1d) else layer(y)
        return self.out_act(y + self._residual(x.index_select(1, res)))

    def _residual(self, x: torch.Tensor) -> torch.Tensor:
        """The residual path on ``[N, T, C_in]``: the 1x1 convolution as a matrix product, or ``x``."""
        if isinstance(self.downsample, nn.Conv1d):
            return F.linear(x, self.downsample.weight.squeeze(-1), self.downsample.bias)
        return x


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

    IMPLS = ("auto", "conv", "gemm", "last")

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
        self._plans: dict = {}  # impl="last": (T, device) -> the positions each layer computes

    @property
    def out_features(self) -> int:
        return self.channels[-1]

    @property
    def receptive_field(self) -> int:
        """Number of time steps (the current one included) the output at ``t`` depends on."""
        return 1 + self.convs_per_block * (self.kernel_size - 1) * (2 ** len(self.channels) - 1)

    def _use_gemm(self, x: torch.Tensor) -> bool:
        return self.impl in ("gemm", "last") or (self.impl == "auto" and x.is_cuda)

    def _plan(self, T: int, device: torch.device):
        """``impl="last"``: which time steps each convolution must compute for the last output.

        Walking back from step ``T - 1``: a convolution's output at ``p`` reads its input at
        ``p - (k - 1 - j) d`` (``j`` over the taps, steps below 0 are the zero padding), and a
        block's output at ``p`` also reads the block input at ``p`` (the residual). Per block:
        the steps of its input, and for each convolution the steps it computes with the
        ``[steps, k]`` table of rows of its input to read (the extra last row is zeros)."""
        T = int(T)  # a traced shape (torch.jit.trace, export) is a tensor
        key = (T, str(device))
        plan = self._plans.get(key)
        if plan is not None:
            return plan
        k = self.kernel_size
        need, blocks = [T - 1], []
        for b in reversed(range(len(self.channels))):
            d = 2**b
            outs = []
            cur = need
            for _ in range(self.convs_per_block):
                outs.insert(0, cur)
                cur = sorted({p - (k - 1 - j) * d for p in cur for j in range(k) if p - (k - 1 - j) * d >= 0})
            block_in = sorted(set(cur) | set(need))
            blocks.insert(0, (block_in, outs, d))
            need = block_in
        plan = []
        for block_in, outs, d in blocks:
            convs, src = [], block_in
            for out in outs:
                row = {p: i for i, p in enumerate(src)}
                table = [[row[p - (k - 1 - j) * d] if p - (k - 1 - j) * d >= 0 else len(src) for j in range(k)]
                         for p in out]
                convs.append(torch.tensor(table, dtype=torch.long, device=device))
                src = out
            res = torch.tensor([block_in.index(p) for p in outs[-1]], dtype=torch.long, device=device)
            plan.append((block_in, convs, res))
        first = torch.tensor(blocks[0][0], dtype=torch.long, device=device)
        plan = (first, len(blocks[0][0]) == T, plan)
        self._plans[key] = plan
        return plan

    def _last_ok(self, x: torch.Tensor) -> bool:
        """Whether :meth:`forward` takes the ``last`` computation. Not under a trace (the export's:
        the cached index tables would make the traced graphs differ between calls), and under
        ``torch.compile`` only once an eager call has built the tables of this window."""
        if not (self.impl == "last" or (self.impl == "auto" and not x.is_cuda)) or torch.jit.is_tracing():
            return False
        return not torch.compiler.is_compiling() or (int(x.shape[-2]), str(x.device)) in self._plans

    def _run_last(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, T, F]`` -> ``[N, C_last]``: the last step's feature, computing only the steps it
        depends on (``impl="last"``; the same network as the other two)."""
        first, whole, plan = self._plan(x.shape[-2], x.device)
        y = x if whole else x.index_select(-2, first)
        for block, (_, convs, res) in zip(self.blocks, plan):
            y = block.forward_rows(y, convs, res)
        return y[:, -1]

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
        flat = x.reshape(-1, x.shape[-2], x.shape[-1])
        if self._last_ok(flat):
            return self._run_last(flat).reshape(*lead, self.out_features)
        y = self._run(flat)
        return y[:, -1].reshape(*lead, self.out_features)

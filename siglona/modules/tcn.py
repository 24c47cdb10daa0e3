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
``conv`` elsewhere (oneDNN's convolution is the faster one on CPU), for :meth:`forward_sequence`;
:meth:`forward` takes ``last`` (below). ``impl="last"`` is ``gemm``
whose :meth:`forward` computes only the time steps the last output depends on: with the SigLoMa
setting (10 steps, dilations 1, 2, 4, kernel 5) 27 of the 60 step-convolutions, 45 % of them
(``forward_sequence`` computes every step). Each tap reads a strided slice of its input's steps
(the steps of a block of dilation ``d`` are evenly spaced), so the gradient is a strided copy, not
an index's scatter-add. ``"auto"`` uses it for :meth:`forward` on every device: it was the
fastest of the three on the CPU and in the SigLoMa collection on a GPU
(``benchmarks/tcn_impl.py`` times all three; docs/performance.md has the figures).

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
from typing import NamedTuple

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
        # every step from every step: tap j reads rows d apart, starting (j - j0) d into the padding
        return self.forward_rows(x, _RowConv((k - 1 - j0) * d, j0, tuple((j - j0) * d for j in range(j0, k)), 1, T))

    def forward_rows(self, x: torch.Tensor, rows: "_RowConv") -> torch.Tensor:
        """The convolution at chosen output steps (``TCN(impl="last")``): ``x`` [N, S_in, C_in]
        holds some input steps, ``rows`` (:class:`_RowConv`) which rows of ``x`` each tap reads,
        as strided slices -> [N, S_out, C_out]."""
        xp = F.pad(x, (0, 0, rows.pad, 0)) if rows.pad else x
        n, r = rows.n_out, rows.stride
        taps = [xp[..., s:s + (n - 1) * r + 1:r, :] for s in rows.starts]
        taps = taps[0] if len(taps) == 1 else torch.cat(taps, dim=-1)
        return F.linear(taps, self._tap_weight(rows.j0), self.bias)

    def _tap_weight(self, j0: int) -> torch.Tensor:
        """The weight of taps ``j0..k-1`` as one matrix [C_out, (k - j0) C_in], tap-major."""
        return self.weight[:, :, j0:].permute(0, 2, 1).reshape(self.out_channels, -1)


def _progression(steps: list[int], d: int) -> tuple[int, int, int]:
    """``steps`` (sorted, all congruent mod ``d``) as ``(first, stride in rows of d, count)``;
    an error if they are not evenly spaced (the plan of ``TCN(impl="last")`` relies on it)."""
    stride = (steps[1] - steps[0]) // d if len(steps) > 1 else 1
    if steps != list(range(steps[0], steps[0] + len(steps) * stride * d, stride * d)):
        raise AssertionError(f"TCN plan: steps {steps} are not evenly spaced by a multiple of {d}")
    return steps[0], stride, len(steps)


class _RowConv(NamedTuple):
    """One causal convolution of ``TCN(impl="last")`` at some output steps, as strided slices of
    its input's rows: after ``pad`` zero rows are put in front, tap ``j0 + i`` reads rows
    ``starts[i] + stride * r`` for ``r < n_out`` (taps below ``j0`` read only zero padding)."""

    pad: int
    j0: int
    starts: tuple[int, ...]
    stride: int
    n_out: int

    @classmethod
    def between(cls, src: list[int], out: list[int], d: int, k: int) -> "_RowConv":
        """The slices for computing steps ``out`` from the input rows at steps ``src`` (both
        progressions congruent mod the dilation ``d``; a step below 0 is zero padding)."""
        s0, s_stride, _ = _progression(src, d)
        o0, o_stride, n = _progression(out, d)
        if s_stride != 1 and len(src) > 1:
            raise AssertionError(f"TCN plan: input steps {src} skip steps of stride {d}")
        # tap j reads step p - (k - 1 - j) d, the row (p - (k - 1 - j) d - s0) / d of the input
        rows = [(o0 - (k - 1 - j) * d - s0) // d for j in range(k)]
        j0 = next(j for j in range(k) if rows[j] + (n - 1) * o_stride >= 0)
        pad = max(0, -rows[j0])
        return cls(pad, j0, tuple(r + pad for r in rows[j0:]), o_stride, n)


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

    def forward_rows(self, x: torch.Tensor, convs, res: tuple[int, int, int]) -> torch.Tensor:
        """The block at chosen output steps (``TCN(impl="last")``): ``x`` [N, S_in, C_in] some
        input steps, ``convs`` one :class:`_RowConv` per convolution, ``res`` the rows of ``x`` at
        the output steps as ``(start, stop, stride)`` -> [N, S_out, C_out]."""
        y, rows = x, iter(convs)
        for layer in self.net:
            y = layer.forward_rows(y, next(rows)) if isinstance(layer, _CausalConv1d) else layer(y)
        return self.out_act(y + self._residual(x[:, res[0]:res[1]:res[2]]))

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
        self._plans: dict = {}  # impl="last": window length T -> the steps each layer computes

    @property
    def out_features(self) -> int:
        return self.channels[-1]

    @property
    def receptive_field(self) -> int:
        """Number of time steps (the current one included) the output at ``t`` depends on."""
        return 1 + self.convs_per_block * (self.kernel_size - 1) * (2 ** len(self.channels) - 1)

    def _use_gemm(self, x: torch.Tensor) -> bool:
        return self.impl in ("gemm", "last") or (self.impl == "auto" and x.is_cuda)

    def _plan(self, T: int) -> tuple[int, list[tuple[list[int], list[_RowConv], tuple[int, int, int]]]]:
        """``impl="last"``: which time steps each convolution must compute for the last output.

        Walking back from step ``T - 1``: a convolution's output at ``p`` reads its input at
        ``p - (k - 1 - j) d`` (``j`` over the taps, steps below 0 are the zero padding), and a
        block's output at ``p`` also reads the block input at ``p`` (the residual). Every set of
        steps in a block of dilation ``d`` is an arithmetic progression of stride ``d`` (its
        output's, which the next block reads, of stride ``2 d``), all steps congruent to ``T - 1``
        mod ``d``: each tap then reads a strided slice of its input's rows (a view; its gradient
        a strided copy, not the scatter-add of an index). Returns the first input step the
        network reads (earlier ones are never read) and per block: its input's steps, one
        :class:`_RowConv` per convolution, and the rows of its input at its output steps as
        ``(start, stop, stride)``. Pure Python of ``T`` (so ``torch.compile`` can build it)."""
        T = int(T)  # a traced shape (torch.jit.trace, export) is a tensor
        plan = self._plans.get(T)
        if plan is not None:
            return plan
        k = self.kernel_size
        need, blocks = [T - 1], []
        for b in reversed(range(len(self.channels))):
            d = 2**b
            outs, cur = [], need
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
                convs.append(_RowConv.between(src, out, d, k))
                src = out
            first, stride, n = _progression(outs[-1], d)
            start = (first - block_in[0]) // d
            plan.append((block_in, convs, (start, start + (n - 1) * stride + 1, stride)))
        plan = (blocks[0][0][0], plan)
        self._plans[T] = plan
        return plan

    def _last_ok(self, x: torch.Tensor) -> bool:
        """Whether :meth:`forward` takes the ``last`` computation (not under a trace: the export's
        graph then holds every step, as ``gemm``)."""
        return self.impl in ("last", "auto") and not torch.jit.is_tracing()

    def _run_last(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, T, F]`` -> ``[N, C_last]``: the last step's feature, computing only the steps it
        depends on (``impl="last"``; the same network as the other two)."""
        first, plan = self._plan(x.shape[-2])
        y = x[:, first:] if first else x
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

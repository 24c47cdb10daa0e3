"""The rows of a partial reset, computed at a fixed capacity without host reads.

A sync-free partial reset (``siglona.envs.batched.SyncFreeReset``) runs every step over every
world, and only the worlds that ended keep its result. Where a reset's computation is costly per
row (an object's cloud in the camera frame, its Sigma Points), :func:`on_reset_rows` computes it
for the first ``capacity`` rows of the reset mask only, gathered into a batch of fixed size, and
for every row when more rows are reset than that (every world timing out at once):

* inside a CUDA graph capture, as two conditional nodes of the graph (``if`` the rows fit, ``if``
  they do not), so a replay runs one of the two and reads nothing on the host;
* elsewhere (eager, any device), both, and ``torch.where`` on the device takes the compacted
  result where the rows fit: the same values a replay gives, and what the CPU tests check.

Rows outside the mask are not part of a partial reset's result (TorchRL's merge keeps only the
reset rows): the eager form gives them the full computation's values, a replay of the compacted
branch zeros.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import torch

__all__ = ["reset_rows", "on_reset_rows", "conditional_nodes_available"]


def reset_rows(mask: torch.Tensor, capacity: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(index [capacity] long, fits [] bool)`` of a flat mask ``[N]``: the first ``capacity``
    True rows in order, the slots past their count holding the first of them (or row 0 when none
    is set), and whether every True row has a slot. Tensor ops only (a cumulative sum and one
    scatter without colliding writes)."""
    if mask.ndim != 1 or mask.dtype != torch.bool:
        raise ValueError(f"reset_rows takes a flat bool mask, got {tuple(mask.shape)} {mask.dtype}")
    capacity = int(capacity)
    if capacity < 1:
        raise ValueError(f"reset_rows: capacity must be >= 1, got {capacity}")
    n, dev = mask.shape[0], mask.device
    rank = torch.cumsum(mask.to(torch.long), 0) - 1
    rows = torch.arange(n, device=dev)
    # a taken row goes to its rank; every other row to a spare slot of its own past the capacity
    slot = torch.where(mask & (rank < capacity), rank, capacity + rows)
    index = torch.zeros(capacity + n, dtype=torch.long, device=dev).scatter_(0, slot, rows)[:capacity]
    count = rank[-1] + 1 if n else torch.zeros((), dtype=torch.long, device=dev)
    index = torch.where(torch.arange(capacity, device=dev) < count, index, index[:1])
    return index, count <= capacity


def conditional_nodes_available() -> bool:
    """Whether this torch can capture into conditional nodes of a CUDA graph (CUDA >= 12.4 builds)."""
    graph = getattr(torch.cuda, "CUDAGraph", None)
    return all(hasattr(graph, m) for m in ("get_currently_capturing_graph", "begin_capture_to_if_node",
                                              "end_capture_to_conditional_node"))


_warned_no_nodes = False


def _scatter(rows: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    return rows.new_zeros((n, *rows.shape[1:])).index_copy_(0, index, rows)


def on_reset_rows(mask: torch.Tensor, capacity: int, compact: Callable[[torch.Tensor], Sequence[torch.Tensor]],
                  full: Callable[[], Sequence[torch.Tensor]]) -> tuple[torch.Tensor, ...]:
    """``full()`` at the rows of ``mask`` (flat, ``[N]`` bool), computed per row.

    ``full()`` returns tensors ``[N, ...]``; ``compact(index)`` the same computation at the rows
    ``index`` (``[capacity]`` long) only, ``[capacity, ...]``, which must give row ``index[i]``
    of ``full()`` in its row ``i`` (draws made for all ``N`` rows before, then gathered). Returns
    tensors ``[N, ...]`` equal to ``full()`` at every row of ``mask`` (up to the rounding of a
    smaller batch); see the module docstring for how. ``capacity`` 0 (or at least ``N``) calls
    ``full()`` alone.
    """
    global _warned_no_nodes
    n = mask.shape[0]
    if capacity <= 0 or capacity >= n:
        return tuple(full())
    index, fits = reset_rows(mask, capacity)
    if mask.is_cuda and torch.cuda.is_current_stream_capturing():
        if not conditional_nodes_available():
            if not _warned_no_nodes:
                warnings.warn("this torch cannot capture conditional CUDA graph nodes: the reset rows run "
                              "at full size in the graph (env.reset_capacity has no effect)", stacklevel=2)
                _warned_no_nodes = True
            return tuple(full())
        graph = torch.cuda.CUDAGraph.get_currently_capturing_graph()
        spill = ~fits
        graph.begin_capture_to_if_node(fits)
        try:
            outs = tuple(_scatter(r, index, n) for r in compact(index))
        finally:
            graph.end_capture_to_conditional_node()
        graph.begin_capture_to_if_node(spill)
        try:
            for out, value in zip(outs, full(), strict=True):
                out.copy_(value)
        finally:
            graph.end_capture_to_conditional_node()
        return outs
    whole = tuple(full())
    rows = tuple(compact(index))
    if len(rows) != len(whole):
        raise ValueError(f"on_reset_rows: compact gave {len(rows)} tensors, full {len(whole)}")
    return tuple(torch.where(fits, w.index_copy(0, index, r), w) for w, r in zip(whole, rows))

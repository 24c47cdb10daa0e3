"""Sums and prefix sums over the world dimension in chunks of worlds: ``world_sum``,
``world_cumsum``.

A step's statistics and the curriculum reduce per-world values over every world each step (the
episodes that ended, their successes, the slots of failed starts). torch.compile's inductor
reduces a dimension of up to 8192 elements in one Triton program when the result has few
elements (``InductorChoices.reduction_split_factor``: no split below that size on GPUs before
compute capability 10), and it may fuse the per-world work that feeds the sum into that
program: at 8192 worlds a sum into three numbers would then run the success test of every world,
Euler angles included, on one SM. Reducing each chunk of ``WORLDS_PER_CHUNK`` worlds first gives
one program per chunk. Integer counts come out the same; float sums are added in another order.
"""

from __future__ import annotations

import torch

__all__ = ["WORLDS_PER_CHUNK", "world_sum", "world_cumsum"]

WORLDS_PER_CHUNK = 128


def _chunks(n: int) -> int:
    """Chunks of ``WORLDS_PER_CHUNK`` worlds for ``n`` worlds, or 0 (one plain reduction) where
    ``n`` is no multiple of it or a single chunk."""
    return n // WORLDS_PER_CHUNK if n % WORLDS_PER_CHUNK == 0 and n > WORLDS_PER_CHUNK else 0


def world_sum(x: torch.Tensor) -> torch.Tensor:
    """``x.sum(0)`` for ``x`` [worlds, ...]: each chunk of worlds summed first, then the chunks."""
    k = _chunks(x.shape[0])
    if not k:
        return x.sum(0)
    return x.reshape(k, WORLDS_PER_CHUNK, *x.shape[1:]).sum(1).sum(0)


def world_cumsum(x: torch.Tensor) -> torch.Tensor:
    """``torch.cumsum(x, 0)`` for ``x`` [worlds]: the prefix sums within each chunk of worlds, plus
    the sum of the chunks before it."""
    if x.ndim != 1:
        raise ValueError(f"world_cumsum takes one value a world ([worlds]), got shape {tuple(x.shape)}")
    k = _chunks(x.shape[0])
    if not k:
        return torch.cumsum(x, 0)
    within = torch.cumsum(x.reshape(k, WORLDS_PER_CHUNK), 1)
    totals = within[:, -1]
    before = torch.cumsum(totals, 0) - totals
    return (within + before.unsqueeze(1)).reshape(-1)

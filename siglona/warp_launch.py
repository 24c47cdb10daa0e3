"""Warp kernels launched in order with torch's work: on torch's current CUDA stream (so they
order with the torch code around them and go into a CUDA graph that torch captures), or on the
CPU."""

from __future__ import annotations

import torch
import warp as wp

__all__ = ["wp_device", "warp_stream", "launch"]


def wp_device(device: torch.device) -> str:
    """Warp's name of a torch device."""
    return "cpu" if device.type == "cpu" else f"cuda:{device.index or 0}"


_WARP_STREAMS: dict = {}


def warp_stream(ts: "torch.cuda.Stream"):
    """One Warp wrapper per torch CUDA stream, kept for the process: Warp keeps one record per
    CUDA stream, and a dropped wrapper's ``__del__`` erases it (with any capture it holds) even
    while another wrapper of the same stream is in use."""
    key = (ts.device_index, int(ts.cuda_stream))
    w = _WARP_STREAMS.get(key)
    if w is None:
        w = _WARP_STREAMS[key] = wp.stream_from_torch(ts)
    return w


def launch(kernel, dim, inputs: list, device: torch.device) -> None:
    """``wp.launch(kernel, dim, inputs)`` on ``device``: torch's current stream on CUDA. The
    inputs' ``wp.from_torch`` needs Warp initialised first (``wp.init()``, a no-op after the first)."""
    device = torch.device(device)
    stream = warp_stream(torch.cuda.current_stream(device)) if device.type == "cuda" else None
    wp.launch(kernel, dim=dim, inputs=inputs, device=wp_device(device), stream=stream)

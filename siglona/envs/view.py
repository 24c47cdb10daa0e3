"""The camera's view of the object for the worlds of a mask, as one Warp kernel.

A sync-free partial reset (``siglona.envs.batched.SyncFreeReset``) runs every step over every
world and keeps the result of the worlds that ended only. Its observation's costly part is the
object's cloud in the camera frame ([N, P, 3] points and normals, P = 1000) and the count of its
visible points: computed in torch, that is the work of the step's own view a second time, every
step. :func:`reset_view` launches one thread per world and slice of up to ``CHUNK`` points (16
threads a cloud of 1000 points, a slice's points 16 apart, so that a warp's threads write
neighbouring points); the threads of worlds outside the mask return at
once, so a step with a few resets costs a few worlds' work, with no host read and no
data-dependent shape (it goes into a CUDA graph as it is). The speed plan's ``masked_reset``. With every world
in the mask it is the step's view in one pass (``warp_perception``), where the compiled torch
step writes the cloud and reads it back for the count.
"""
from __future__ import annotations

import torch
import warp as wp

from siglona.transforms.geometry import PinholeIntrinsics
from siglona.transforms.masked import thread_count, uint8_mask, visible_weight
from ..warp_launch import launch

__all__ = ["reset_view"]


@wp.func
def _finite(v: wp.vec3) -> wp.vec3:
    out = v
    for k in range(3):
        if not wp.isfinite(v[k]):
            out[k] = 0.0
    return out


@wp.kernel
def _view_kernel(mask: wp.array(dtype=wp.uint8), rot: wp.array(dtype=wp.mat33), shift: wp.array(dtype=wp.vec3),
                 obj: wp.array(dtype=wp.int32), bank_points: wp.array2d(dtype=wp.vec3),
                 bank_normals: wp.array2d(dtype=wp.vec3), threads: int, fx: float, fy: float, cx: float, cy: float,
                 width: float, height: float, near: float, points: wp.array2d(dtype=wp.vec3),
                 normals: wp.array2d(dtype=wp.vec3), count: wp.array(dtype=wp.int32)):
    w, c = wp.tid()
    if mask[w] == wp.uint8(0):
        return
    o = obj[w]
    M = rot[w]
    t = shift[w]
    seen = int(0)
    for i in range(c, points.shape[1], threads):
        p = _finite(M * bank_points[o, i] + t)
        n = _finite(M * bank_normals[o, i])
        points[w, i] = p
        normals[w, i] = n
        if visible_weight(p, n, fx, fy, cx, cy, width, height, near) >= 0.0:
            seen += 1
    wp.atomic_add(count, w, seen)


def reset_view(mask: torch.Tensor, rot: torch.Tensor, shift: torch.Tensor, obj: torch.Tensor,
               bank_points: torch.Tensor, bank_normals: torch.Tensor, intrinsics: PinholeIntrinsics,
               near: float = 1e-3, threads: int | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(points_c [N, P, 3], normals_c [N, P, 3], visible count [N] int32)`` of the worlds of
    ``mask`` ([N] bool or uint8): ``rot`` [N, 3, 3] and ``shift`` [N, 3] map object-frame points
    into the camera frame (``p_c = rot p + shift``), ``obj`` [N] indexes the bank's clouds
    ``[B, P, 3]``.
    Non-finite coordinates become 0; a point counts as visible under the test of
    :func:`siglona.transforms.visibility_weights` (back face, depth above ``near``, inside the
    image). Rows outside the mask are left unwritten (``torch.empty``; their count is 0): what a
    partial reset returns there is not kept. ``threads``: threads a world (default
    :func:`siglona.transforms.masked.slices`, ``CHUNK`` points each)."""
    n, p = obj.shape[0], bank_points.shape[1]
    dev = bank_points.device
    points = torch.empty(n, p, 3, device=dev, dtype=torch.float32)
    normals = torch.empty_like(points)
    count = torch.zeros(n, device=dev, dtype=torch.int32)
    K = intrinsics
    wp.init()
    th = thread_count(threads, p)
    launch(_view_kernel, (n, th), [
        wp.from_torch(uint8_mask(mask, n)), wp.from_torch(rot.contiguous(), dtype=wp.mat33),
        wp.from_torch(shift.contiguous(), dtype=wp.vec3), wp.from_torch(obj.to(torch.int32)),
        wp.from_torch(bank_points.contiguous(), dtype=wp.vec3), wp.from_torch(bank_normals.contiguous(), dtype=wp.vec3),
        th, float(K.fx), float(K.fy), float(K.cx), float(K.cy), float(K.width), float(K.height), float(near),
        wp.from_torch(points, dtype=wp.vec3), wp.from_torch(normals, dtype=wp.vec3), wp.from_torch(count)], dev)
    return points, normals, count

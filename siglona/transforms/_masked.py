"""The weighted moments of the Sigma Points for the rows of a reset mask only, as two Warp kernels
(``SigmaPointTransform(masked_reset=True)``): one thread per row and 32 points, which adds their
share into its row's sums (atomic adds); the threads of rows outside the mask return at once, so
a partial reset that runs every step over every row (a sync-free reset) costs the reset rows'
work only, with no host read and no data-dependent shape. The order of the adds varies, so the
sums vary in their last bits from run to run."""
from __future__ import annotations

import torch
import warp as wp

from siglona.transforms._geometry import PinholeIntrinsics
from siglona.warp_launch import launch

__all__ = ["masked_moments", "visible_weight"]


@wp.func
def visible_weight(p: wp.vec3, n: wp.vec3, fx: float, fy: float, cx: float, cy: float, width: float,
                   height: float, near: float) -> float:
    """The solid-angle weight of a visible point, -1 for a point not seen (visibility_weights)."""
    z = p[2]
    zs = wp.max(z, near)
    u = fx * p[0] / zs + cx
    v = fy * p[1] / zs + cy
    ndotp = wp.dot(n, p)
    if ndotp < 0.0 and z > near and u >= 0.0 and u < width and v >= 0.0 and v < height:
        r = wp.max(wp.length(p), near)
        return wp.max(-ndotp / (r * r * r), 0.0)
    return -1.0


CHUNK = 32  # points a thread adds up: a launch of rows x P / 32 threads, most of which exit at once


@wp.kernel
def _sums_kernel(mask: wp.array(dtype=wp.uint8), points: wp.array2d(dtype=wp.vec3), normals: wp.array2d(dtype=wp.vec3),
                 fx: float, fy: float, cx: float, cy: float, width: float, height: float, near: float,
                 count: wp.array(dtype=wp.int32), total: wp.array(dtype=float), first: wp.array(dtype=wp.vec3)):
    w, c = wp.tid()
    if mask[w] == wp.uint8(0):
        return
    npts = points.shape[1]
    seen = int(0)
    tot = float(0.0)
    s = wp.vec3(0.0)
    for j in range(CHUNK):
        i = c * CHUNK + j
        if i < npts:
            p = points[w, i]
            wt = visible_weight(p, normals[w, i], fx, fy, cx, cy, width, height, near)
            if wt >= 0.0:
                seen += 1
                tot += wt
                s += wt * p
    wp.atomic_add(count, w, seen)
    wp.atomic_add(total, w, tot)
    wp.atomic_add(first, w, s)


@wp.kernel
def _cov_kernel(mask: wp.array(dtype=wp.uint8), points: wp.array2d(dtype=wp.vec3), normals: wp.array2d(dtype=wp.vec3),
                fx: float, fy: float, cx: float, cy: float, width: float, height: float, near: float, tiny: float,
                total: wp.array(dtype=float), first: wp.array(dtype=wp.vec3), cov: wp.array(dtype=wp.mat33)):
    w, c = wp.tid()
    if mask[w] == wp.uint8(0):
        return
    npts = points.shape[1]
    inv = 1.0 / wp.max(total[w], tiny)
    m = first[w] * inv
    acc = wp.mat33(0.0)
    for j in range(CHUNK):
        i = c * CHUNK + j
        if i < npts:
            p = points[w, i]
            wt = visible_weight(p, normals[w, i], fx, fy, cx, cy, width, height, near)
            if wt > 0.0:
                d = p - m
                acc += wp.outer((wt * inv) * d, d)
    wp.atomic_add(cov, w, acc)


def masked_moments(mask: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, intrinsics: PinholeIntrinsics,
                   near: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(count [B] long, mu [B, 3], cov [B, 3, 3])`` of the visible-weighted clouds ``points`` /
    ``normals`` ``[B, N, 3]`` (float32) at the rows of ``mask`` ([B] bool), as
    :func:`siglona.transforms.weighted_sigma_points` computes them from
    :func:`siglona.transforms.visibility_weights`: the visible count, the weighted centroid and
    the centred covariance of the normalised weights. Rows outside the mask are zeros."""
    b, n = points.shape[0], points.shape[1]
    dev = points.device
    count = torch.zeros(b, device=dev, dtype=torch.int32)
    total = torch.zeros(b, device=dev, dtype=torch.float32)
    first = torch.zeros(b, 3, device=dev, dtype=torch.float32)
    cov = torch.zeros(b, 3, 3, device=dev, dtype=torch.float32)
    K = intrinsics
    wp.init()
    m = wp.from_torch(mask.reshape(b).to(torch.uint8))
    pts, nrm = wp.from_torch(points.contiguous(), dtype=wp.vec3), wp.from_torch(normals.contiguous(), dtype=wp.vec3)
    cam = [float(K.fx), float(K.fy), float(K.cx), float(K.cy), float(K.width), float(K.height), float(near)]
    tiny = float(torch.finfo(torch.float32).tiny)
    t_wp, f_wp = wp.from_torch(total), wp.from_torch(first, dtype=wp.vec3)
    chunks = (n + CHUNK - 1) // CHUNK
    launch(_sums_kernel, (b, chunks), [m, pts, nrm, *cam, wp.from_torch(count), t_wp, f_wp], dev)
    launch(_cov_kernel, (b, chunks), [m, pts, nrm, *cam, tiny, t_wp, f_wp, wp.from_torch(cov, dtype=wp.mat33)], dev)
    mu = first / total.clamp_min(tiny).unsqueeze(-1)
    return count.long(), mu, cov

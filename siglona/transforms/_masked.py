"""The weighted moments of the Sigma Points for the rows of a reset mask only, as one Warp kernel
(``SigmaPointTransform(masked_reset=True)``): one thread per row; the threads of rows outside the
mask return at once, so a partial reset that runs every step over every row (a sync-free reset)
costs the reset rows' work only, with no host read and no data-dependent shape."""

from __future__ import annotations

import torch
import warp as wp

from siglona.transforms._geometry import PinholeIntrinsics
from siglona.warp_launch import launch, ready

__all__ = ["masked_moments"]


@wp.func
def _weight(p: wp.vec3, n: wp.vec3, fx: float, fy: float, cx: float, cy: float, width: float, height: float,
            near: float) -> float:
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


@wp.kernel
def _moments_kernel(mask: wp.array(dtype=wp.uint8), points: wp.array2d(dtype=wp.vec3),
                    normals: wp.array2d(dtype=wp.vec3), fx: float, fy: float, cx: float, cy: float,
                    width: float, height: float, near: float, tiny: float, count: wp.array(dtype=wp.int32),
                    mu: wp.array(dtype=wp.vec3), cov: wp.array(dtype=wp.mat33)):
    w = wp.tid()
    if mask[w] == wp.uint8(0):
        return
    npts = points.shape[1]
    total = float(0.0)
    seen = int(0)
    for i in range(npts):
        wt = _weight(points[w, i], normals[w, i], fx, fy, cx, cy, width, height, near)
        if wt >= 0.0:
            total += wt
            seen += 1
    inv = 1.0 / wp.max(total, tiny)
    m = wp.vec3(0.0)
    for i in range(npts):
        wt = _weight(points[w, i], normals[w, i], fx, fy, cx, cy, width, height, near)
        if wt > 0.0:
            m += (wt * inv) * points[w, i]
    c = wp.mat33(0.0)
    for i in range(npts):
        wt = _weight(points[w, i], normals[w, i], fx, fy, cx, cy, width, height, near)
        if wt > 0.0:
            d = points[w, i] - m
            c += wp.outer((wt * inv) * d, d)
    count[w] = seen
    mu[w] = m
    cov[w] = c


def masked_moments(mask: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, intrinsics: PinholeIntrinsics,
                   near: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(count [B] long, mu [B, 3], cov [B, 3, 3])`` of the visible-weighted clouds ``points`` /
    ``normals`` ``[B, N, 3]`` (float32) at the rows of ``mask`` ([B] bool), as
    :func:`siglona.transforms.weighted_sigma_points` computes them from
    :func:`siglona.transforms.visibility_weights`: the visible count, the weighted centroid and
    the centred covariance of the normalised weights. Rows outside the mask are zeros."""
    b = points.shape[0]
    dev = points.device
    count = torch.zeros(b, device=dev, dtype=torch.int32)
    mu = torch.zeros(b, 3, device=dev, dtype=torch.float32)
    cov = torch.zeros(b, 3, 3, device=dev, dtype=torch.float32)
    K = intrinsics
    ready()
    launch(_moments_kernel, b, [
        wp.from_torch(mask.reshape(b).to(torch.uint8)), wp.from_torch(points.contiguous(), dtype=wp.vec3),
        wp.from_torch(normals.contiguous(), dtype=wp.vec3), float(K.fx), float(K.fy), float(K.cx), float(K.cy),
        float(K.width), float(K.height), float(near), float(torch.finfo(torch.float32).tiny),
        wp.from_torch(count), wp.from_torch(mu, dtype=wp.vec3), wp.from_torch(cov, dtype=wp.mat33)], dev)
    return count.long(), mu, cov

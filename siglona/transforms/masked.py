"""The visible-weighted moments of a cloud in one Warp kernel, for the rows of a mask: the Sigma
Points' partial reset of the reset rows only (``SigmaPointTransform(masked_reset=True)``), and
their step over every row (``warp_step=True``).

One thread per row and per slice of up to ``CHUNK`` points (16 threads a cloud of 1000 points; a
slice's points are 16 apart, so that the threads of a warp read neighbouring points; ``threads``
picks another count) adds its points' shares into its row's sums (atomic adds); the threads of
rows outside the mask return at once, so a partial reset that runs every
step over every row (a sync-free reset) costs the reset rows' work only, with no host read and no
data-dependent shape. One pass over the cloud: the second moments are summed about the row's
first point (the shifted form of the covariance, which keeps float32's rounding relative to the
object's size, not to its distance) and centred afterwards. The order of the adds varies, so the
sums vary in their last bits from run to run."""
from __future__ import annotations

import torch
import warp as wp

from siglona.transforms.geometry import PinholeIntrinsics
from siglona.warp_launch import launch

__all__ = ["masked_moments", "moment_sums", "moments_from_sums", "visible_weight"]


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


# Points a thread adds up by default: a launch of rows x ceil(P / CHUNK) threads. 64 (16 threads a
# cloud of 1000 points) was the fastest of 8, 16, 32 and 64 threads a cloud for both the moments
# and the view at 8192 clouds on a GPU (benchmarks/perception_kernels.py --threads 8 16 32 64).
CHUNK = 64


def slices(npts: int) -> int:
    """Threads per row of a cloud of ``npts`` points (each takes every ``slices``-th point)."""
    return (npts + CHUNK - 1) // CHUNK


def thread_count(threads: int | None, npts: int) -> int:
    """``threads`` (threads a row, a positive int), or :func:`slices` of ``npts`` if None."""
    if threads is None:
        return slices(npts)
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive int (threads a cloud), got {threads!r}")
    return threads


def uint8_mask(mask: torch.Tensor, rows: int) -> torch.Tensor:
    """``mask`` ([rows] or [rows, 1], bool or uint8) as the kernels' flat uint8 mask (no copy if it
    is one already)."""
    m = mask.reshape(rows)
    return m if m.dtype == torch.uint8 else m.to(torch.uint8)


@wp.kernel
def _moments_kernel(mask: wp.array(dtype=wp.uint8), points: wp.array2d(dtype=wp.vec3),
                    normals: wp.array2d(dtype=wp.vec3), threads: int, fx: float, fy: float, cx: float, cy: float,
                    width: float, height: float, near: float, count: wp.array(dtype=wp.int32), total: wp.array(dtype=float),
                    origin: wp.array(dtype=wp.vec3), first: wp.array(dtype=wp.vec3),
                    second: wp.array(dtype=wp.mat33)):
    w, c = wp.tid()
    if mask[w] == wp.uint8(0):
        return
    o = points[w, 0]
    if c == 0:
        origin[w] = o
    seen = int(0)
    tot = float(0.0)
    s = wp.vec3(0.0)
    ss = wp.mat33(0.0)
    for i in range(c, points.shape[1], threads):
        p = points[w, i]
        wt = visible_weight(p, normals[w, i], fx, fy, cx, cy, width, height, near)
        if wt >= 0.0:
            seen += 1
            d = p - o
            tot += wt
            s += wt * d
            ss += wp.outer(wt * d, d)
    wp.atomic_add(count, w, seen)
    wp.atomic_add(total, w, tot)
    wp.atomic_add(first, w, s)
    wp.atomic_add(second, w, ss)


def moment_sums(mask: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, intrinsics: PinholeIntrinsics,
                near: float = 1e-3, threads: int | None = None) -> tuple[torch.Tensor, ...]:
    """The sums of the rows of ``mask`` ([B] bool or uint8) of the clouds ``points`` / ``normals``
    ``[B, N, 3]`` (float32), each point with the weight of
    :func:`siglona.transforms.visibility_weights`, in one kernel: ``(count [B] int32, total [B],
    origin [B, 3], first [B, 3], second [B, 3, 3])``: the visible points, their weights' sum, the
    row's first point ``o`` and the weighted sums of ``p - o`` and of ``(p - o)(p - o)^T``. Rows
    outside the mask are zeros. :func:`moments_from_sums` makes the moments of them. ``threads``:
    threads a row (default :func:`slices`, ``CHUNK`` points each)."""
    b, n = points.shape[0], points.shape[1]
    dev = points.device
    z = lambda *s: torch.zeros(b, *s, device=dev, dtype=torch.float32)  # noqa: E731
    count = torch.zeros(b, device=dev, dtype=torch.int32)
    total, origin, first, second = z(), z(3), z(3), z(3, 3)
    K = intrinsics
    wp.init()
    m = wp.from_torch(uint8_mask(mask, b))
    pts, nrm = wp.from_torch(points.contiguous(), dtype=wp.vec3), wp.from_torch(normals.contiguous(), dtype=wp.vec3)
    cam = [float(K.fx), float(K.fy), float(K.cx), float(K.cy), float(K.width), float(K.height), float(near)]
    th = thread_count(threads, n)
    launch(_moments_kernel, (b, th), [
        m, pts, nrm, th, *cam, wp.from_torch(count), wp.from_torch(total), wp.from_torch(origin, dtype=wp.vec3),
        wp.from_torch(first, dtype=wp.vec3), wp.from_torch(second, dtype=wp.mat33)], dev)
    return count, total, origin, first, second


def moments_from_sums(count, total, origin, first, second):
    """``(count [B] long, mu [B, 3], cov [B, 3, 3])`` of :func:`moment_sums`: the weighted
    centroid and the centred covariance of the normalised weights (zeros for a row without a
    visible point)."""
    tiny = torch.finfo(total.dtype).tiny
    inv = 1.0 / total.clamp_min(tiny)
    m = first * inv.unsqueeze(-1)  # the centroid about the origin
    seen = (total > 0).unsqueeze(-1)
    mu = torch.where(seen, origin + m, torch.zeros_like(m))
    cov = second * inv[..., None, None] - m.unsqueeze(-1) * m.unsqueeze(-2)
    return count.long(), mu, cov


def masked_moments(mask: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, intrinsics: PinholeIntrinsics,
                   near: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(count [B] long, mu [B, 3], cov [B, 3, 3])`` of the visible-weighted clouds ``points`` /
    ``normals`` ``[B, N, 3]`` (float32) at the rows of ``mask`` ([B] bool), as
    :func:`siglona.transforms.weighted_sigma_points` computes them from
    :func:`siglona.transforms.visibility_weights`: the visible count, the weighted centroid and
    the centred covariance of the normalised weights. Rows outside the mask are zeros."""
    return moments_from_sums(*moment_sums(mask, points, normals, intrinsics, near))

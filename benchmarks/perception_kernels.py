"""The step's perception over every world, torch against Warp: the env's view of the object (its
cloud in the camera frame and the count of its visible points) and the Sigma Points' weighted
moments, at ``--nworld`` clouds of ``--points`` points.

Rows: the compiled torch step (what a speed plan without ``warp_perception`` runs; eager on the CPU
unless ``--compile``), the package's Warp kernels (``siglona.envs.view.reset_view``,
``siglona.transforms.masked.moment_sums``: ``slices(points)`` threads a cloud, 16 for 1000 points,
what the plan's ``warp_perception`` runs), and the same kernels with ``--threads`` threads a cloud
(their ``threads`` argument), to see whether fewer atomic adds into a cloud's sums pay: ``CHUNK``
in ``siglona/transforms/masked.py`` sets the default (points a thread). Each row
gives ms a call (median of ``--iters``), its ratio to the torch row, the cloud's bytes read or
written per second, and its largest difference to the torch row's result.

    python benchmarks/perception_kernels.py [--device cuda] [--nworld 8192] [--threads 8 16 32 64]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from siglona.envs.view import reset_view
from siglona.transforms import PinholeIntrinsics, compute_sigma_points, visibility_weights
from siglona.transforms.geometry import rotate_vectors
from siglona.transforms.masked import moment_sums, moments_from_sums, slices

K = PinholeIntrinsics()


def view_torch(M, t, obj, bank_p, bank_n):
    """The env's torch view (``LocoManipEnv._clouds`` and ``_visible_count``)."""
    fin = lambda x: torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)  # noqa: E731
    pts = fin(rotate_vectors(M, bank_p[obj]) + t.unsqueeze(1))
    nrm = fin(rotate_vectors(M, bank_n[obj]))
    return pts, nrm, visibility_weights(pts, nrm, K)[0].sum(-1)


def view_threads(threads, M, t, obj, bank_p, bank_n):
    """The package's view kernel over every world with ``threads`` threads a cloud."""
    ones = torch.ones(obj.shape[0], dtype=torch.uint8, device=bank_p.device)
    return reset_view(ones, M, t, obj, bank_p, bank_n, K, threads=threads)


def moments_torch(points, normals, alpha):
    """The transform's torch step (``SigmaPointTransform`` without ``warp_step``): its moments
    and Sigma Points, with the visible set and weights it returns."""
    return compute_sigma_points(points, normals, alpha, K)


def moments_threads(threads, points, normals):
    """The package's moments kernel over every row with ``threads`` threads a cloud."""
    ones = torch.ones(points.shape[0], dtype=torch.uint8, device=points.device)
    return moment_sums(ones, points, normals, K, threads=threads)


def clouds(nworld, npts, device, seed=0):
    """Ellipsoid surfaces (8 shapes) 0.6-1.2 m ahead of the camera at random orientations."""
    g = torch.Generator().manual_seed(seed)
    u = torch.nn.functional.normalize(torch.randn(8, npts, 3, generator=g), dim=-1)
    axes = 0.03 + 0.12 * torch.rand(8, 1, 3, generator=g)
    bank_p, bank_n = u * axes, torch.nn.functional.normalize(u / axes, dim=-1)
    q = torch.nn.functional.normalize(torch.randn(nworld, 4, generator=g), dim=-1)
    from siglona.envs.rotations import quat_to_mat

    M = quat_to_mat(q)
    t = torch.stack([0.4 * torch.rand(nworld, generator=g) - 0.2, 0.2 * torch.rand(nworld, generator=g) - 0.1,
                     0.6 + 0.6 * torch.rand(nworld, generator=g)], -1)
    obj = torch.randint(0, 8, (nworld,), generator=g, dtype=torch.int32)
    return [x.to(device).contiguous() for x in (M, t, obj, bank_p, bank_n)]


def timed(fn, iters, device):
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    out = fn()
    sync()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--nworld", type=int, default=None)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--threads", type=int, nargs="+", default=[8, 16, 32, 64])
    ap.add_argument("--compile", action="store_true", help="compile the torch rows on the CPU too")
    args = ap.parse_args(argv)
    dev = args.device
    cuda = torch.device(dev).type == "cuda"
    n = args.nworld or (8192 if cuda else 256)
    M, t, obj, bank_p, bank_n = clouds(n, args.points, dev)
    alpha = torch.full((n,), 1.2, device=dev)
    compiled = cuda or args.compile
    vt = torch.compile(view_torch) if compiled else view_torch
    mt = torch.compile(moments_torch) if compiled else moments_torch
    ones = torch.ones(n, dtype=torch.uint8, device=dev)
    cloud_mb = n * args.points * 6 * 4 / 1e6  # points and normals, float32
    rows = []

    obj_long = obj.long()  # the env's index
    ms, ref_view = timed(lambda: vt(M, t, obj_long, bank_p, bank_n), args.iters, dev)
    rows.append(("view, torch" + (" (compiled)" if compiled else ""), ms, 0.0))
    ms, out = timed(lambda: reset_view(ones, M, t, obj, bank_p, bank_n, K), args.iters, dev)
    rows.append((f"view, reset_view ({slices(args.points)} threads a cloud)", ms, _view_diff(out, ref_view)))
    for th in args.threads:
        ms, out = timed(lambda th=th: reset_view(ones, M, t, obj, bank_p, bank_n, K, threads=th), args.iters, dev)
        rows.append((f"view, {th} threads a cloud", ms, _view_diff(out, ref_view)))
    pts, nrm = ref_view[0].contiguous(), ref_view[1].contiguous()
    ms, ref_sig = timed(lambda: mt(pts, nrm, alpha), args.iters, dev)
    _, _, vis, wts = ref_sig
    ref_mom = _torch_moments(pts, wts, vis)
    rows.append(("moments, torch step" + (" (compiled)" if compiled else ""), ms, 0.0))
    ms, out = timed(lambda: moment_sums(ones, pts, nrm, K), args.iters, dev)
    rows.append((f"moments, moment_sums ({slices(args.points)} threads a cloud)", ms, _mom_diff(out, ref_mom)))
    for th in args.threads:
        ms, out = timed(lambda th=th: moment_sums(ones, pts, nrm, K, threads=th), args.iters, dev)
        rows.append((f"moments, {th} threads a cloud", ms, _mom_diff(out, ref_mom)))

    name = torch.cuda.get_device_name(dev) if cuda else "cpu"
    print(f"\nperception kernels on {name}: {n} clouds of {args.points} points ({cloud_mb:.0f} MB of points and "
          f"normals), median of {args.iters} calls")
    print(f"{'row':<44}{'ms':>9}{'ratio':>8}{'GB/s':>8}{'max diff':>11}")
    base = {"view": rows[0][1], "moments": rows[2 + len(args.threads)][1]}
    for label, ms, diff in rows:
        r = base[label.split(",")[0]] / ms
        print(f"{label:<44}{ms:>9.3f}{r:>7.2f}x{cloud_mb / ms:>8.1f}{diff:>11.2e}")


def _view_diff(out, ref):
    return max(float((out[0] - ref[0]).abs().max()), float((out[1] - ref[1]).abs().max()),
               float((out[2].long() - ref[2].long()).abs().max()))


def _torch_moments(points, weights, visible):
    total = weights.sum(-1, keepdim=True)
    wn = weights / total.clamp_min(torch.finfo(points.dtype).tiny)
    mu = (wn.unsqueeze(-1) * points).sum(-2)
    d = points - mu.unsqueeze(-2)
    cov = ((wn.unsqueeze(-1) * d).unsqueeze(-1) * d.unsqueeze(-2)).sum(-3)
    return visible.sum(-1), mu, cov


def _mom_diff(sums, ref):
    count, mu, cov = moments_from_sums(*sums)
    return max(float((count - ref[0]).abs().max()), float((mu - ref[1]).abs().max()),
               float((cov - ref[2]).abs().max()))


if __name__ == "__main__":
    main()

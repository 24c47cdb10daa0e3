"""Sigma Points of a partially visible object (SigLoMa paper, section 3.2)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded

from siglona.transforms.geometry import as_intrinsics, PinholeIntrinsics, project_points, symmetric_eig3
from siglona.transforms.masked import moment_sums, moments_from_sums
from siglona.transforms._stateful import PerceptionTransform

__all__ = ["SigmaPointTransform", "compute_sigma_points", "sigma_points_from_moments", "sigma_points_uvd",
           "NUM_SIGMA_POINTS"]

NUM_SIGMA_POINTS = 7


def compute_sigma_points(
    points_c: torch.Tensor,
    normals_c: torch.Tensor,
    alpha: torch.Tensor | float,
    intrinsics: PinholeIntrinsics | None = None,
    min_visible: int = 10,
    near: float = 1e-3,
    min_spread: float = 1e-9,
):
    """Sigma Points of the visible part of a point cloud, batched and sync-free.

    Args:
        points_c: ``[*B, N, 3]`` surface points in the camera frame (OpenCV).
        normals_c: ``[*B, N, 3]`` unit outward normals in the camera frame.
        alpha: ``[*B]`` tensor or a float, the spread factor.
        intrinsics: pinhole model, defaults to the FACTS.md camera.
        min_visible: fewer visible points than this makes the result invalid.
        near: a point must have ``z > near`` to be visible.
        min_spread: the second-largest eigenvalue (m^2) must exceed this for a valid result
            (collinear or coincident visible points are not valid).

    Visible set: back-face test ``n . p < 0`` AND the projection lies in the image
    (``0 <= u < W``, ``0 <= v < H``) AND ``z > near``. No occlusion test. Weights
    ``w_i = max(0, -n . p / |p|^3)`` on visible points, 0 elsewhere (normalised to sum 1
    for the moments). Weighted centroid ``mu`` and covariance ``Sigma`` (centred), eigen-pairs
    ``(lambda_k, e_k)`` with ``lambda_1 >= lambda_2 >= lambda_3`` (see
    :func:`~siglona.transforms.geometry.symmetric_eig3` for the sign convention: the
    largest-magnitude component of each ``e_k`` is positive).

    Returns:
        ``(sigma [*B, 7, 3], valid [*B] bool, visible [*B, N] bool, weights [*B, N])`` with the
        7 points ordered ``[mu, mu + a1, mu - a1, mu + a2, mu - a2, mu + a3, mu - a3]`` where
        ``a_k = alpha sqrt(lambda_k) e_k``. Invalid entries of ``sigma`` are exactly 0.
    """
    visible, weights = visibility_weights(points_c, normals_c, intrinsics, near)
    sigma, valid = weighted_sigma_points(points_c, weights, visible.sum(-1), alpha, min_visible, min_spread)
    return sigma, valid, visible, weights


def visibility_weights(points_c: torch.Tensor, normals_c: torch.Tensor, intrinsics=None, near: float = 1e-3):
    """Visible set and solid-angle weights of a cloud (see :func:`compute_sigma_points`):
    ``(visible [*B, N] bool, weights [*B, N])``."""
    K = as_intrinsics(intrinsics)
    p, n = points_c, normals_c
    u, v, z = project_points(p, K, near)
    ndotp = (n * p).sum(-1)
    visible = (ndotp < 0) & (z > near) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    r = p.norm(dim=-1).clamp_min(near)
    weights = torch.where(visible, (-ndotp / (r * r * r)).clamp_min(0.0), torch.zeros_like(ndotp))
    return visible, weights


def weighted_sigma_points(points: torch.Tensor, weights: torch.Tensor, count: torch.Tensor,
                          alpha: torch.Tensor | float, min_visible: int = 10, min_spread: float = 1e-9):
    """The 7 Sigma Points of a weighted cloud ``points [*B, N, 3]`` with ``weights [*B, N]``
    (zero weight = not part of the cloud) and ``count [*B]`` points in it; ``(sigma, valid)``.

    Used with the solid-angle weights of :func:`visibility_weights` in simulation and with
    uniform weights on back-projected depth pixels on the robot (pixel density already carries
    the solid-angle weighting there)."""
    p = points
    total = weights.sum(-1, keepdim=True)
    wn = weights / total.clamp_min(torch.finfo(p.dtype).tiny)
    mu = (wn.unsqueeze(-1) * p).sum(-2)  # [*B, 3]
    d = p - mu.unsqueeze(-2)
    # sum_i w_i d_i d_i^T as a broadcast product and a sum, not (w d)^T @ d: that batched GEMM
    # (3x3 out, an inner size of N) is a cuBLAS call torch.compile cannot fuse, and it was
    # among the largest kernels of the collection step on a GPU
    wd = wn.unsqueeze(-1) * d
    cov = (wd.unsqueeze(-1) * d.unsqueeze(-2)).sum(-3)  # [*B, 3, 3]
    return sigma_points_from_moments(mu, cov, count, alpha, min_visible, min_spread)


def sigma_points_from_moments(mu: torch.Tensor, cov: torch.Tensor, count: torch.Tensor, alpha: torch.Tensor | float,
                              min_visible: int = 10, min_spread: float = 1e-9):
    """The 7 Sigma Points ``(sigma [*B, 7, 3], valid [*B])`` of a cloud's weighted centroid
    ``mu [*B, 3]``, centred covariance ``cov [*B, 3, 3]`` and point count ``count [*B]`` (the last
    step of :func:`weighted_sigma_points`)."""
    p = mu
    batch = p.shape[:-1]
    valid = count >= min_visible
    evals, evecs = symmetric_eig3(cov)
    # A cloud without a 2-D spread (all points on a line, or one point repeated) has no usable
    # shape: not valid. Planar clouds (one face seen head-on) stay valid.
    valid = valid & torch.isfinite(evals).all(-1) & (evals[..., 1] > min_spread)
    if not isinstance(alpha, torch.Tensor):
        alpha = torch.full(batch, float(alpha), dtype=p.dtype, device=p.device)
    axes = (alpha.to(p.dtype)[..., None, None] * evals.clamp_min(0.0).sqrt().unsqueeze(-2) * evecs)
    axes = axes.transpose(-1, -2)  # [*B, k, 3]: row k is a_k
    mu_ = mu.unsqueeze(-2)
    sigma = torch.cat(
        [mu_, mu_ + axes[..., 0:1, :], mu_ - axes[..., 0:1, :], mu_ + axes[..., 1:2, :],
         mu_ - axes[..., 1:2, :], mu_ + axes[..., 2:3, :], mu_ - axes[..., 2:3, :]],
        dim=-2,
    )
    sigma = torch.where(valid[..., None, None], sigma, torch.zeros_like(sigma))
    sigma = torch.nan_to_num(sigma, nan=0.0, posinf=0.0, neginf=0.0)
    return sigma, valid


def sigma_points_from_sums(count, total, origin, first, second, alpha, min_visible: int = 10,
                           min_spread: float = 1e-9):
    """:func:`sigma_points_from_moments` of the sums of
    :func:`siglona.transforms.masked.moment_sums`."""
    count, mu, cov = moments_from_sums(count, total, origin, first, second)
    return sigma_points_from_moments(mu, cov, count, alpha, min_visible, min_spread)


def sigma_points_uvd(sigma: torch.Tensor, intrinsics: PinholeIntrinsics | None = None, near: float = 1e-3):
    """``(u, v, depth)`` of points ``[..., 3]`` (pixels, pixels, metres); depth clamped for the division."""
    u, v, z = project_points(sigma, as_intrinsics(intrinsics), near)
    return torch.stack([u, v, z], dim=-1)


class SigmaPointTransform(PerceptionTransform):
    """Turns an object point cloud seen by the camera into 7 Sigma Points and a validity flag.

    Reads (``in_keys``, in this order):
        * ``"points_c"`` ``[*B, N, 3]`` float: object surface points in the current camera frame.
        * ``"normals_c"`` ``[*B, N, 3]`` float: their unit outward normals, same frame.

    Writes (``out_keys``, in this order):
        * ``"sigma_points"`` ``[*B, 7, 3]`` float: ``[mu, mu +- a1, mu +- a2, mu +- a3]``
          (see :func:`compute_sigma_points`), zeros where invalid.
        * ``"sigma_valid"`` ``[*B]`` bool: at least ``min_visible`` visible points.
        * ``uvd_key`` (optional, e.g. ``"sigma_uvd"``) ``[*B, 7, 3]``: pixel ``u``, ``v`` and
          depth of each Sigma Point, zeros where invalid.
        * ``alpha_key`` (optional) ``[*B]``: the spread factor of the episode.

    State: the spread factor ``alpha ~ U(alpha_range)`` per env, resampled at every (partial)
    reset from the transform's own generator (paper: per episode).

    Args:
        in_keys, out_keys: see above.
        uvd_key, alpha_key: optional extra outputs (``None``: not written).
        intrinsics: :class:`PinholeIntrinsics` (or mapping / 6-sequence); FACTS.md defaults.
        alpha_range: ``(low, high)`` of the uniform spread factor, default ``(1.0, 1.5)``.
        min_visible: validity threshold on the number of visible points (default 10).
        near: minimum depth of a visible point (default 1e-3 m).
        seed: seed of the transform's generator.
        reset_key: the reset entry to read; defaults to the parent's single reset key.
        compile: run :func:`compute_sigma_points` through ``torch.compile`` (static shapes, the
            default inductor mode): its ~250 small ops become a few fused kernels. The first
            call compiles (seconds); a new batch or cloud size compiles again.
        masked_reset: a partial reset computes the visible-weighted moments of the reset rows
            only, in one Warp kernel whose threads of the other rows return at once
            (``siglona.transforms.masked.moment_sums``; one flat batch dimension, float32), for
            resets that run every step over every row (a sync-free reset). The same Sigma Points
            up to the rounding of another summation; rows outside the mask, which a partial
            reset does not keep, get those of an empty cloud. Default off.
        warp_step: a step computes the moments of every row in the same Warp kernel, in one pass
            over the cloud, where the compiled torch step reads it three times (one flat batch
            dimension, float32; other inputs take the torch step). The same Sigma Points up to
            the rounding of another summation. Default off.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from siglona.transforms import SigmaPointTransform
        >>> n = torch.nn.functional.normalize(torch.randn(4, 500, 3), dim=-1)
        >>> pts = 0.05 * n + torch.tensor([0.0, 0.1, 1.0])    # spheres 1 m ahead
        >>> td = TensorDict({"points_c": pts, "normals_c": n}, batch_size=[4])
        >>> td = SigmaPointTransform(uvd_key="sigma_uvd")(td)
        >>> td["sigma_points"].shape, td["sigma_valid"].all().item()
        (torch.Size([4, 7, 3]), True)

    Inside an env: ``TransformedEnv(env, SigmaPointTransform())`` with any env that writes
    the two input keys.
    """

    _pure_step = staticmethod(compute_sigma_points)  # what ``compiled`` sends through torch.compile

    def __init__(
        self,
        in_keys: Sequence[NestedKey] = ("points_c", "normals_c"),
        out_keys: Sequence[NestedKey] = ("sigma_points", "sigma_valid"),
        *,
        uvd_key: NestedKey | None = None,
        alpha_key: NestedKey | None = None,
        intrinsics=None,
        alpha_range: tuple[float, float] = (1.0, 1.5),
        min_visible: int = 10,
        near: float = 1e-3,
        seed: int = 0,
        reset_key: NestedKey | None = None,
        compile: bool = False,
        masked_reset: bool = False,
        warp_step: bool = False,
    ):
        in_keys, out_keys = list(in_keys), list(out_keys)
        if len(in_keys) != 2 or len(out_keys) != 2:
            raise ValueError("SigmaPointTransform takes in_keys=(points, normals) and out_keys=(sigma, valid)")
        if not isinstance(masked_reset, bool):
            raise ValueError(f"SigmaPointTransform: masked_reset must be True or False, got {masked_reset!r}")
        if not isinstance(warp_step, bool):
            raise ValueError(f"SigmaPointTransform: warp_step must be True or False, got {warp_step!r}")
        super().__init__(in_keys, out_keys, seed=seed, reset_key=reset_key)
        self.masked_reset = bool(masked_reset)
        self.warp_step = bool(warp_step)
        self._all_rows: torch.Tensor | None = None  # the mask of warp_step: every row (uint8)
        self._moments_compiled = None
        self.compiled = compile
        self.uvd_key = uvd_key
        self.alpha_key = alpha_key
        self.intrinsics = as_intrinsics(intrinsics)
        self.alpha_range = (float(alpha_range[0]), float(alpha_range[1]))
        self.min_visible = int(min_visible)
        self.near = float(near)
        self.alpha: torch.Tensor | None = None

    # ------------------------------------------------------------------ state
    def _sample_alpha(self, batch_shape, device, dtype):
        lo, hi = self.alpha_range
        g = self.generator(device)
        return lo + (hi - lo) * torch.rand(batch_shape, generator=g, device=device, dtype=dtype)

    def _ensure_state(self, points):
        batch, device = points.shape[:-2], points.device
        if not self._state_matches(batch, device):
            self.alpha = self._sample_alpha(batch, device, points.dtype)
            self._mark_state(batch, device)

    # ------------------------------------------------------------------ compute
    def _compute(self, td: TensorDictBase, mask: torch.Tensor | None = None) -> TensorDictBase:
        points = self._get_input(td, self.in_keys[0])
        normals = self._get_input(td, self.in_keys[1])
        self._ensure_state(points)
        # the Warp kernel: a step under warp_step (every row), a partial reset under masked_reset
        warp = points.ndim == 3 and points.dtype == torch.float32 and (
            self.warp_step if mask is None else self.masked_reset)
        if warp:
            sums = moment_sums(self._every_row(points) if mask is None else mask, points, normals,
                               self.intrinsics, self.near)
            sigma, valid = self._moments_fn(*sums, self.alpha, self.min_visible)
        else:
            sigma, valid, _, _ = self._step_fn(points, normals, self.alpha, self.intrinsics, self.min_visible,
                                               self.near)
        td.set(self.out_keys[0], sigma)
        td.set(self.out_keys[1], valid)
        if self.uvd_key is not None:
            uvd = sigma_points_uvd(sigma, self.intrinsics, self.near)
            td.set(self.uvd_key, torch.where(valid[..., None, None], uvd, torch.zeros_like(uvd)))
        if self.alpha_key is not None:
            td.set(self.alpha_key, self.alpha.clone())
        return td

    def _every_row(self, points: torch.Tensor) -> torch.Tensor:
        """The mask of ``warp_step``: every row (uint8), kept for the batch and device of
        ``points``."""
        rows = self._all_rows
        if rows is None or rows.shape[0] != points.shape[0] or rows.device != points.device:
            rows = self._all_rows = torch.ones(points.shape[0], dtype=torch.uint8, device=points.device)
        return rows

    @property
    def _moments_fn(self):
        """:func:`sigma_points_from_sums` of ``masked_reset`` and ``warp_step``, compiled on its own
        with ``compile``."""
        if not self.compiled:
            return sigma_points_from_sums
        if self._moments_compiled is None:
            from siglona.config import CompiledOrEager

            self._moments_compiled = CompiledOrEager(sigma_points_from_sums, "SigmaPointTransform(compile=True)",
                                                     "Warp moments")
        return self._moments_compiled

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._compute(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        points = self._get_input(tensordict_reset, self.in_keys[0])
        batch, device = points.shape[:-2], points.device
        if self._state_matches(batch, device):
            mask = self._get_reset_mask(tensordict, batch, device)
            fresh = self._sample_alpha(batch, device, points.dtype)
            self.alpha = torch.where(mask, fresh, self.alpha)
            return self._compute(tensordict_reset, mask)
        self._ensure_state(points)
        return self._compute(tensordict_reset)

    # ------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_spec = observation_spec[self.in_keys[0]]
        batch = observation_spec.shape
        device, dtype = in_spec.device, in_spec.dtype
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*batch, NUM_SIGMA_POINTS, 3), dtype=dtype, device=device
        )
        observation_spec[self.out_keys[1]] = Categorical(2, shape=batch, dtype=torch.bool, device=device)
        if self.uvd_key is not None:
            observation_spec[self.uvd_key] = Unbounded(
                shape=(*batch, NUM_SIGMA_POINTS, 3), dtype=dtype, device=device
            )
        if self.alpha_key is not None:
            observation_spec[self.alpha_key] = Unbounded(shape=batch, dtype=dtype, device=device)
        return observation_spec

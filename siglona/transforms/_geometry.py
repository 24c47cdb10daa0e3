"""Small batched torch helpers shared by the perception transforms.

Everything here is pure tensor math: any leading batch shape, any device, no host syncs
(no ``.item()``, no data-dependent Python branches, no ``torch.linalg`` call that checks an
error flag on the host).

Conventions: camera frame OpenCV (x right, y down, z forward); a pose ``T_a_b`` is a 4x4
homogeneous matrix that maps points from frame ``b`` into frame ``a``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

__all__ = [
    "PinholeIntrinsics",
    "as_intrinsics",
    "invert_pose",
    "relative_pose",
    "transform_points",
    "rotate_vectors",
    "project_points",
    "axis_angle_to_matrix",
    "symmetric_eig3",
    "reset_mask",
    "lazy_generator",
]


@dataclass(frozen=True)
class PinholeIntrinsics:
    """Pinhole camera intrinsics in pixels (defaults: the scaled D435i colour stream of FACTS.md)."""

    fx: float = 227.38
    fy: float = 227.25
    cx: float = 162.88
    cy: float = 92.34
    width: int = 320
    height: int = 180


def as_intrinsics(value) -> PinholeIntrinsics:
    """Accepts ``None`` (defaults), a :class:`PinholeIntrinsics`, a mapping or a 6-sequence."""
    if value is None:
        return PinholeIntrinsics()
    if isinstance(value, PinholeIntrinsics):
        return value
    if isinstance(value, Mapping):
        return PinholeIntrinsics(**value)
    if isinstance(value, Sequence) and len(value) == 6:
        return PinholeIntrinsics(*value)
    raise TypeError(
        "intrinsics must be None, a PinholeIntrinsics, a mapping with keys "
        "fx, fy, cx, cy, width, height, or a sequence of these 6 numbers; got "
        f"{value!r}"
    )


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``[..., 4, 4]`` (uses R^T, exact for rotations)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ t], dim=-1)
    bottom = torch.zeros_like(T[..., 3:, :])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def relative_pose(T_world_cam: torch.Tensor, T_world_cam_prev: torch.Tensor) -> torch.Tensor:
    """``T_cam_t <- cam_{t-1} = inv(T_world_cam_t) @ T_world_cam_{t-1}``.

    Maps a point expressed in the previous camera frame into the current one.
    """
    return invert_pose(T_world_cam) @ T_world_cam_prev


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Applies ``T [..., 4, 4]`` to ``points [..., M, 3]`` (``R p + t``)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    return points @ R.transpose(-1, -2) + t.unsqueeze(-2)


def rotate_vectors(T_or_R: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """Applies the rotation part of ``[..., 4, 4]`` or ``[..., 3, 3]`` to ``vectors [..., M, 3]``."""
    R = T_or_R[..., :3, :3]
    return vectors @ R.transpose(-1, -2)


def project_points(points: torch.Tensor, intrinsics: PinholeIntrinsics, near: float = 1e-3):
    """Pinhole projection of ``points [..., 3]`` (camera frame).

    Returns ``(u, v, z)`` each ``[...]``; the depth used for the division is clamped to
    ``near`` so that points behind the camera give finite (meaningless) pixels.
    """
    z = points[..., 2]
    zs = z.clamp_min(near)
    u = intrinsics.fx * points[..., 0] / zs + intrinsics.cx
    v = intrinsics.fy * points[..., 1] / zs + intrinsics.cy
    return u, v, z


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, ``[..., 3] -> [..., 3, 3]``, smooth at zero angle."""
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True).unsqueeze(-1)  # [..., 1, 1]
    theta = theta2.sqrt()
    small = theta2 < 1e-8
    # sin(t)/t and (1 - cos(t))/t^2 with their Taylor series near 0
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(safe)) / (safe * safe))
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1)
    K = K.reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * K + b * (K @ K)


_JACOBI_PAIRS = ((0, 1), (0, 2), (1, 2))


def symmetric_eig3(A: torch.Tensor, sweeps: int = 5):
    """Eigen-decomposition of symmetric ``[..., 3, 3]`` matrices by cyclic Jacobi rotations.

    A sync-free replacement for ``torch.linalg.eigh`` (which reads its convergence flag
    back to the host on CUDA): a fixed number of sweeps, each zeroing the three
    off-diagonal pairs in turn with a rotation of angle at most pi/4. Four sweeps bring a
    3x3 matrix to float64 precision (the convergence is quadratic); the default does five.

    Returns ``(evals [..., 3], evecs [..., 3, 3])`` with eigenvalues in DEScending order and
    the eigenvectors as the COLUMNS of ``evecs`` (``A @ evecs[..., :, k] = evals[..., k] *
    evecs[..., :, k]``). Sign convention: each eigenvector is flipped so that its component of
    largest magnitude is positive (the first such component on exact ties).
    """
    A = 0.5 * (A + A.transpose(-1, -2))
    batch = A.shape[:-2]
    eye = torch.eye(3, dtype=A.dtype, device=A.device).expand(batch + (3, 3))
    V = eye.clone()
    quarter = math.pi / 4.0
    half = math.pi / 2.0
    for _ in range(sweeps):
        for p, q in _JACOBI_PAIRS:
            apq = A[..., p, q]
            app = A[..., p, p]
            aqq = A[..., q, q]
            theta = 0.5 * torch.atan2(2.0 * apq, aqq - app)
            theta = torch.where(theta > quarter, theta - half, theta)
            theta = torch.where(theta < -quarter, theta + half, theta)
            c = torch.cos(theta)
            s = torch.sin(theta)
            J = eye.clone()
            J[..., p, p] = c
            J[..., q, q] = c
            J[..., p, q] = s
            J[..., q, p] = -s
            A = J.transpose(-1, -2) @ A @ J
            V = V @ J
    evals = torch.diagonal(A, dim1=-2, dim2=-1)
    evals, order = torch.sort(evals, dim=-1, descending=True)
    V = torch.gather(V, -1, order.unsqueeze(-2).expand(V.shape))
    # sign convention: largest-|component| positive
    idx = V.abs().argmax(dim=-2, keepdim=True)  # [..., 1, 3]
    lead = torch.gather(V, -2, idx)
    sign = torch.where(lead < 0, -torch.ones_like(lead), torch.ones_like(lead))
    return evals, V * sign


def reset_mask(tensordict, reset_key, batch_shape: torch.Size, device) -> torch.Tensor:
    """The boolean reset mask ``[*batch_shape]`` read from ``tensordict[reset_key]``.

    No entry (or no tensordict) means "reset everything". Trailing dims beyond the batch
    (e.g. the ``[*B, 1]`` of a done spec) are reduced with ``any``; a mask with fewer dims
    than the batch is broadcast over the missing trailing dims.
    """
    batch_shape = torch.Size(batch_shape)
    reset = None
    if tensordict is not None and reset_key is not None:
        reset = tensordict.get(reset_key, None)
    if reset is None:
        return torch.ones(batch_shape, dtype=torch.bool, device=device)
    reset = reset.to(device=device, dtype=torch.bool)
    nb = len(batch_shape)
    if reset.ndim > nb:
        reset = reset.flatten(nb, -1).any(-1) if nb > 0 else reset.any()
    if reset.ndim < nb:
        reset = reset.reshape(reset.shape + (1,) * (nb - reset.ndim))
    return reset.expand(batch_shape)


def lazy_generator(current: torch.Generator | None, seed: int, device) -> torch.Generator:
    """Returns ``current`` if it lives on ``device``, else a new generator seeded with ``seed``."""
    device = torch.device(device)
    if current is not None and current.device.type == device.type:
        if device.type != "cuda" or current.device.index == (
            device.index if device.index is not None else torch.cuda.current_device()
        ):
            return current
    g = torch.Generator(device=device)
    g.manual_seed(int(seed))
    return g

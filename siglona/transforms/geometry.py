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
    "small_matmul",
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


def small_matmul(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """``A @ B`` for small trailing matrices (``[..., m, k] @ [..., k, n]``, batch dims broadcast)
    as a broadcast product summed over ``k``: element-wise kernels that ``torch.compile`` fuses
    with their neighbours, where ``@`` on a batch of 3x3 or 4x4 matrices is a cuBLAS batched
    GEMM of mostly empty tiles, which inductor leaves as a separate call."""
    return (A.unsqueeze(-1) * B.unsqueeze(-3)).sum(-2)


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``[..., 4, 4]`` (uses R^T, exact for rotations)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -small_matmul(Rt, t)], dim=-1)
    bottom = torch.zeros_like(T[..., 3:, :])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def relative_pose(T_world_cam: torch.Tensor, T_world_cam_prev: torch.Tensor) -> torch.Tensor:
    """``T_cam_t <- cam_{t-1} = inv(T_world_cam_t) @ T_world_cam_{t-1}``.

    Maps a point expressed in the previous camera frame into the current one.
    """
    return small_matmul(invert_pose(T_world_cam), T_world_cam_prev)


def rotate_vectors(T_or_R: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """Applies the rotation part of ``[..., 4, 4]`` or ``[..., 3, 3]`` to ``vectors [..., M, 3]``.

    Written as three broadcast multiply-adds, not ``vectors @ R.T``: a batched product with an
    inner size of 3 runs as a cuBLAS batched GEMM whose tiles are mostly empty (with
    thousands of 1000-point clouds such GEMMs are the largest kernels of a collection step), while
    the elementwise form is one memory-bound kernel that ``torch.compile`` fuses with its
    neighbours.
    """
    R = T_or_R[..., :3, :3].unsqueeze(-3)  # [..., 1, 3, 3]
    v = vectors
    return v[..., 0:1] * R[..., :, 0] + v[..., 1:2] * R[..., :, 1] + v[..., 2:3] * R[..., :, 2]


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Applies ``T [..., 4, 4]`` (or ``[..., 3, 4]``) to ``points [..., M, 3]`` (``R p + t``)."""
    return rotate_vectors(T, points) + T[..., :3, 3].unsqueeze(-2)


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
    return eye + a * K + b * small_matmul(K, K)


_JACOBI_PAIRS = ((0, 1), (0, 2), (1, 2))


def symmetric_eig3(A: torch.Tensor, method: str = "closed_form", sweeps: int = 5):
    """Eigen-decomposition of symmetric ``[..., 3, 3]`` matrices, without host syncs.

    A replacement for ``torch.linalg.eigh`` (which reads its convergence flag back to the host
    on CUDA). ``method``:

    * ``"closed_form"`` (default): a fixed sequence of about fifty batched element-wise ops.
      The eigenvalues of the shifted and scaled matrix come from the trigonometric solution of
      its characteristic cubic; the eigenvector of the eigenvalue farthest from the other two
      (a simple one, always) is the largest cross product of two rows of ``C - beta I``; the
      other two diagonalise the 2x2 restriction of the matrix to its orthogonal complement by
      one exact rotation, which stays well defined for repeated eigenvalues. The returned
      eigenvalues are the Rayleigh quotients ``v^T A v`` of the orthonormal vectors.
    * ``"jacobi"``: ``sweeps`` cyclic Jacobi sweeps (rotations of angle at most pi/4); four
      reach float64 precision on a 3x3 matrix. About five times as many kernel launches.

    Returns ``(evals [..., 3], evecs [..., 3, 3])`` with eigenvalues in DEScending order and
    the eigenvectors as the COLUMNS of ``evecs`` (``A @ evecs[..., :, k] = evals[..., k] *
    evecs[..., :, k]``). Sign convention: each eigenvector is flipped so that its component of
    largest magnitude is positive (the first such component on exact ties).
    """
    if A.shape[-2:] != (3, 3):
        raise ValueError(f"symmetric_eig3 expects [..., 3, 3] matrices, got shape {tuple(A.shape)}")
    A = 0.5 * (A + A.transpose(-1, -2))
    if method == "closed_form":
        evals, V = _eig3_closed_form(A)
    elif method == "jacobi":
        evals, V = _eig3_jacobi(A, sweeps)
    else:
        raise ValueError(f"symmetric_eig3 method={method!r}; choose 'closed_form' or 'jacobi'")
    evals, order = torch.sort(evals, dim=-1, descending=True)
    V = torch.gather(V, -1, order.unsqueeze(-2).expand(V.shape))
    # sign convention: largest-|component| positive
    idx = V.abs().argmax(dim=-2, keepdim=True)  # [..., 1, 3]
    lead = torch.gather(V, -2, idx)
    return evals, torch.where(lead < 0, -V, V)


def _unit(v: torch.Tensor, fallback: torch.Tensor) -> torch.Tensor:
    """``v / |v|`` over the last dim, ``fallback`` where ``|v|`` is 0."""
    n = v.norm(dim=-1, keepdim=True)
    return torch.where(n > torch.finfo(v.dtype).tiny, v / n.clamp_min(torch.finfo(v.dtype).tiny), fallback)


def _det3(M: torch.Tensor) -> torch.Tensor:
    """Determinant of ``[..., 3, 3]`` matrices by cofactors (element-wise; no LU, no error flag)."""
    r0, r1, r2 = M.unbind(-2)
    return (r0 * torch.linalg.cross(r1, r2)).sum(-1)


def _eig3_closed_form(A: torch.Tensor):
    eye = torch.eye(3, dtype=A.dtype, device=A.device)
    tiny = torch.finfo(A.dtype).tiny
    # Shift by the mean eigenvalue and scale to unit spread: C = (A - q I) / p has eigenvalues
    # beta_k = 2 cos(phi + 2 pi k / 3) with cos(3 phi) = det(C) / 2.
    q = torch.diagonal(A, dim1=-2, dim2=-1).mean(-1)
    B = A - q[..., None, None] * eye
    p = ((B * B).sum((-2, -1)) / 6.0).sqrt()
    C = B / p.clamp_min(tiny)[..., None, None]
    r = (_det3(C) / 2.0).clamp(-1.0, 1.0)
    phi = torch.acos(r) / 3.0
    # The eigenvalue farthest from the other two: the largest when r >= 0, else the smallest.
    beta = torch.where(r >= 0, 2.0 * torch.cos(phi), 2.0 * torch.cos(phi + 2.0 * math.pi / 3.0))
    M = C - beta[..., None, None] * eye
    rows = M.unbind(-2)
    crosses = torch.stack([torch.linalg.cross(rows[0], rows[1]), torch.linalg.cross(rows[0], rows[2]),
                           torch.linalg.cross(rows[1], rows[2])], dim=-2)  # [..., 3, 3]
    best = (crosses * crosses).sum(-1).argmax(-1)  # [...]
    v0 = torch.gather(crosses, -2, best[..., None, None].expand(best.shape + (1, 3))).squeeze(-2)
    ex = eye[0].expand_as(v0)
    v0 = _unit(v0, ex)  # C = 0 (a multiple of I): any basis
    # An orthonormal basis (u, w) of the plane orthogonal to v0.
    x, y, z = v0.unbind(-1)
    zero = torch.zeros_like(x)
    u = torch.where((x.abs() > y.abs())[..., None], torch.stack([-z, zero, x], -1), torch.stack([zero, z, -y], -1))
    u = _unit(u, eye[1].expand_as(v0))
    w = torch.linalg.cross(v0, u)
    # The 2x2 restriction [u w]^T C [u w], diagonalised by one rotation.
    Cu = (C * u.unsqueeze(-2)).sum(-1)  # C u, element-wise (see small_matmul)
    Cw = (C * w.unsqueeze(-2)).sum(-1)
    m00, m01, m11 = (u * Cu).sum(-1), (u * Cw).sum(-1), (w * Cw).sum(-1)
    theta = 0.5 * torch.atan2(2.0 * m01, m00 - m11)
    c, s = torch.cos(theta)[..., None], torch.sin(theta)[..., None]
    V = torch.stack([v0, c * u + s * w, c * w - s * u], dim=-1)  # columns
    evals = (V * small_matmul(A, V)).sum(-2)  # Rayleigh quotients
    return evals, V


def _eig3_jacobi(A: torch.Tensor, sweeps: int):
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
    return torch.diagonal(A, dim1=-2, dim2=-1), V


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

"""Ego-centric Kalman filter that upsamples slow, delayed Sigma Point measurements."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded

from siglona.transforms.geometry import as_intrinsics, relative_pose
from siglona.transforms._stateful import PerceptionTransform, ring_get, ring_put

__all__ = ["KFUpsample", "kf_transition", "kf_predict", "kf_update", "inverse_3x3"]


def kf_transition(rel: torch.Tensor, dt: float):
    """State transition of one control step for the relative camera pose ``rel [*B, 4, 4]``.

    Returns ``(A [*B, 6, 6], t [*B, 3])`` with ``x_t = A x_{t-1} + [t; 0]`` and
    ``A = blockdiag(R, R) @ [[I, dt I], [0, I]] = [[R, dt R], [0, R]]``.
    """
    R = rel[..., :3, :3]
    zeros = torch.zeros_like(R)
    A = torch.cat([torch.cat([R, dt * R], -1), torch.cat([zeros, R], -1)], -2)
    return A, rel[..., :3, 3]


def kf_predict(x, P, A, t, Q):
    """Constant-velocity predict in frame C_{t-1}, then change of frame into C_t.

    ``x [*B, M, 6]``, ``P [*B, M, 6, 6]``, ``A [*B, 6, 6]``, ``t [*B, 3]``, ``Q [6, 6]``.
    """
    A_ = A.unsqueeze(-3)
    x_new = (A_ @ x.unsqueeze(-1)).squeeze(-1)
    x_new = x_new + torch.cat([t, torch.zeros_like(t)], -1).unsqueeze(-2)
    P_new = A_ @ P @ A_.transpose(-1, -2) + Q
    return x_new, P_new


def inverse_3x3(S: torch.Tensor) -> torch.Tensor:
    """Closed-form (adjugate / determinant) inverse of ``[..., 3, 3]``, no LAPACK, no host sync."""
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    d, e, f = S[..., 1, 0], S[..., 1, 1], S[..., 1, 2]
    g, h, i = S[..., 2, 0], S[..., 2, 1], S[..., 2, 2]
    A_ = e * i - f * h
    B_ = -(d * i - f * g)
    C_ = d * h - e * g
    det = a * A_ + b * B_ + c * C_
    adj = torch.stack(
        [A_, -(b * i - c * h), b * f - c * e,
         B_, a * i - c * g, -(a * f - c * d),
         C_, -(a * h - b * g), a * e - b * d],
        dim=-1,
    ).reshape(S.shape)
    return adj / det[..., None, None]


def kf_update(x, P, z, Rm):
    """Position measurement update (``H = [I 0]``), Joseph form.

    ``x [..., 6]``, ``P [..., 6, 6]``, ``z [..., 3]``, ``Rm [..., 3, 3]``.
    """
    S = P[..., :3, :3] + Rm
    K = P[..., :, :3] @ inverse_3x3(S)  # [..., 6, 3]
    innov = z - x[..., :3]
    x_new = x + (K @ innov.unsqueeze(-1)).squeeze(-1)
    eye = torch.eye(6, dtype=P.dtype, device=P.device)
    IKH = eye - torch.cat([K, torch.zeros_like(K)], -1)
    P_new = IKH @ P @ IKH.transpose(-1, -2) + K @ Rm @ K.transpose(-1, -2)
    return x_new, P_new


class KFUpsample(PerceptionTransform):
    """Ego-centric Kalman filter of FACTS.md: 7 independent constant-velocity filters per env.

    State per Sigma Point: ``x = [s (3), v (3)]`` in the CURRENT camera frame.

    Predict, every control step (``dt``): ``s- = s + v dt`` in ``C_{t-1}``, then into ``C_t``
    with the relative camera pose ``(R, t) = inv(T_world_cam_t) @ T_world_cam_{t-1}``:
    ``s = R s- + t``, ``v = R v``; ``P = A P A^T + Q`` with ``A = blockdiag(R, R) F``,
    ``F = [[I, dt I], [0, I]]``. ``Q = diag(q_pos I3, q_vel I3)`` is added once PER CONTROL
    STEP (not scaled by ``dt``): defaults 1e-6 m^2 and 1e-5 m^2/s^2.

    Update: ``z = H x + nu``, ``H = [I 0]``,
    ``R_t = diag((Z / fx * sigma_u)^2, (Z / fy * sigma_v)^2, sigma_z^2)`` where ``Z`` is the
    measured depth of that point (clamped to ``min_depth``), ``sigma_u = sigma_v = 20 px``,
    ``sigma_z = 0.05 m``. Joseph-form covariance update; the 3x3 innovation covariance is
    inverted in closed form (no ``torch.linalg`` error check, hence no host sync).

    Initialisation: after a (partial) reset the filter of an env is empty until its first
    valid measurement, which sets ``x = [z, 0]``, ``P = P0 = diag(p0_pos I3, p0_vel I3)``
    (defaults 1e-2, 1e-1). While empty, the outputs are zeros and ``valid_key`` is False.

    Delayed measurements: the measurement carries an age ``k`` (steps, per env) and is
    expressed in the camera frame of step ``t - k``. The filter keeps a ring buffer of its
    last ``max_delay + 1`` states ``(x, P)`` and of the transitions between them; it corrects
    the state of step ``t - k`` and re-predicts it to ``t`` through the stored ego-motion,
    rewriting the buffered states on the way (vectorised over envs; a Python loop over the
    fixed ``max_delay`` only). Measurements must arrive in capture order (as
    :class:`LowRateMeasurement` emits them): fusing one older than a measurement already
    fused discards the effect of the newer one. Measurements with ``k > max_delay``, or
    taken before the env's last reset (``k`` larger than the steps since the reset), are
    ignored.

    Reads (``in_keys``, in this order):
        * ``"sigma_meas"`` ``[*B, M, 3]``: measured points (M = 7 Sigma Points).
        * ``"sigma_meas_valid"`` ``[*B]`` bool: a measurement arrives at this step.
        * ``"sigma_meas_age"`` ``[*B]`` int: its age ``k`` in control steps (omit the key,
          i.e. pass 3 in_keys, for age 0).
        * ``"T_world_cam"`` ``[*B, 4, 4]``: camera-to-world pose of the current step.

    Writes (``out_keys``, in this order):
        * ``"sigma_points"`` ``[*B, M, 3]``: position estimates in the current camera frame.
        * ``"sigma_cov"`` ``[*B, M, 3, 3]``: their covariances.
        * ``valid_key`` (default ``"sigma_kf_valid"``, ``None`` to skip) ``[*B]`` bool.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from siglona.transforms import KFUpsample
        >>> kf = KFUpsample()
        >>> T = torch.eye(4).expand(3, 4, 4)
        >>> z = torch.randn(3, 7, 3) + torch.tensor([0.0, 0.0, 2.0])
        >>> def obs(valid, age):
        ...     return TensorDict({"sigma_meas": z, "sigma_meas_valid": torch.full((3,), valid),
        ...                        "sigma_meas_age": torch.full((3,), age), "T_world_cam": T}, [3])
        >>> _ = kf(obs(False, 0)); _ = kf(obs(False, 0))
        >>> out = kf(obs(True, 1))                 # measured one step ago, arrives now
        >>> bool(torch.allclose(out["sigma_points"], z)), out["sigma_cov"].shape
        (True, torch.Size([3, 7, 3, 3]))
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] = ("sigma_meas", "sigma_meas_valid", "sigma_meas_age", "T_world_cam"),
        out_keys: Sequence[NestedKey] = ("sigma_points", "sigma_cov"),
        *,
        valid_key: NestedKey | None = "sigma_kf_valid",
        dt: float = 0.02,
        max_delay: int = 10,
        intrinsics=None,
        sigma_uv: tuple[float, float] = (20.0, 20.0),
        sigma_z: float = 0.05,
        q_pos: float = 1e-6,
        q_vel: float = 1e-5,
        p0_pos: float = 1e-2,
        p0_vel: float = 1e-1,
        min_depth: float = 1e-2,
        reset_key: NestedKey | None = None,
    ):
        in_keys, out_keys = list(in_keys), list(out_keys)
        if len(in_keys) not in (3, 4) or len(out_keys) != 2:
            raise ValueError(
                "KFUpsample takes in_keys=(meas, meas_valid, [meas_age,] T_world_cam) and out_keys=(points, cov)"
            )
        super().__init__(in_keys, out_keys, reset_key=reset_key)
        self.valid_key = valid_key
        self.dt = float(dt)
        self.max_delay = int(max_delay)
        if self.max_delay < 0:
            raise ValueError("max_delay must be >= 0")
        self.intrinsics = as_intrinsics(intrinsics)
        self.sigma_uv = (float(sigma_uv[0]), float(sigma_uv[1]))
        self.sigma_z = float(sigma_z)
        self.q_pos, self.q_vel = float(q_pos), float(q_vel)
        self.p0_pos, self.p0_vel = float(p0_pos), float(p0_vel)
        self.min_depth = float(min_depth)
        # 0-d long on the state's device: the ring slot of the current step (a Python int would be
        # frozen in a CUDA graph of the step, see siglona.rl.graphed)
        self._head: torch.Tensor | None = None
        self.X = self.P = self.A_buf = self.t_buf = None  # ring buffers, leading dim max_delay + 1
        self.initialised = self.since_reset = self.prev_T = None

    # ------------------------------------------------------------------ pieces
    @property
    def buffer_len(self) -> int:
        return self.max_delay + 1

    def _diag6(self, a, b, dtype, device):
        d = torch.cat([torch.full((3,), a, dtype=dtype, device=device),
                       torch.full((3,), b, dtype=dtype, device=device)])
        return torch.diag(d)

    def _meas_cov(self, z):
        Z = z[..., 2].clamp_min(self.min_depth)
        rx = (Z / self.intrinsics.fx * self.sigma_uv[0]) ** 2
        ry = (Z / self.intrinsics.fy * self.sigma_uv[1]) ** 2
        rz = torch.full_like(Z, self.sigma_z**2)
        return torch.diag_embed(torch.stack([rx, ry, rz], -1))

    def _read(self, td):
        z = self._get_input(td, self.in_keys[0])
        batch = z.shape[:-2]
        valid = self._get_input(td, self.in_keys[1]).to(torch.bool).reshape(batch)
        if len(self.in_keys) == 4:
            age = self._get_input(td, self.in_keys[2]).to(torch.long).reshape(batch)
        else:
            age = torch.zeros(batch, dtype=torch.long, device=z.device)
        T = self._get_input(td, self.in_keys[-1])
        return z, valid, age, T

    def _allocate(self, z, T):
        batch, M, device, dtype = z.shape[:-2], z.shape[-2], z.device, z.dtype
        L = self.buffer_len
        self._Q = self._diag6(self.q_pos, self.q_vel, dtype, device)
        self._P0 = self._diag6(self.p0_pos, self.p0_vel, dtype, device)
        self.X = torch.zeros((L, *batch, M, 6), dtype=dtype, device=device)
        self.P = self._P0.expand((L, *batch, M, 6, 6)).clone()
        self.A_buf = torch.eye(6, dtype=dtype, device=device).expand((L, *batch, 6, 6)).clone()
        self.t_buf = torch.zeros((L, *batch, 3), dtype=dtype, device=device)
        self.initialised = torch.zeros(batch, dtype=torch.bool, device=device)
        self.since_reset = torch.zeros(batch, dtype=torch.long, device=device)
        self.prev_T = T.clone()
        self._head = torch.zeros((), dtype=torch.long, device=device)
        self._mark_state(batch, device)

    def _fuse(self, z, valid, age, restrict=None):
        D, L, h = self.max_delay, self.buffer_len, self._head
        use = valid & (age >= 0) & (age <= D) & (age <= self.since_reset)
        if restrict is not None:
            use = use & restrict
        k = age.clamp(0, D)
        slots = torch.remainder(h - k, L)  # [*B]
        idx = slots.reshape(1, *slots.shape, 1, 1)
        xk = self.X.gather(0, idx.expand(1, *self.X.shape[1:]))[0]
        Pk = self.P.gather(0, idx.unsqueeze(-1).expand(1, *self.P.shape[1:]))[0]
        x_upd, P_upd = kf_update(xk, Pk, z, self._meas_cov(z))
        x_ini = torch.cat([z, torch.zeros_like(z)], -1)
        init = self.initialised[..., None, None]
        x_upd = torch.where(init, x_upd, x_ini)
        P_upd = torch.where(init.unsqueeze(-1), P_upd, self._P0)
        x_next = P_next = None
        for a in range(D, -1, -1):
            s = torch.remainder(h - a, L)
            xa, Pa = ring_get(self.X, s), ring_get(self.P, s)
            at = (use & (k == a))[..., None, None]
            xa = torch.where(at, x_upd, xa)
            Pa = torch.where(at.unsqueeze(-1), P_upd, Pa)
            if a < D:
                after = (use & (k > a))[..., None, None]
                xp, Pp = kf_predict(x_next, P_next, ring_get(self.A_buf, s), ring_get(self.t_buf, s), self._Q)
                xa = torch.where(after, xp, xa)
                Pa = torch.where(after.unsqueeze(-1), Pp, Pa)
            ring_put(self.X, s, xa)
            ring_put(self.P, s, Pa)
            x_next, P_next = xa, Pa
        self.initialised = self.initialised | use

    def _write(self, td):
        x = ring_get(self.X, self._head)
        P = ring_get(self.P, self._head)
        init = self.initialised
        pts = torch.where(init[..., None, None], x[..., :3], torch.zeros_like(x[..., :3]))
        cov = torch.where(init[..., None, None, None], P[..., :3, :3], torch.zeros_like(P[..., :3, :3]))
        td.set(self.out_keys[0], pts)
        td.set(self.out_keys[1], cov)
        if self.valid_key is not None:
            td.set(self.valid_key, init.clone())
        return td

    # ------------------------------------------------------------------ transform API
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        z, valid, age, T = self._read(next_tensordict)
        if not self._state_matches(z.shape[:-2], z.device):
            self._allocate(z, T)
            self._fuse(z, valid, age)
            return self._write(next_tensordict)
        A, t = kf_transition(relative_pose(T, self.prev_T), self.dt)
        self.prev_T = T.clone()
        h_prev = self._head
        self._head = torch.remainder(h_prev + 1, self.buffer_len)
        x_new, P_new = kf_predict(ring_get(self.X, h_prev), ring_get(self.P, h_prev), A, t, self._Q)
        ring_put(self.X, self._head, x_new)
        ring_put(self.P, self._head, P_new)
        ring_put(self.A_buf, self._head, A)
        ring_put(self.t_buf, self._head, t)
        self.since_reset = self.since_reset + 1
        self._fuse(z, valid, age)
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        z, valid, age, T = self._read(tensordict_reset)
        batch, device = z.shape[:-2], z.device
        if not self._state_matches(batch, device):
            self._allocate(z, T)
            mask = None
        else:
            mask = self._get_reset_mask(tensordict, batch, device)
            m = mask.reshape(1, *batch)
            self.X = torch.where(m[..., None, None], torch.zeros_like(self.X), self.X)
            self.P = torch.where(m[..., None, None, None], self._P0, self.P)
            self.initialised = self.initialised & ~mask
            self.since_reset = torch.where(mask, torch.zeros_like(self.since_reset), self.since_reset)
            self.prev_T = torch.where(mask[..., None, None], T, self.prev_T)
        self._fuse(z, valid, age, restrict=mask)
        return self._write(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_spec = observation_spec[self.in_keys[0]]
        batch, device, dtype = observation_spec.shape, in_spec.device, in_spec.dtype
        M = in_spec.shape[-2]
        observation_spec[self.out_keys[0]] = Unbounded(shape=(*batch, M, 3), dtype=dtype, device=device)
        observation_spec[self.out_keys[1]] = Unbounded(shape=(*batch, M, 3, 3), dtype=dtype, device=device)
        if self.valid_key is not None:
            observation_spec[self.valid_key] = Categorical(2, shape=batch, dtype=torch.bool, device=device)
        return observation_spec

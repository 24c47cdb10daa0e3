"""Blind-spot memory: carry the last seen Sigma Points by the ego-motion, plus a random drift."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite

from siglona.transforms.geometry import relative_pose, transform_points
from siglona.transforms._stateful import PerceptionTransform

__all__ = ["BlindSpotDrift", "blind_spot_reset", "blind_spot_step"]


def blind_spot_step(pts, valid, T, memory, drift, seen, prev_T, noise, sigma: float, d_max: float):
    """One step of the blind-spot memory on tensors only (``BlindSpotDrift(compile=True)`` compiles
    it): returns ``(out, memory, drift, seen, prev_T)``. ``noise`` is the step's ``N(0, I)`` draw
    ``[*B, 3]``, or ``None`` for no drift."""
    carried = transform_points(relative_pose(T, prev_T), memory)
    if noise is not None:
        drift = (drift + sigma * noise).clamp(-d_max, d_max)
    else:
        drift = torch.zeros_like(drift)
    v = valid[..., None, None]
    now_seen = seen | valid
    drift = torch.where(valid[..., None], torch.zeros_like(drift), drift)
    memory = torch.where(v, pts, torch.where(seen[..., None, None], carried, torch.zeros_like(carried)))
    out = torch.where(v, pts, torch.where(now_seen[..., None, None], memory + drift.unsqueeze(-2),
                                          torch.zeros_like(pts)))
    return out, memory, drift, now_seen, T.clone()


def _fresh_state(pts, valid, T):
    memory = torch.where(valid[..., None, None], pts, torch.zeros_like(pts))
    drift = torch.zeros(pts.shape[:-2] + (3,), dtype=pts.dtype, device=pts.device)
    return memory, drift, valid.clone(), T.clone()


def blind_spot_reset(pts, valid, T, mask, memory, drift, seen, prev_T):
    """The partial reset of the blind-spot memory on tensors only (``BlindSpotDrift(compile=True)``
    compiles it): the worlds in ``mask`` restart from the reset's input (memory = input where
    valid, drift 0), the others keep their state and output their last output again (memory +
    drift). Returns ``(out, memory, drift, seen, prev_T)``."""
    f_memory, f_drift, f_seen, f_T = _fresh_state(pts, valid, T)
    memory = torch.where(mask[..., None, None], f_memory, memory)
    drift = torch.where(mask[..., None], f_drift, drift)
    seen = torch.where(mask, f_seen, seen)
    prev_T = torch.where(mask[..., None, None], f_T, prev_T)
    out = torch.where(seen[..., None, None], memory + drift.unsqueeze(-2), torch.zeros_like(pts))
    return out, memory, drift, seen, prev_T


class BlindSpotDrift(PerceptionTransform):
    """While the object is out of view, outputs its last seen Sigma Points moved by the ego-motion.

    Paper section 3.4 / table 6: ``S_obs = S_true + d_t`` with
    ``d_t = clip(d_{t-1} + N(0, sigma^2 I_3), -d_max, d_max)`` (clipped elementwise), ``d_t``
    reset to 0 whenever tracking recovers and at episode reset. ``S_true`` is the last valid
    set of Sigma Points carried into the current camera frame by the true ego-motion
    (the relative pose ``inv(T_world_cam_t) @ T_world_cam_{t-1}`` composed step after step),
    i.e. the object is assumed static while unseen. ``d_t`` is ONE 3-vector per env, added to
    all 7 points (a rigid shift of the remembered object), drawn from the transform's own
    generator at every blind step.

    Per env and step:
        * valid input: output = input, memory = input, ``d = 0``;
        * not valid, something seen since the reset: memory <- memory moved by the ego-motion,
          ``d`` <- random-walk step, output = memory + d (memory alone if ``enabled=False``);
        * not valid and nothing seen since the reset: output zeros (``seen_key`` says so).

    ``enabled=False`` (the "No BS-Noise" ablation) keeps the ego-motion carry but adds no drift.

    Reads (``in_keys``, in this order):
        * ``"sigma_points"`` ``[*B, 7, 3]`` (any ``[*B, M, 3]``): points in the current camera frame.
        * ``"sigma_valid"`` ``[*B]`` bool: whether the input points are a fresh measurement.
        * ``"T_world_cam"`` ``[*B, 4, 4]``: camera-to-world pose of the current step.

    Writes (``out_keys``):
        * ``"sigma_points"`` (in place by default) ``[*B, 7, 3]``.
        * ``blind_key`` (optional, e.g. ``"sigma_blind"``) ``[*B]`` bool: input not valid.
        * ``seen_key`` (optional, e.g. ``"sigma_seen"``) ``[*B]`` bool: a valid input arrived
          since the reset (False means the output is the zero placeholder).

    Args:
        sigma: std of the drift increment per step, metres (default 0.01).
        d_max: elementwise bound of the drift, metres (default 0.10).
        enabled: add the drift (True) or only carry the points (False).
        seed, reset_key: see :class:`SigmaPointTransform`.
        compile: run the step (:func:`blind_spot_step`) and the partial reset
            (:func:`blind_spot_reset`) through ``torch.compile``: their small ops become a few
            fused kernels. The drift's random draw stays eager (a compiled function cannot take
            the transform's generator).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from siglona.transforms import BlindSpotDrift
        >>> t = BlindSpotDrift(blind_key="sigma_blind")
        >>> T = torch.eye(4).expand(2, 4, 4).clone()
        >>> pts = torch.randn(2, 7, 3)
        >>> td = t(TensorDict({"sigma_points": pts, "sigma_valid": torch.ones(2, dtype=torch.bool),
        ...                    "T_world_cam": T}, batch_size=[2]))
        >>> T[:, 0, 3] += 0.1                                  # camera moves 10 cm to its right
        >>> td = t(TensorDict({"sigma_points": torch.zeros(2, 7, 3),
        ...                    "sigma_valid": torch.zeros(2, dtype=torch.bool), "T_world_cam": T}, [2]))
        >>> bool(((td["sigma_points"] - (pts - torch.tensor([0.1, 0.0, 0.0]))).abs() <= 0.1 + 1e-6).all())
        True
    """

    _pure_step = staticmethod(blind_spot_step)  # what ``compiled`` sends through torch.compile
    _pure_reset = staticmethod(blind_spot_reset)

    def __init__(
        self,
        in_keys: Sequence[NestedKey] = ("sigma_points", "sigma_valid", "T_world_cam"),
        out_keys: Sequence[NestedKey] = ("sigma_points",),
        *,
        blind_key: NestedKey | None = None,
        seen_key: NestedKey | None = None,
        sigma: float = 0.01,
        d_max: float = 0.10,
        enabled: bool = True,
        seed: int = 0,
        reset_key: NestedKey | None = None,
        compile: bool = False,
    ):
        in_keys, out_keys = list(in_keys), list(out_keys)
        if len(in_keys) != 3 or len(out_keys) != 1:
            raise ValueError("BlindSpotDrift takes in_keys=(sigma, valid, T_world_cam) and out_keys=(sigma,)")
        super().__init__(in_keys, out_keys, seed=seed, reset_key=reset_key)
        self.blind_key = blind_key
        self.seen_key = seen_key
        self.sigma = float(sigma)
        self.d_max = float(d_max)
        self.enabled = bool(enabled)
        self.memory: torch.Tensor | None = None  # [*B, M, 3] carried points (no drift)
        self.drift: torch.Tensor | None = None  # [*B, 3]
        self.seen: torch.Tensor | None = None  # [*B] bool
        self.prev_T: torch.Tensor | None = None  # [*B, 4, 4]
        self.compiled = compile

    def _read(self, td):
        pts = self._get_input(td, self.in_keys[0])
        valid = self._get_input(td, self.in_keys[1]).to(torch.bool)
        T = self._get_input(td, self.in_keys[2])
        return pts, valid.reshape(pts.shape[:-2]), T

    def _write(self, td, out, valid):
        td.set(self.out_keys[0], out)
        if self.blind_key is not None:
            td.set(self.blind_key, ~valid)
        if self.seen_key is not None:
            td.set(self.seen_key, self.seen.clone())
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        pts, valid, T = self._read(next_tensordict)
        batch, device = pts.shape[:-2], pts.device
        if not self._state_matches(batch, device):
            self.memory, self.drift, self.seen, self.prev_T = _fresh_state(pts, valid, T)
            self._mark_state(batch, device)
            return self._write(next_tensordict, self.memory.clone(), valid)
        noise = None
        if self.enabled:
            noise = torch.randn(batch + (3,), generator=self.generator(device), device=device, dtype=pts.dtype)
        out, self.memory, self.drift, self.seen, self.prev_T = self._step_fn(
            pts, valid, T, self.memory, self.drift, self.seen, self.prev_T, noise, self.sigma, self.d_max)
        return self._write(next_tensordict, out, valid)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        pts, valid, T = self._read(tensordict_reset)
        batch, device = pts.shape[:-2], pts.device
        if not self._state_matches(batch, device):
            self.memory, self.drift, self.seen, self.prev_T = _fresh_state(pts, valid, T)
            self._mark_state(batch, device)
            out = torch.where(self.seen[..., None, None], self.memory + self.drift.unsqueeze(-2), torch.zeros_like(pts))
            return self._write(tensordict_reset, out, valid)
        m = self._get_reset_mask(tensordict, batch, device)
        out, self.memory, self.drift, self.seen, self.prev_T = self._reset_fn(
            pts, valid, T, m, self.memory, self.drift, self.seen, self.prev_T)
        return self._write(tensordict_reset, out, valid)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_spec = observation_spec[self.in_keys[0]]
        batch, device = observation_spec.shape, in_spec.device
        if self.out_keys[0] != self.in_keys[0]:
            observation_spec[self.out_keys[0]] = in_spec.clone()
        for key in (self.blind_key, self.seen_key):
            if key is not None:
                observation_spec[key] = Categorical(2, shape=batch, dtype=torch.bool, device=device)
        return observation_spec

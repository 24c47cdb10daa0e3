"""Perception noise on Sigma Points (training) and slow, delayed detections (evaluation)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite

from siglona.transforms.geometry import axis_angle_to_matrix
from siglona.transforms._stateful import PerceptionTransform, ring_get, ring_put

__all__ = ["LowRateMeasurement", "SigmaPointNoise", "sigma_noise_reset", "sigma_noise_step"]


def shape_noise(pts, valid, scale, R):
    """Valid point sets scaled by ``scale`` ``[*B]`` and rotated by ``R`` ``[*B, 3, 3]`` about their
    centroid; invalid ones unchanged."""
    c = pts.mean(-2, keepdim=True)
    return torch.where(valid[..., None, None], c + ((pts - c) * scale[..., None, None]) @ R.transpose(-1, -2), pts)


def sigma_noise_step(pts, valid, ring, ring_valid, head, since_reset, delay_steps, countdown,
                     held, held_valid, scale, rotvec, rot, interval, keep):
    """One step of :class:`SigmaPointNoise` after its random draws, on tensors only
    (``SigmaPointNoise(compile=True)`` compiles it). Writes the noisy frame into ``ring`` /
    ``ring_valid`` at ``head`` (a 0-d long tensor on their device; in place) and returns
    ``(since_reset, countdown, held, held_valid)``. ``scale`` ``[*B]`` and the rotation (``rotvec`` ``[*B, 3]`` of this frame, or
    else ``rot`` ``[*B, 3, 3]`` of the episode) are the shape noise, ``scale=None`` for none;
    ``interval`` the next refresh interval per env, ``keep`` the frames not dropped (or None)."""
    if scale is not None:
        noisy = shape_noise(pts, valid, scale, axis_angle_to_matrix(rotvec) if rotvec is not None else rot)
    else:
        noisy = pts
    L = ring.shape[0]
    ring_put(ring, head, noisy)  # ring[head] = ... with a tensor index would read it on the host
    ring_put(ring_valid, head, valid)
    since_reset = since_reset + 1
    if L > 1:
        off = torch.minimum(delay_steps, since_reset)
        slot = torch.remainder(head - off, L)
        idx = slot.reshape(1, *slot.shape, 1, 1).expand(1, *ring.shape[1:])
        delayed = ring.gather(0, idx)[0]
        delayed_valid = ring_valid.gather(0, slot.unsqueeze(0))[0]
    else:
        delayed, delayed_valid = noisy, valid
    countdown = countdown - 1
    due = countdown <= 0
    countdown = torch.where(due, interval, countdown)
    update = due & keep if keep is not None else due
    held = torch.where(update[..., None, None], delayed, held)
    held_valid = torch.where(update, delayed_valid, held_valid)
    return since_reset, countdown, held, held_valid


def sigma_noise_reset(pts, valid, mask, scale, rotvec, delay, interval, frame_scale, frame_rotvec, noise_on,
                      episode_scale, episode_rot, delay_steps, countdown, since_reset, ring, ring_valid, head,
                      held, held_valid):
    """The partial reset of :class:`SigmaPointNoise` after its random draws, on tensors only
    (compiled with ``compile=True``): the worlds in ``mask`` take the episode noise
    ``scale`` / ``rotvec``, the ``delay`` and refresh ``interval`` drawn for them, and their
    noisy frame (``frame_scale`` / ``frame_rotvec`` for per-frame noise, else the episode's;
    none without ``noise_on``) in the current ring slot and as the held output. Writes the ring in
    place; returns ``(episode_scale, episode_rot, delay_steps, countdown, since_reset, held,
    held_valid)``."""
    m3 = mask[..., None, None]
    episode_scale = torch.where(mask, scale, episode_scale)
    episode_rot = torch.where(m3, axis_angle_to_matrix(rotvec), episode_rot)
    delay_steps = torch.where(mask, delay, delay_steps)
    countdown = torch.where(mask, interval, countdown)
    since_reset = torch.where(mask, torch.zeros_like(since_reset), since_reset)
    if not noise_on:
        noisy = pts
    elif frame_scale is not None:
        noisy = shape_noise(pts, valid, frame_scale, axis_angle_to_matrix(frame_rotvec))
    else:
        noisy = shape_noise(pts, valid, episode_scale, episode_rot)
    ring_put(ring, head, torch.where(m3, noisy, ring_get(ring, head)))  # the current slot
    ring_put(ring_valid, head, torch.where(mask, valid, ring_get(ring_valid, head)))
    held = torch.where(m3, noisy, held)
    held_valid = torch.where(mask, valid, held_valid)
    return episode_scale, episode_rot, delay_steps, countdown, since_reset, held, held_valid


class SigmaPointNoise(PerceptionTransform):
    """Sim-to-real perception noise on Sigma Points (paper table 5 and the reference code).

    Applied per env, in this order, to the output of :class:`SigmaPointTransform`:

    1. Scale noise (``scale_std``, default 0.1): offsets from the centroid of the points are
       multiplied by ``1 + N(0, scale_std^2)`` (one scalar per env).
    2. Rotation noise (``rot_std``, default 0.1 rad): the points are rotated about their
       centroid by ``exp([r]_x)``, ``r ~ N(0, rot_std^2 I_3)`` (rotation vector, camera frame).
       Steps 1-2 only touch valid frames. With ``noise_per="frame"`` (default) a new draw is
       made for every perception frame (every step, before the delay line, so a held or
       delayed frame keeps the noise it was captured with); with ``noise_per="episode"`` one
       draw per env is made at each (partial) reset and applied all episode long (a bias).
    3. Perception delay: ``k = floor(U(0, max_delay_s) / dt + 1/2)`` policy steps (nearest
       step; ``max_delay_s = 0.05``, ``dt = 0.02`` give ``k`` in {0, 1, 2} with probabilities
       0.2, 0.4, 0.4), drawn per env at each reset. The output is the (noisy) frame and
       validity of ``k`` steps ago (of the reset frame while fewer than ``k`` steps have passed
       since the reset).
    4. Refresh: the output is updated only every ``refresh_steps = (lo, hi)`` steps (default 1-2:
       after each refresh the next interval is drawn uniformly from ``{lo, ..., hi}``); in
       between the last output is held.
    5. Frame drop: each due refresh is dropped with probability ``drop_prob`` (default 0.05);
       the last output is held and the next refresh is scheduled as usual.

    The reset frame is always delivered (noisy, no delay/drop). Each noise is disabled by a
    zero (``scale_std=0``, ``rot_std=0``, ``max_delay_s=0``, ``drop_prob=0``,
    ``refresh_steps=(1, 1)``). Randomness comes from the transform's own generator.

    Reads / writes (``in_keys`` -> ``out_keys``, default in place):
        * ``"sigma_points"`` ``[*B, M, 3]`` -> ``"sigma_points"`` ``[*B, M, 3]``
        * ``"sigma_valid"`` ``[*B]`` bool -> ``"sigma_valid"`` ``[*B]`` bool (delayed and held
          together with the points).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from siglona.transforms import SigmaPointNoise
        >>> t = SigmaPointNoise(max_delay_s=0.0, drop_prob=0.0, refresh_steps=(1, 1), seed=1)
        >>> pts = torch.randn(8, 7, 3)
        >>> td = t(TensorDict({"sigma_points": pts.clone(), "sigma_valid": torch.ones(8, dtype=torch.bool)}, [8]))
        >>> bool(torch.allclose(td["sigma_points"].mean(-2), pts.mean(-2), atol=1e-5))   # centroid kept
        True
    """

    _pure_step = staticmethod(sigma_noise_step)  # what ``compiled`` sends through torch.compile
    _pure_reset = staticmethod(sigma_noise_reset)

    def __init__(
        self,
        in_keys: Sequence[NestedKey] = ("sigma_points", "sigma_valid"),
        out_keys: Sequence[NestedKey] | None = None,
        *,
        scale_std: float = 0.1,
        rot_std: float = 0.1,
        noise_per: str = "frame",
        max_delay_s: float = 0.05,
        dt: float = 0.02,
        drop_prob: float = 0.05,
        refresh_steps: tuple[int, int] = (1, 2),
        seed: int = 0,
        reset_key: NestedKey | None = None,
        compile: bool = False,
    ):
        in_keys = list(in_keys)
        out_keys = list(in_keys) if out_keys is None else list(out_keys)
        if len(in_keys) != 2 or len(out_keys) != 2:
            raise ValueError("SigmaPointNoise takes in_keys=(sigma, valid) and out_keys=(sigma, valid)")
        if noise_per not in ("frame", "episode"):
            raise ValueError("noise_per must be 'frame' or 'episode'")
        lo, hi = int(refresh_steps[0]), int(refresh_steps[1])
        if not 1 <= lo <= hi:
            raise ValueError("refresh_steps must satisfy 1 <= lo <= hi")
        super().__init__(in_keys, out_keys, seed=seed, reset_key=reset_key)
        self.scale_std = float(scale_std or 0.0)
        self.rot_std = float(rot_std or 0.0)
        self.noise_per = noise_per
        self.max_delay_s = float(max_delay_s or 0.0)
        self.dt = float(dt)
        self.drop_prob = float(drop_prob or 0.0)
        self.refresh_steps = (lo, hi)
        self.max_delay_steps = int(math.floor(self.max_delay_s / self.dt + 0.5))
        self.ring_len = self.max_delay_steps + 1
        self._head: torch.Tensor | None = None  # 0-d long: the ring slot of the current frame
        self.delay_steps: torch.Tensor | None = None  # [*B] int, per episode
        self.since_reset = self.countdown = None
        self.ring = self.ring_valid = self.held = self.held_valid = None
        self.episode_scale = self.episode_rot = None
        self.compiled = compile

    # ------------------------------------------------------------------ random draws
    def _draw_noise(self, batch, device, dtype):
        """Scale factor ``[*B]`` and rotation vector ``[*B, 3]`` of the shape noise."""
        g = self.generator(device)
        scale = 1.0 + self.scale_std * torch.randn(batch, generator=g, device=device, dtype=dtype)
        rotvec = self.rot_std * torch.randn(batch + (3,), generator=g, device=device, dtype=dtype)
        return scale, rotvec

    def _draw_delay(self, batch, device):
        if self.max_delay_s <= 0.0:
            return torch.zeros(batch, dtype=torch.long, device=device)
        u = torch.rand(batch, generator=self.generator(device), device=device)
        k = torch.floor(u * (self.max_delay_s / self.dt) + 0.5).long()
        return k.clamp(0, self.max_delay_steps)

    def _draw_interval(self, batch, device):
        lo, hi = self.refresh_steps
        if lo == hi:
            return torch.full(batch, lo, dtype=torch.long, device=device)
        return torch.randint(lo, hi + 1, batch, generator=self.generator(device), device=device)

    def _noisy(self, pts, valid):
        if self.scale_std == 0.0 and self.rot_std == 0.0:
            return pts
        if self.noise_per == "frame":
            scale, rotvec = self._draw_noise(pts.shape[:-2], pts.device, pts.dtype)
            return shape_noise(pts, valid, scale, axis_angle_to_matrix(rotvec))
        return shape_noise(pts, valid, self.episode_scale, self.episode_rot)

    # ------------------------------------------------------------------ state
    def _read(self, td):
        pts = self._get_input(td, self.in_keys[0])
        valid = self._get_input(td, self.in_keys[1]).to(torch.bool).reshape(pts.shape[:-2])
        return pts, valid

    def _allocate(self, pts, valid):
        batch, device = pts.shape[:-2], pts.device
        self._head = torch.zeros((), dtype=torch.long, device=device)
        scale, rotvec = self._draw_noise(batch, device, pts.dtype)
        self.episode_scale, self.episode_rot = scale, axis_angle_to_matrix(rotvec)
        self.delay_steps = self._draw_delay(batch, device)
        self.countdown = self._draw_interval(batch, device)
        self.since_reset = torch.zeros(batch, dtype=torch.long, device=device)
        noisy = self._noisy(pts, valid)
        self.ring = noisy.unsqueeze(0).repeat((self.ring_len,) + (1,) * noisy.ndim)
        self.ring_valid = valid.unsqueeze(0).repeat((self.ring_len,) + (1,) * valid.ndim)
        self.held, self.held_valid = noisy.clone(), valid.clone()
        self._mark_state(batch, device)

    def _write(self, td):
        td.set(self.out_keys[0], self.held.clone())
        td.set(self.out_keys[1], self.held_valid.clone())
        return td

    # ------------------------------------------------------------------ transform API
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        pts, valid = self._read(next_tensordict)
        batch, device = pts.shape[:-2], pts.device
        if not self._state_matches(batch, device):
            self._allocate(pts, valid)
            return self._write(next_tensordict)
        # the draws, in the order of the eager definition: shape noise, refresh interval, drop
        scale = rotvec = None
        if self.scale_std != 0.0 or self.rot_std != 0.0:
            if self.noise_per == "frame":
                scale, rotvec = self._draw_noise(batch, device, pts.dtype)
            else:
                scale = self.episode_scale
        interval = self._draw_interval(batch, device)
        keep = None
        if self.drop_prob > 0.0:
            keep = torch.rand(batch, generator=self.generator(device), device=device) >= self.drop_prob
        # a device tensor: as a Python int the compiled step would be compiled once per value
        self._head = torch.remainder(self._head + 1, self.ring_len)
        self.since_reset, self.countdown, self.held, self.held_valid = self._step_fn(
            pts, valid, self.ring, self.ring_valid, self._head, self.since_reset, self.delay_steps,
            self.countdown, self.held, self.held_valid, scale, rotvec, self.episode_rot, interval, keep)
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        pts, valid = self._read(tensordict_reset)
        batch, device = pts.shape[:-2], pts.device
        if not self._state_matches(batch, device):
            self._allocate(pts, valid)
            return self._write(tensordict_reset)
        m = self._get_reset_mask(tensordict, batch, device)
        # the draws, in the order of the eager definition: episode noise, delay, refresh interval,
        # then the frame's noise
        scale, rotvec = self._draw_noise(batch, device, pts.dtype)
        delay = self._draw_delay(batch, device)
        interval = self._draw_interval(batch, device)
        noise_on = self.scale_std != 0.0 or self.rot_std != 0.0
        frame_scale = frame_rotvec = None
        if noise_on and self.noise_per == "frame":
            frame_scale, frame_rotvec = self._draw_noise(batch, device, pts.dtype)
        (self.episode_scale, self.episode_rot, self.delay_steps, self.countdown, self.since_reset, self.held,
         self.held_valid) = self._reset_fn(
            pts, valid, m, scale, rotvec, delay, interval, frame_scale, frame_rotvec, noise_on, self.episode_scale,
            self.episode_rot, self.delay_steps, self.countdown, self.since_reset, self.ring, self.ring_valid,
            self._head, self.held, self.held_valid)
        return self._write(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for i in range(2):
            if self.out_keys[i] != self.in_keys[i]:
                observation_spec[self.out_keys[i]] = observation_spec[self.in_keys[i]].clone()
        return observation_spec


class LowRateMeasurement(PerceptionTransform):
    """Turns a per-step Sigma Point stream into slow, delayed detections (deployment timing).

    Per env, with the step counter ``c`` (0 at the reset frame): a frame is captured at the
    steps ``c = phase + j * period`` (``j >= 0``) and delivered ``latency`` steps later, in the
    camera frame of its capture step. Defaults: ``period=10`` and ``latency=10`` steps, i.e.
    the 5 Hz detector with 200 ms latency of the paper at 50 Hz control. ``phase`` is 0, or
    uniform in ``{0, ..., period - 1}`` per env and episode with ``random_phase=True``.

    Two modes:
        * ``hold=False`` (for :class:`KFUpsample`): the measurement is present only on the
          delivery step (``valid`` True if the captured frame was valid), with
          ``age = latency``; on other steps the points are zeros, ``valid`` False and
          ``age = latency``.
        * ``hold=True`` ("raw 5 Hz" No-KF ablation): the latest delivered measurement is held;
          ``valid`` is its validity (False before the first delivery) and ``age`` the steps
          since its capture (0 before the first delivery). Use
          ``out_keys=("sigma_points", "sigma_valid", "sigma_meas_age")`` to feed the policy
          directly.

    Reads (``in_keys``): ``"sigma_points"`` ``[*B, M, 3]``, ``"sigma_valid"`` ``[*B]`` bool.
    Writes (``out_keys``): ``"sigma_meas"`` ``[*B, M, 3]``, ``"sigma_meas_valid"`` ``[*B]``
    bool, ``"sigma_meas_age"`` ``[*B]`` int64 (steps).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from siglona.transforms import LowRateMeasurement
        >>> t = LowRateMeasurement(period=3, latency=2)
        >>> arrived = []
        >>> for c in range(9):
        ...     td = t(TensorDict({"sigma_points": torch.full((1, 7, 3), float(c)),
        ...                        "sigma_valid": torch.ones(1, dtype=torch.bool)}, [1]))
        ...     if td["sigma_meas_valid"][0]:
        ...         arrived.append((c, td["sigma_meas"][0, 0, 0].item()))
        >>> arrived                                   # (delivery step, capture step)
        [(2, 0.0), (5, 3.0), (8, 6.0)]
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] = ("sigma_points", "sigma_valid"),
        out_keys: Sequence[NestedKey] = ("sigma_meas", "sigma_meas_valid", "sigma_meas_age"),
        *,
        period: int = 10,
        latency: int = 10,
        hold: bool = False,
        random_phase: bool = False,
        seed: int = 0,
        reset_key: NestedKey | None = None,
    ):
        in_keys, out_keys = list(in_keys), list(out_keys)
        if len(in_keys) != 2 or len(out_keys) != 3:
            raise ValueError("LowRateMeasurement takes in_keys=(sigma, valid) and out_keys=(meas, valid, age)")
        if period < 1 or latency < 0:
            raise ValueError("period must be >= 1 and latency >= 0")
        super().__init__(in_keys, out_keys, seed=seed, reset_key=reset_key)
        self.period = int(period)
        self.latency = int(latency)
        self.hold = bool(hold)
        self.random_phase = bool(random_phase)
        self.ring_len = self.latency + 1
        self._head: torch.Tensor | None = None  # 0-d long: the ring slot of the current frame
        self.ring = self.ring_valid = self.since_reset = self.phase = None
        self.out_meas = self.out_valid = self.out_age = self.delivered = None

    def _read(self, td):
        pts = self._get_input(td, self.in_keys[0])
        valid = self._get_input(td, self.in_keys[1]).to(torch.bool).reshape(pts.shape[:-2])
        return pts, valid

    def _draw_phase(self, batch, device):
        if not self.random_phase or self.period == 1:
            return torch.zeros(batch, dtype=torch.long, device=device)
        return torch.randint(0, self.period, batch, generator=self.generator(device), device=device)

    def _allocate(self, pts, valid):
        batch, device = pts.shape[:-2], pts.device
        self._head = torch.zeros((), dtype=torch.long, device=device)
        self.ring = pts.unsqueeze(0).repeat((self.ring_len,) + (1,) * pts.ndim)
        self.ring_valid = valid.unsqueeze(0).repeat((self.ring_len,) + (1,) * valid.ndim)
        self.since_reset = torch.zeros(batch, dtype=torch.long, device=device)
        self.phase = self._draw_phase(batch, device)
        self.out_meas = torch.zeros_like(pts)
        self.out_valid = torch.zeros(batch, dtype=torch.bool, device=device)
        self.out_age = torch.full(batch, 0 if self.hold else self.latency, dtype=torch.long, device=device)
        self.delivered = torch.zeros(batch, dtype=torch.bool, device=device)
        self._mark_state(batch, device)

    def _arrivals(self):
        """Envs whose frame captured ``latency`` steps ago was a capture step."""
        cap = self.since_reset - self.latency
        return (cap >= 0) & (torch.remainder(cap - self.phase, self.period) == 0)

    def _emit(self, arrive, age_held):
        """Sets the outputs of this step for the envs in ``arrive`` (and the held/empty others)."""
        slot = torch.remainder(self._head - self.latency, self.ring_len)
        meas, meas_valid = ring_get(self.ring, slot), ring_get(self.ring_valid, slot)
        a3 = arrive[..., None, None]
        if self.hold:
            self.out_meas = torch.where(a3, meas, self.out_meas)
            self.out_valid = torch.where(arrive, meas_valid, self.out_valid)
            self.out_age = torch.where(arrive, torch.full_like(age_held, self.latency), age_held)
            self.delivered = self.delivered | arrive
        else:
            self.out_meas = torch.where(a3, meas, torch.zeros_like(meas))
            self.out_valid = arrive & meas_valid
            self.out_age = torch.full_like(self.out_age, self.latency)

    def _write(self, td):
        td.set(self.out_keys[0], self.out_meas.clone())
        td.set(self.out_keys[1], self.out_valid.clone())
        td.set(self.out_keys[2], self.out_age.clone())
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        pts, valid = self._read(next_tensordict)
        if not self._state_matches(pts.shape[:-2], pts.device):
            self._allocate(pts, valid)
            self._emit(self._arrivals(), self.out_age)
            return self._write(next_tensordict)
        self._head = torch.remainder(self._head + 1, self.ring_len)
        ring_put(self.ring, self._head, pts)
        ring_put(self.ring_valid, self._head, valid)
        self.since_reset = self.since_reset + 1
        age_held = torch.where(self.delivered, self.out_age + 1, self.out_age)
        self._emit(self._arrivals(), age_held)
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        pts, valid = self._read(tensordict_reset)
        batch, device = pts.shape[:-2], pts.device
        if not self._state_matches(batch, device):
            self._allocate(pts, valid)
            self._emit(self._arrivals(), self.out_age)
            return self._write(tensordict_reset)
        m = self._get_reset_mask(tensordict, batch, device)
        ring_put(self.ring, self._head, torch.where(m[..., None, None], pts, ring_get(self.ring, self._head)))
        ring_put(self.ring_valid, self._head, torch.where(m, valid, ring_get(self.ring_valid, self._head)))
        self.since_reset = torch.where(m, torch.zeros_like(self.since_reset), self.since_reset)
        self.phase = torch.where(m, self._draw_phase(batch, device), self.phase)
        last = (self.out_meas, self.out_valid, self.out_age)
        if self.hold:
            self.out_meas = torch.where(m[..., None, None], torch.zeros_like(pts), self.out_meas)
            self.out_valid = self.out_valid & ~m
            self.out_age = torch.where(m, torch.zeros_like(self.out_age), self.out_age)
            self.delivered = self.delivered & ~m
        self._emit(self._arrivals() & m, self.out_age)
        # envs not being reset repeat their last output (their state does not advance)
        self.out_meas = torch.where(m[..., None, None], self.out_meas, last[0])
        self.out_valid = torch.where(m, self.out_valid, last[1])
        self.out_age = torch.where(m, self.out_age, last[2])
        return self._write(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_spec = observation_spec[self.in_keys[0]]
        batch, device = observation_spec.shape, in_spec.device
        observation_spec[self.out_keys[0]] = in_spec.clone()
        observation_spec[self.out_keys[1]] = Categorical(2, shape=batch, dtype=torch.bool, device=device)
        observation_spec[self.out_keys[2]] = Bounded(
            low=0, high=self.latency + self.period, shape=batch, dtype=torch.int64, device=device
        )
        return observation_spec

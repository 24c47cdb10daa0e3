"""A tiny batched TorchRL env that emits what the perception transforms read.

A static sphere (surface points + outward normals) seen by a camera that translates, yaws
at a per-episode rate (so the object leaves the field of view in some episodes) and wobbles
by small random rotations. Episodes last a random number of steps per env, so rollouts with
``break_when_any_done=False`` exercise partial resets through ``"_reset"``.

Keys: ``"points_c"`` ``[*B, N, 3]``, ``"normals_c"`` ``[*B, N, 3]`` (camera frame, OpenCV),
``"T_world_cam"`` ``[*B, 4, 4]``; a dummy action ``[*B, 1]`` that is ignored.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


def _axis_angle(rotvec: torch.Tensor) -> torch.Tensor:
    theta = rotvec.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = rotvec / theta
    x, y, z = k.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(rotvec.shape[:-1] + (3, 3))
    th = theta.unsqueeze(-1)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + torch.sin(th) * K + (1 - torch.cos(th)) * (K @ K)


def _yaw(angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(c), torch.zeros_like(c)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(angle.shape + (3, 3))


# camera looking along world +x, z up: columns = (right, down, forward) in world coordinates
_R_LEVEL = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class DummyPointCloudEnv(EnvBase):
    """See the module docstring.

    Args:
        batch_size: any batch shape, e.g. ``(4,)`` or ``(2, 3)``.
        num_points: surface samples of the sphere.
        radius: sphere radius (m).
        episode_len: ``(lo, hi)`` inclusive range of episode lengths in steps.
        yaw_rate: max |yaw rate| per step (rad); 0 keeps the object in view.
        wobble: std of the random rotation per step (rad).
        move: std of the camera translation per step (m).
    """

    def __init__(
        self,
        batch_size=(4,),
        num_points: int = 64,
        radius: float = 0.05,
        episode_len=(4, 9),
        yaw_rate: float = 0.25,
        wobble: float = 0.02,
        move: float = 0.01,
        device="cpu",
        seed: int = 0,
        dtype=torch.float32,
    ):
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.num_points = int(num_points)
        self.radius = float(radius)
        self.episode_len = (int(episode_len[0]), int(episode_len[1]))
        self.yaw_rate, self.wobble, self.move = float(yaw_rate), float(wobble), float(move)
        self.dtype = dtype
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(seed)
        B = self.batch_size
        n = torch.randn(self.num_points, 3, generator=self.rng, device=self.device, dtype=dtype)
        self.unit_normals = n / n.norm(dim=-1, keepdim=True)  # object frame
        self.observation_spec = Composite(
            points_c=Unbounded(shape=(*B, self.num_points, 3), dtype=dtype, device=self.device),
            normals_c=Unbounded(shape=(*B, self.num_points, 3), dtype=dtype, device=self.device),
            T_world_cam=Unbounded(shape=(*B, 4, 4), dtype=dtype, device=self.device),
            shape=B,
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*B, 1), dtype=dtype, device=self.device)
        self.reward_spec = Unbounded(shape=(*B, 1), dtype=dtype, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            shape=B,
            device=self.device,
        )
        z3 = torch.zeros((*B, 3), dtype=dtype, device=self.device)
        self.cam_pos, self.obj_pos = z3.clone(), z3.clone()
        self.R_wc = _R_LEVEL.to(self.device, dtype).expand((*B, 3, 3)).clone()
        self.omega = torch.zeros(B, dtype=dtype, device=self.device)
        self.count = torch.zeros(B, dtype=torch.long, device=self.device)
        self.ep_len = torch.ones(B, dtype=torch.long, device=self.device)

    # ------------------------------------------------------------------ helpers
    def _rand(self, *shape):
        return torch.rand(shape, generator=self.rng, device=self.device, dtype=self.dtype)

    def _randn(self, *shape):
        return torch.randn(shape, generator=self.rng, device=self.device, dtype=self.dtype)

    @property
    def T_world_cam(self) -> torch.Tensor:
        B = self.batch_size
        T = torch.zeros((*B, 4, 4), dtype=self.dtype, device=self.device)
        T[..., :3, :3] = self.R_wc
        T[..., :3, 3] = self.cam_pos
        T[..., 3, 3] = 1.0
        return T

    def _obs(self) -> dict:
        Rcw = self.R_wc.transpose(-1, -2)
        pts_w = self.obj_pos.unsqueeze(-2) + self.radius * self.unit_normals
        pts_c = (pts_w - self.cam_pos.unsqueeze(-2)) @ Rcw.transpose(-1, -2)
        nrm_c = self.unit_normals @ Rcw.transpose(-1, -2)
        return {"points_c": pts_c, "normals_c": nrm_c, "T_world_cam": self.T_world_cam}

    def _done(self, done: torch.Tensor) -> dict:
        d = done.unsqueeze(-1)
        return {"done": d.clone(), "terminated": d.clone(), "truncated": torch.zeros_like(d)}

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(B, dtype=torch.bool, device=self.device) if mask is None else mask.reshape(B)
        m1, m3 = mask, mask.unsqueeze(-1)
        cam = 0.5 * self._randn(*B, 3)
        cam[..., 2] = 0.4 + 0.05 * self._randn(*B)
        yaw = (2 * self._rand(*B) - 1) * math.pi
        R = _yaw(yaw) @ _R_LEVEL.to(self.device, self.dtype) @ _axis_angle(0.1 * self._randn(*B, 3))
        ahead = torch.stack([0.05 * self._randn(*B), 0.05 * self._randn(*B), 0.6 + 0.6 * self._rand(*B)], -1)
        obj = cam + (R @ ahead.unsqueeze(-1)).squeeze(-1)
        lo, hi = self.episode_len
        ep_len = torch.randint(lo, hi + 1, B, generator=self.rng, device=self.device)
        self.cam_pos = torch.where(m3, cam, self.cam_pos)
        self.R_wc = torch.where(m3.unsqueeze(-1), R, self.R_wc)
        self.obj_pos = torch.where(m3, obj, self.obj_pos)
        self.omega = torch.where(m1, (2 * self._rand(*B) - 1) * self.yaw_rate, self.omega)
        self.count = torch.where(m1, torch.zeros_like(self.count), self.count)
        self.ep_len = torch.where(m1, ep_len, self.ep_len)
        out = self._obs()
        out.update(self._done(torch.zeros(B, dtype=torch.bool, device=self.device)))
        return TensorDict(out, batch_size=B, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B = self.batch_size
        self.cam_pos = self.cam_pos + self.move * self._randn(*B, 3)
        self.R_wc = _yaw(self.omega) @ self.R_wc @ _axis_angle(self.wobble * self._randn(*B, 3))
        self.count = self.count + 1
        out = self._obs()
        out.update(self._done(self.count >= self.ep_len))
        out["reward"] = torch.zeros((*B, 1), dtype=self.dtype, device=self.device)
        return TensorDict(out, batch_size=B, device=self.device)

    def _set_seed(self, seed: int | None):
        self.rng.manual_seed(0 if seed is None else int(seed))


# ---------------------------------------------------------------------------- CUDA helpers
requires_cuda = __import__("pytest").mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


class no_host_sync:
    """Context manager: any CUDA host synchronisation inside raises (torch sync debug mode)."""

    def __enter__(self):
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        return self

    def __exit__(self, *exc):
        torch.cuda.set_sync_debug_mode(0)
        return False

"""Legged bases that follow the SigLoMa policy's commands [v_x, v_y, w_z, pitch] at 50 Hz.

* :class:`ControlledGo2` (the default of every experiment): the simulated Go2 on MuJoCo Warp
  driven by a learned low-level controller (siglona's own, or a TorchScript file under
  ``task.controller_format=torchscript``; see :func:`siglona.envs.controller.load_controller`).
* :class:`IdealTracker`: a first-order kinematic tracker of the commands, with no physics. It
  exists for fast unit tests of the task logic and is never a default.

Both expose the same read-outs (``base_pos``, ``base_quat``, ``lin_vel_b``, ``ang_vel_b``,
``projected_gravity``), ``reset(mask, gen, xy, yaw)``, ``apply_commands(cmd)`` and ``fell()``.
"""

from __future__ import annotations

import torch

from .go2 import PROPRIO_FRAME, Go2, InitConfig, ProprioConfig, ProprioHistory, RandomizationConfig
from .robot import RobotConfig
from .rotations import quat_from_euler_zyx, quat_rotate_inverse
from .sim import SimConfig


class ControlledGo2:
    """The Go2 under a low-level controller (see :mod:`siglona.envs.controller`).

    ``reset_forward``: whether :meth:`reset` ends with MuJoCo's forward pass (``Go2.reset``'s
    ``forward``). The base's read-outs and the controller's history come from ``qpos`` and
    ``qvel`` only, so a task whose reset observation reads nothing else may turn it off.
    """

    def __init__(self, robot: RobotConfig, sim: SimConfig, randomization: RandomizationConfig,
                 controller, min_gravity_z: float = -0.5, reset_forward: bool = True):
        self.reset_forward = bool(reset_forward)
        meta = controller.meta
        proprio = ProprioConfig(**meta["proprio"]) if "proprio" in meta else ProprioConfig()
        action_scale = float(meta.get("action_scale", 0.25))
        init = InitConfig(joint_scale=(1.0, 1.0), random_yaw=False, lin_vel=0.0, ang_vel=0.0)
        self.go2 = Go2(robot, sim, randomization, init, action_scale)
        self.proprio = ProprioHistory(self.go2, proprio)
        if controller.obs_size != self.proprio.size:
            raise ValueError(
                f"controller {meta.get('path')} expects {controller.obs_size} inputs, the proprioceptive "
                f"history has {self.proprio.size} ({proprio.history} x {PROPRIO_FRAME})")
        self.controller = controller.to(self.go2.device)
        self.device = self.go2.device
        self.num_envs = self.go2.num_envs
        self.dt = self.go2.dt
        self.min_gravity_z = min_gravity_z
        self.last_joint_action = torch.zeros(self.num_envs, 12, device=self.device)
        self.noise_gen = None

    # read-outs
    base_pos = property(lambda self: self.go2.base_pos)
    base_quat = property(lambda self: self.go2.base_quat)
    lin_vel_b = property(lambda self: self.go2.lin_vel_b)
    ang_vel_b = property(lambda self: self.go2.ang_vel_b)
    projected_gravity = property(lambda self: self.go2.projected_gravity)

    def reset(self, mask, gen, xy, yaw):
        self.noise_gen = gen
        self.go2.reset(mask, gen, origin_xy=xy, yaw=yaw, forward=self.reset_forward)
        u = None
        if self.proprio.cfg.noise and gen is not None:  # the first frame's observation noise
            u = torch.rand(self.num_envs, PROPRIO_FRAME, device=self.device, generator=gen)
        self._refill(mask, u)

    def _refill_eager(self, mask, u):
        """The controller's history of the worlds in ``mask`` filled with their first frame (zero
        commands and last action; ``u``: the uniform draw of its noise); the other worlds keep
        theirs. Compiled as ``self._refill`` by ``compile_reset``."""
        self.last_joint_action.masked_fill_(mask.unsqueeze(-1), 0.0)
        zero = torch.zeros(self.num_envs, 4, device=self.device)
        frame = self.proprio.noise_from(self.proprio.clean_frame(zero, self.last_joint_action), u)
        self.proprio.refill(frame, mask)

    _refill = _refill_eager

    def compile_reset(self, mode: str | None = None) -> None:
        """The reset's computation after its draws through ``torch.compile`` (the speed plan's ``compile_reset``):
        the Go2's standing state and model fields, and the controller's first history."""
        from ..config import CompiledOrEager

        self.go2.compile_reset(mode)
        self._refill = CompiledOrEager(self._refill_eager, "speed=auto", "controller history reset", mode)

    def apply_commands(self, cmd: torch.Tensor):
        u = None
        if self.proprio.cfg.noise and self.noise_gen is not None:  # the frame's observation noise
            u = torch.rand(self.num_envs, PROPRIO_FRAME, device=self.device, generator=self.noise_gen)
        self._command(cmd, u)
        self.go2.sim.step()

    def _command_eager(self, cmd: torch.Tensor, u: torch.Tensor | None) -> None:
        """The controller's step before the physics: its observation frame from ``cmd`` (``u``: the
        uniform draw of its noise), the history, the controller, the joint targets. Compiled as
        ``self._command`` by ``compile_controller``."""
        frame = self.proprio.noise_from(self.proprio.clean_frame(cmd, self.last_joint_action), u)
        action = self.controller(self.proprio.push(frame))
        self.go2.set_targets(action)
        self.last_joint_action.copy_(action)

    _command = _command_eager

    def compile_controller(self, mode: str | None = None) -> None:
        """The controller's step before the physics (``_command_eager``) through ``torch.compile``
        (the speed plan's ``compile_controller``); the noise draw and the Warp physics stay eager."""
        from ..config import CompiledOrEager

        self._command = CompiledOrEager(self._command_eager, "speed=auto", "controller step", mode)

    def fell(self) -> torch.Tensor:
        return self.fell_and_diverged()[0]

    def overflowed(self) -> torch.Tensor:
        """Worlds whose physics dropped contacts or constraint rows since the last call."""
        return self.go2.sim.overflowed()

    def fell_and_diverged(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Worlds that fell (base contact, tilted, or a diverged physics state) and, of them, those
        whose physics diverged (bool [num_envs] each)."""
        base_contact = self.go2.contacts()["base"]
        tilted = self.go2.projected_gravity[:, 2] > self.min_gravity_z
        diverged = self.go2.diverged()
        return base_contact | tilted | diverged, diverged


class IdealTracker:
    """First-order tracking of [v_x, v_y, w_z, pitch] (time constant ``tau``) at a fixed height.

    For unit tests of the task only; see the module docstring.
    """

    def __init__(self, num_envs: int, device, dt: float = 0.02, tau: float = 0.1, height: float = 0.28):
        self.num_envs, self.device, self.dt = num_envs, torch.device(device), dt
        self.alpha = min(1.0, dt / tau)
        self.height = height
        self.xy = torch.zeros(num_envs, 2, device=self.device)
        self.yaw = torch.zeros(num_envs, device=self.device)
        self.pitch = torch.zeros(num_envs, device=self.device)
        self.vel = torch.zeros(num_envs, 4, device=self.device)  # v_x, v_y, w_z, pitch rate
        self.gravity_w = torch.tensor([0.0, 0.0, -1.0], device=self.device)

    @property
    def base_pos(self):
        z = torch.full((self.num_envs, 1), self.height, device=self.device)
        return torch.cat([self.xy, z], -1)

    @property
    def base_quat(self):
        return quat_from_euler_zyx(self.yaw, self.pitch, torch.zeros_like(self.yaw))

    @property
    def lin_vel_b(self):
        c, s = torch.cos(self.yaw), torch.sin(self.yaw)
        v_w = torch.stack([c * self.vel[:, 0] - s * self.vel[:, 1],
                           s * self.vel[:, 0] + c * self.vel[:, 1], torch.zeros_like(c)], -1)
        return quat_rotate_inverse(self.base_quat, v_w)

    @property
    def ang_vel_b(self):
        w_w = torch.stack([torch.zeros_like(self.yaw), torch.zeros_like(self.yaw), self.vel[:, 2]], -1)
        return quat_rotate_inverse(self.base_quat, w_w)

    @property
    def projected_gravity(self):
        return quat_rotate_inverse(self.base_quat, self.gravity_w.expand(self.num_envs, 3))

    def reset(self, mask, gen, xy, yaw):
        m = mask.unsqueeze(-1)
        self.xy.copy_(torch.where(m, xy, self.xy))
        self.yaw.copy_(torch.where(mask, yaw, self.yaw))
        self.pitch.masked_fill_(mask, 0.0)
        self.vel.masked_fill_(m, 0.0)

    def apply_commands(self, cmd: torch.Tensor):
        a = self.alpha
        self.vel[:, 0:3] += a * (cmd[:, 0:3] - self.vel[:, 0:3])
        new_pitch = self.pitch + a * (cmd[:, 3] - self.pitch)
        self.vel[:, 3] = (new_pitch - self.pitch) / self.dt
        self.pitch.copy_(new_pitch)
        c, s = torch.cos(self.yaw), torch.sin(self.yaw)
        self.xy[:, 0] += (c * self.vel[:, 0] - s * self.vel[:, 1]) * self.dt
        self.xy[:, 1] += (s * self.vel[:, 0] + c * self.vel[:, 1]) * self.dt
        self.yaw.copy_(torch.remainder(self.yaw + self.vel[:, 2] * self.dt + torch.pi, 2 * torch.pi) - torch.pi)

    def fell(self) -> torch.Tensor:
        return torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    def fell_and_diverged(self) -> tuple[torch.Tensor, torch.Tensor]:
        fell = self.fell()
        return fell, torch.zeros_like(fell)  # no physics to diverge

    def overflowed(self) -> torch.Tensor:
        return torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)  # nor to overflow

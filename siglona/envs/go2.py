"""The simulated Go2: state read-outs, joint-target control, resets and domain randomisation.

:class:`Go2` wraps a :class:`~siglona.envs.sim.WarpSim` of the model from
:mod:`siglona.envs.robot` and is shared by the locomotion task (which trains the low-level
controller) and the loco-manipulation task (which drives the robot through that controller).
Everything is batched over worlds and stays on the sim's device.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import torch

from .reduce import world_sum
from .robot import CALF_BODIES, FOOT_GEOMS, JOINT_NAMES, THIGH_BODIES, RobotConfig, build_go2_model
from .rotations import quat_from_euler_zyx, quat_rotate, quat_rotate_inverse
from .sim import SimConfig, WarpSim


@dataclass
class RandomizationConfig:
    """Per-episode domain randomisation (uniform ranges; ``enabled=False`` turns all off)."""
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"friction": "ordered >= 0", "restitution": "ordered [0, 1]",
              "added_mass": "ordered [-inf, inf]", "com_shift": "ordered [-inf, inf]"}


    enabled: bool = True
    friction: tuple[float, float] = (0.3, 2.0)
    restitution: tuple[float, float] = (0.0, 0.5)
    added_mass: tuple[float, float] = (-1.0, 2.0)
    com_shift: tuple[float, float] = (-0.03, 0.03)

    def __post_init__(self):
        for name in ("friction", "restitution", "added_mass", "com_shift"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"randomization.{name}: low {lo} > high {hi}")
        if self.friction[0] <= 0:
            raise ValueError(f"randomization.friction must be positive, got {self.friction}")
        if not (0.0 <= self.restitution[0] and self.restitution[1] < 1.0):
            raise ValueError(f"randomization.restitution must lie in [0, 1), got {self.restitution}")


@dataclass
class InitConfig:
    """Initial state of an episode."""
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"joint_scale": "ordered > 0", "xy_range": ">= 0", "lin_vel": ">= 0", "ang_vel": ">= 0"}


    joint_scale: tuple[float, float] = (0.8, 1.2)  # multiplies the default joint positions
    xy_range: float = 0.0
    random_yaw: bool = True
    lin_vel: float = 0.2  # |v| of the initial base velocity components, m/s
    ang_vel: float = 0.2


def restitution_to_damping_ratio(e: torch.Tensor) -> torch.Tensor:
    """Damping ratio of MuJoCo's contact spring-damper that bounces with restitution ``e``.

    For a linear spring-damper, e = exp(-zeta pi / sqrt(1 - zeta^2)), so
    zeta = -ln e / sqrt(pi^2 + ln^2 e); e = 0 maps to critical damping (zeta = 1).
    """
    log_e = torch.log(e.clamp_min(1e-12))
    zeta = -log_e / torch.sqrt(torch.pi**2 + log_e**2)
    return torch.where(e <= 0, torch.ones_like(zeta), zeta)


class Go2:
    """Batched Go2 on MuJoCo Warp.

    Args:
        robot: model options (gripper, camera, PD gains, default pose).
        sim: sizes and device of the simulation.
        randomization: per-episode physics randomisation.
        init: initial-state distribution.
        action_scale: joint target = default + action_scale * action.
    """

    def __init__(self, robot: RobotConfig, sim: SimConfig, randomization: RandomizationConfig,
                 init: InitConfig | None = None, action_scale: float = 0.25):
        self.robot_cfg = robot
        self.rand_cfg = randomization
        self.init_cfg = init or InitConfig()
        self.action_scale = float(action_scale)
        mjm = build_go2_model(robot)
        self.mjm = mjm
        self.sim = WarpSim(mjm, sim)
        self.device = self.sim.device
        self.num_envs = self.sim.nworld
        self.dt = self.sim.dt
        dev = self.device

        def ids(kind, names):
            out = [mujoco.mj_name2id(mjm, kind, n) for n in names]
            if min(out) < 0:
                raise KeyError(f"model lacks one of {names}")
            return torch.tensor(out, device=dev)

        self.joint_qpos_adr = ids(mujoco.mjtObj.mjOBJ_JOINT, JOINT_NAMES)
        self.joint_qpos_adr = torch.as_tensor(mjm.jnt_qposadr, device=dev)[self.joint_qpos_adr]
        self.foot_geoms = ids(mujoco.mjtObj.mjOBJ_GEOM, FOOT_GEOMS)
        base_body = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, "base")
        self.base_body = base_body
        geom_body = torch.as_tensor(mjm.geom_bodyid, device=dev)
        collides = torch.as_tensor(mjm.geom_conaffinity, device=dev) > 0
        self.base_geoms = torch.nonzero((geom_body == base_body) & collides).flatten()
        leg_bodies = ids(mujoco.mjtObj.mjOBJ_BODY, THIGH_BODIES + CALF_BODIES)
        is_leg = (geom_body.unsqueeze(-1) == leg_bodies).any(-1) & collides
        is_leg[self.foot_geoms] = False
        self.leg_geoms = torch.nonzero(is_leg).flatten()
        self.floor_geom = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self.gripper_site = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_SITE, "gripper_center")
        self.contact_geoms = torch.cat([self.foot_geoms, self.base_geoms, self.leg_geoms,
                                        torch.tensor([self.floor_geom], device=dev)])

        self.default_joint_pos = torch.tensor(robot.default_joint_pos, device=dev, dtype=torch.float32)
        lo = torch.as_tensor(mjm.jnt_range[1:, 0], device=dev, dtype=torch.float32)
        hi = torch.as_tensor(mjm.jnt_range[1:, 1], device=dev, dtype=torch.float32)
        self.joint_limits = torch.stack([lo, hi], -1)
        self.torque_limit = torch.as_tensor(mjm.actuator_forcerange[:, 1], device=dev, dtype=torch.float32)
        self.gripper_center_b = torch.tensor(robot.gripper_center, device=dev, dtype=torch.float32)
        self.gravity_w = torch.tensor([0.0, 0.0, -1.0], device=dev)
        self.added_mass = torch.zeros(self.num_envs, device=dev)
        self.friction = torch.ones(self.num_envs, device=dev)
        self.num_diverged = torch.zeros((), device=dev, dtype=torch.long)

    # -- state read-outs (all [N, ...], computed from the torch views) -------------------------
    @property
    def base_pos(self) -> torch.Tensor:
        return self.sim.qpos[:, 0:3]

    @property
    def base_quat(self) -> torch.Tensor:
        return self.sim.qpos[:, 3:7]

    @property
    def lin_vel_w(self) -> torch.Tensor:
        return self.sim.qvel[:, 0:3]

    @property
    def ang_vel_b(self) -> torch.Tensor:
        return self.sim.qvel[:, 3:6]

    @property
    def lin_vel_b(self) -> torch.Tensor:
        return quat_rotate_inverse(self.base_quat, self.lin_vel_w)

    @property
    def ang_vel_w(self) -> torch.Tensor:
        return quat_rotate(self.base_quat, self.ang_vel_b)

    @property
    def projected_gravity(self) -> torch.Tensor:
        return quat_rotate_inverse(self.base_quat, self.gravity_w.expand(self.num_envs, 3))

    @property
    def joint_pos(self) -> torch.Tensor:
        return self.sim.qpos[:, 7:19]

    @property
    def joint_vel(self) -> torch.Tensor:
        return self.sim.qvel[:, 6:18]

    @property
    def joint_acc(self) -> torch.Tensor:
        return self.sim.qacc[:, 6:18]

    @property
    def torques(self) -> torch.Tensor:
        return self.sim.actuator_force

    def heading_velocity(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Base linear velocity in the yaw-aligned frame (xy) and the world yaw rate."""
        q = self.base_quat
        w, x, y, z = q.unbind(-1)
        yaw = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        c, s = torch.cos(yaw), torch.sin(yaw)
        v = self.lin_vel_w
        vx = c * v[:, 0] + s * v[:, 1]
        vy = -s * v[:, 0] + c * v[:, 1]
        return torch.stack([vx, vy], -1), self.ang_vel_w[:, 2]

    def base_pitch(self) -> torch.Tensor:
        """Body pitch (positive nose down), from the projected gravity: g_b.x = sin(pitch)."""
        return torch.asin(self.projected_gravity[:, 0].clamp(-1.0, 1.0))

    def gripper_pos_w(self) -> torch.Tensor:
        return self.base_pos + quat_rotate(self.base_quat, self.gripper_center_b.expand(self.num_envs, 3))

    def contacts(self) -> dict[str, torch.Tensor]:
        """Contact flags of the feet [N, 4], base [N], and thighs / calves (count [N])."""
        geoms = torch.cat([self.foot_geoms, self.base_geoms, self.leg_geoms])
        flags = self.sim.geom_contacts(geoms)
        nf, nb = len(self.foot_geoms), len(self.base_geoms)
        return {
            "feet": flags[:, :nf],
            "base": flags[:, nf:nf + nb].any(-1),
            "legs": flags[:, nf + nb:].sum(-1),
        }

    # -- control -------------------------------------------------------------------------------
    def apply_action(self, action: torch.Tensor):
        """Joint position targets = default + action_scale * action, then one control step."""
        self.set_targets(action)
        self.sim.step()

    def set_targets(self, action: torch.Tensor):
        """Joint position targets = default + action_scale * action (no physics step)."""
        self.sim.ctrl.copy_(self.default_joint_pos + self.action_scale * action)

    def diverged(self) -> torch.Tensor:
        bad = self.sim.diverged()
        self.num_diverged += world_sum(bad)
        return bad

    # -- resets --------------------------------------------------------------------------------
    def _uniform(self, lo: float, hi: float, shape, gen: torch.Generator) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(shape, device=self.device, generator=gen)

    def reset(self, mask: torch.Tensor, gen: torch.Generator, origin_xy: torch.Tensor | None = None,
              yaw: torch.Tensor | None = None, forward: bool = True):
        """Reset the worlds in ``mask`` to a randomised standing state (and resample physics).

        ``forward``: run MuJoCo's forward pass over every world afterwards, so that the derived
        quantities (``xpos``, ``site_xpos``, contacts, ``qacc``, ``actuator_force``) belong to
        the new state. The next :meth:`apply_action` recomputes all of them from ``qpos``,
        ``qvel`` and ``ctrl`` (MuJoCo Warp writes the solver's warm start in the integration, not
        in forward), so a caller whose reset observation reads only the state may pass False:
        the trajectory is the same, and a reset costs one forward pass less (about one physics
        step of the ``decimation`` in a control step). Until that step, the derived quantities of
        the reset worlds are those of their last state.
        """
        n, dev, ic = self.num_envs, self.device, self.init_cfg
        u_xy = self._rand((n, 2), gen) if ic.xy_range > 0 else None
        if yaw is None:
            yaw = self._uniform(-torch.pi, torch.pi, (n,), gen) if ic.random_yaw else torch.zeros(n, device=dev)
        u_joint, u_lin, u_ang = self._rand((n, 12), gen), self._rand((n, 3), gen), self._rand((n, 3), gen)
        self.randomize(mask, gen)
        self.sim.clear(mask)  # sim.reset in three parts: the standing state's write compiles with it
        self._standing_state(mask, origin_xy, u_xy, yaw, u_joint, u_lin, u_ang)
        if forward:
            self.sim.forward()

    def _rand(self, shape, gen: torch.Generator) -> torch.Tensor:
        return torch.rand(shape, device=self.device, generator=gen)

    def compile_reset(self, mode: str | None = None) -> None:
        """Send the reset's computation after its draws (standing state, model fields) through
        ``torch.compile`` (the speed plan's ``compile_reset``); the draws stay eager, in the same order."""
        from ..config import CompiledOrEager

        self._standing_state = CompiledOrEager(self._standing_state_eager, "speed=auto",
                                               "Go2 standing state", mode)
        self._model_fields = CompiledOrEager(self._model_fields_eager, "speed=auto",
                                             "Go2 model fields", mode)

    def _standing_state_eager(self, mask, origin_xy, u_xy, yaw, u_joint, u_lin, u_ang):
        """The standing state (qpos, qvel, ctrl) of the worlds in ``mask`` from the reset's uniform
        draws in [0, 1) (``u_xy`` None: no xy offset), scaled to the ranges of ``init_cfg`` here,
        written into the sim (``WarpSim.write_state``)."""
        ic = self.init_cfg
        n = yaw.shape[0]
        qpos = self.sim.init_qpos.expand(n, -1).clone()
        if origin_xy is not None:
            qpos[:, 0:2] = origin_xy
        if u_xy is not None:
            qpos[:, 0:2] += -ic.xy_range + 2 * ic.xy_range * u_xy
        zero = torch.zeros_like(yaw)
        qpos[:, 3:7] = quat_from_euler_zyx(yaw, zero, zero)
        lo, hi = self.joint_limits.unbind(-1)
        joint_scale = ic.joint_scale[0] + (ic.joint_scale[1] - ic.joint_scale[0]) * u_joint
        qpos[:, 7:19] = torch.minimum(torch.maximum(self.default_joint_pos * joint_scale, lo), hi)
        qvel = torch.zeros(n, self.mjm.nv, device=yaw.device)
        qvel[:, 0:3] = -ic.lin_vel + 2 * ic.lin_vel * u_lin
        qvel[:, 3:6] = -ic.ang_vel + 2 * ic.ang_vel * u_ang
        self.sim.write_state(mask, qpos, qvel, self.default_joint_pos.expand(n, 12))

    _standing_state = _standing_state_eager

    def _model_fields_eager(self, mask, u):
        """Per-world friction, solref, mass and COM of the worlds in ``mask`` from the
        randomisation's uniform draws ``u`` = (friction, restitution, added mass, COM shift),
        scaled to the ranges of ``rand_cfg`` here (``None``: the model's defaults), written into
        the sim's model fields; keeps the friction and added mass of those worlds."""
        fields = self.sim.default_model_fields
        friction = fields["geom_friction"].clone()
        solref = fields["geom_solref"].clone()
        mass = fields["body_mass"].clone()
        ipos = fields["body_ipos"].clone()
        if u is not None:
            rc = self.rand_cfg
            (mu, restitution, dm, com) = (lo + (hi - lo) * x for (lo, hi), x in zip(
                (rc.friction, rc.restitution, rc.added_mass, rc.com_shift), u))
            self.friction.copy_(torch.where(mask, mu, self.friction))
            self.added_mass.copy_(torch.where(mask, dm, self.added_mass))
            friction[:, self.contact_geoms, 0] = mu.unsqueeze(-1)
            solref[:, self.foot_geoms, 1] = restitution_to_damping_ratio(restitution).unsqueeze(-1)
            mass[:, self.base_body] += dm
            ipos[:, self.base_body] += com
        self.sim.randomize(mask, geom_friction=friction, geom_solref=solref, body_mass=mass, body_ipos=ipos)

    _model_fields = _model_fields_eager

    def randomize(self, mask: torch.Tensor, gen: torch.Generator):
        """Sample friction, restitution, base mass and COM for the worlds in ``mask``."""
        n = self.num_envs
        u = None
        if self.rand_cfg.enabled:
            u = (self._rand((n,), gen), self._rand((n,), gen), self._rand((n,), gen), self._rand((n, 3), gen))
        self._model_fields(mask, u)


@dataclass
class ProprioConfig:
    """Scales and noise of the low-level controller's observation frame (uniform noise)."""
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"ang_vel_scale": "> 0", "joint_vel_scale": "> 0", "command_scale": "> 0",
              "noise_ang_vel": ">= 0", "noise_gravity": ">= 0", "noise_joint_pos": ">= 0",
              "noise_joint_vel": ">= 0", "history": ">= 1"}


    ang_vel_scale: float = 0.25
    joint_vel_scale: float = 0.05
    command_scale: tuple[float, float, float, float] = (2.0, 2.0, 0.25, 1.0)
    noise: bool = True
    noise_ang_vel: float = 0.2
    noise_gravity: float = 0.05
    noise_joint_pos: float = 0.01
    noise_joint_vel: float = 1.5
    history: int = 5


PROPRIO_FRAME = 3 + 3 + 4 + 12 + 12 + 12  # ang vel, gravity, commands, joint pos / vel, last action


class ProprioHistory:
    """The low-level controller's observation: ``history`` frames of
    [angular velocity, projected gravity, 4 commands, joint positions - default, joint velocities,
    last action], newest last, flattened to ``[N, history * 46]``.

    Shared by the locomotion task (which trains the controller) and the loco-manipulation task
    (which runs it), so that both build exactly the same input.
    """

    def __init__(self, robot: Go2, cfg: ProprioConfig):
        if cfg.history <= 0:
            raise ValueError(f"proprio.history must be positive, got {cfg.history}")
        self.robot = robot
        self.cfg = cfg
        self.buffer = torch.zeros(robot.num_envs, cfg.history, PROPRIO_FRAME, device=robot.device)
        self.command_scale = torch.tensor(cfg.command_scale, device=robot.device)
        self.noise_scale = torch.cat([
            torch.full((3,), cfg.noise_ang_vel * cfg.ang_vel_scale),
            torch.full((3,), cfg.noise_gravity),
            torch.zeros(4),
            torch.full((12,), cfg.noise_joint_pos),
            torch.full((12,), cfg.noise_joint_vel * cfg.joint_vel_scale),
            torch.zeros(12),
        ]).to(robot.device)

    @property
    def size(self) -> int:
        return self.cfg.history * PROPRIO_FRAME

    def frame(self, commands: torch.Tensor, last_action: torch.Tensor, gen: torch.Generator | None) -> torch.Tensor:
        """One observation frame; with observation noise when it is on and ``gen`` is given."""
        return self.add_noise(self.clean_frame(commands, last_action), gen)

    def clean_frame(self, commands: torch.Tensor, last_action: torch.Tensor) -> torch.Tensor:
        """The frame without observation noise (non-finite entries zeroed)."""
        r, c = self.robot, self.cfg
        parts = [
            r.ang_vel_b * c.ang_vel_scale,
            r.projected_gravity,
            commands * self.command_scale,
            r.joint_pos - r.default_joint_pos,
            r.joint_vel * c.joint_vel_scale,
            last_action,
        ]
        return torch.nan_to_num(torch.cat(parts, -1), nan=0.0, posinf=0.0, neginf=0.0)

    def add_noise(self, frame: torch.Tensor, gen: torch.Generator | None) -> torch.Tensor:
        """``frame`` plus uniform observation noise (unchanged when noise is off or ``gen`` is None)."""
        if not self.cfg.noise or gen is None:
            return frame
        return self.noise_from(frame, torch.rand(frame.shape, device=frame.device, generator=gen))

    def noise_from(self, frame: torch.Tensor, u: torch.Tensor | None) -> torch.Tensor:
        """``add_noise`` from its uniform draw ``u`` (shaped as ``frame``; None: no noise)."""
        if u is None:
            return frame
        return frame + self.noise_scale * (2 * u - 1)

    def push(self, frame: torch.Tensor) -> torch.Tensor:
        """Append a frame for every world (oldest dropped); returns the flat history."""
        self.buffer.copy_(torch.cat([self.buffer[:, 1:], frame.unsqueeze(1)], 1))
        return self.buffer.flatten(1)

    def refill(self, frame: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Fill the whole history of the worlds in ``mask`` with ``frame`` (episode start); the
        other worlds keep theirs untouched. Returns the flat history."""
        filled = frame.unsqueeze(1).expand_as(self.buffer)
        self.buffer.copy_(torch.where(mask.view(-1, 1, 1), filled, self.buffer))
        return self.buffer.flatten(1)

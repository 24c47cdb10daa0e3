"""SigLoMa loco-manipulation: reach the optimal grasp or release pose of an object that the robot
sees only through its ego-centric camera.

The env emits what the perception transforms read (object points and normals in the camera
frame, the camera pose) plus proprioception, and computes the paper's reward (table 3), success,
failure and the Active Sampling Curriculum. ``make_siglona_env`` stacks the perception pipeline
of the config on top of it (SigmaPointTransform -> SigmaPointNoise -> BlindSpotDrift ->
HistoryStack) and drops the raw clouds from the rollout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from ..config import CompiledOrEager
from siglona.transforms.geometry import PinholeIntrinsics, rotate_vectors, small_matmul
from . import rewards as R
from .bases import ControlledGo2, IdealTracker
from .batched import BatchedEnv
from .curriculum import INIT_NEAR, INIT_REPLAY, INIT_UNIFORM, ActiveSamplingCurriculum, ASCConfig
from .go2 import RandomizationConfig
from .object_bank import ObjectBank, ObjectSetConfig
from .reduce import world_sum
from .robot import RobotConfig, cam_rotation_base_cv
from .rotations import euler_zyx, make_transform, quat_from_euler_zyx, quat_rotate, quat_to_mat
from .sim import SimConfig
from .task import (TASK_NAMES, Targets, TaskGeometryConfig, is_failure, is_success,
                   optimal_pose, path_distance, pose_errors, weighted_errors)
from .view import reset_view


@dataclass
class RewardConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"sigma": "> 0", "k": ">= 0"}

    sigma: float = 0.04
    k: float = 1.0
    use_hint: bool = True
    weights: dict = field(default_factory=lambda: dict(R.DEFAULT_WEIGHTS))
    # weights x the policy period (0.02 s) per step, the legged_gym convention that the locomotion
    # task follows too; off: table 3's weights per step as they stand
    dt_scale: bool = True

    def __post_init__(self):
        unknown = set(self.weights) - set(R.REWARD_TERMS)
        if unknown:
            raise KeyError(f"unknown reward term(s) {sorted(unknown)} in task.reward.weights; "
                           f"known: {sorted(R.REWARD_TERMS)}")
        if self.sigma <= 0:
            raise ValueError(f"task.reward.sigma must be positive, got {self.sigma}")


@dataclass
class SpawnConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"ahead": "ordered > 0", "aside": "ordered [-inf, inf]", "release_prob": "[0, 1]",
              "near_xy_noise": ">= 0", "near_yaw_noise": ">= 0"}

    ahead: tuple[float, float] = (1.0, 3.0)
    aside: tuple[float, float] = (-1.0, 1.0)
    release_prob: float = 0.4
    # near-optimal starts: EE on the hint -> optimal segment, plus this much xy noise / yaw noise
    near_xy_noise: float = 0.1
    near_yaw_noise: float = 0.3


@dataclass
class CameraRandomization:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"pos": ">= 0", "rot_deg": ">= 0"}

    enabled: bool = True
    pos: tuple[float, float, float] = (0.02, 0.005, 0.02)       # +- m, x y z
    rot_deg: tuple[float, float, float] = (0.5, 2.0, 0.5)       # +- deg, roll pitch yaw


@dataclass
class ObsNoiseConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"lin_vel": ">= 0", "ang_vel": ">= 0", "gravity": ">= 0"}

    enabled: bool = True
    lin_vel: float = 0.1
    ang_vel: float = 0.1
    gravity: float = 0.1


@dataclass
class LocoManipConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"num_envs": ">= 1", "episode_s": "> 0", "success_hold_s": "> 0", "action_clip": "> 0",
              "action_bound_scale": ">= 1", "min_gravity_z": "[-1, 1]", "controller_obs_size": ">= 1"}

    num_envs: int = 4096
    device: str = "cuda"
    episode_s: float = 6.0
    success_hold_s: float = 1.0
    # How the episode ends once success has been held for success_hold_s: "truncate" (default)
    # bootstraps the return from the final state's value, as a time limit, so that the goal is an
    # absorbing state that keeps earning r_opt; "terminate" gives it value zero, which makes
    # completing the hold worth less than hovering in and out of the success bounds for the rest
    # of the episode (a policy learns to do exactly that: r_opt is earned, the hold never completed).
    success_end: str = "truncate"
    # The first episode of each world ends after a random number of steps (uniform in
    # [1, episode length]), so that the worlds do not all time out in one burst every episode
    # length (which would swing the curriculum's running success rate). Neither the statistics
    # nor the curriculum count an episode that ends within the first episode length of steps:
    # the first episodes, and the second ones short enough to end that early, which are mostly
    # successes (counting them lifts the running success of a resumed run from 0.49 to 0.87 in
    # its first 20 iterations). Off for evaluation.
    stagger_start: bool = True
    action_clip: tuple[float, float, float, float] = (0.5, 0.5, 0.5, math.pi / 6)
    action_bound_scale: float = 1.5
    base: str = "go2"               # go2 (simulated, default) | ideal (unit tests only)
    controller: str = "default"     # a controller file; "default": the shipped one (controller.default_controller_path)
    # checkpoint: siglona controller files only (weights-only load); torchscript: TorchScript
    # modules too, whose code runs while they load (trusted files only; controller.load_controller)
    controller_format: str = "checkpoint"
    controller_obs_size: int | None = None  # input width of a TorchScript controller
    min_gravity_z: float = -0.5
    # The env's parts in the form of the speed plan (siglona.speed; make_siglona_env sets them):
    # the task step after the physics, the reset's maths and the controller step through
    # torch.compile (the random draws and the physics stay eager, in the eager order), each
    # falling back to its eager form with one warning if its compiled form fails.
    compile: bool = False
    compile_reset: bool = False
    compile_controller: bool = False
    # MuJoCo's forward pass over every world after a reset (go2 base). Off: the reset's
    # observation reads only the Go2's qpos / qvel and the task's torch state, and the next step's
    # physics recomputes every derived quantity, so the rollout is the same (tests/test_controller.py)
    # for one forward pass less a step. Turn it on for observation terms that read MuJoCo's derived
    # quantities (xpos, site_xpos, contacts, sensors) of a reset world.
    reset_forward: bool = False
    # The reset's view of the object (its cloud in the camera frame and whether it is in view)
    # through one Warp kernel whose threads of the worlds not reset return at once
    # (siglona.envs.view.reset_view), not torch ops over every world: a sync-free reset runs every
    # step over every world, and only the worlds that ended keep it. The same values (up to the
    # rounding of another kernel); the rows of the worlds not reset are left unwritten, as a
    # partial reset does not keep them.
    masked_reset: bool = False
    # The step's view of the object (its cloud in the camera frame and the count of its visible
    # points) through the same Warp kernel over every world, one pass that writes the cloud and
    # counts; the SigmaPoint transform's step moments likewise (SigmaPointTransform(warp_step=True)).
    # The same values up to the rounding of another kernel.
    warp_perception: bool = False
    objects: ObjectSetConfig = field(default_factory=ObjectSetConfig)
    spawn: SpawnConfig = field(default_factory=SpawnConfig)
    geometry: TaskGeometryConfig = field(default_factory=TaskGeometryConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    asc: ASCConfig = field(default_factory=ASCConfig)
    camera_randomization: CameraRandomization = field(default_factory=CameraRandomization)
    obs_noise: ObsNoiseConfig = field(default_factory=ObsNoiseConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    randomization: RandomizationConfig = field(
        default_factory=lambda: RandomizationConfig(friction=(0.2, 5.0), restitution=(0.0, 0.9)))

    def __post_init__(self):
        if self.num_envs <= 0:
            raise ValueError(f"num_envs must be positive, got {self.num_envs}")
        if any(c <= 0 for c in self.action_clip) or self.action_bound_scale < 1.0:
            raise ValueError("task.action_clip must be positive and task.action_bound_scale >= 1")
        if self.success_end not in ("truncate", "terminate"):
            raise ValueError(f"task.success_end must be truncate or terminate, got {self.success_end!r}")
        if self.base not in ("go2", "ideal"):
            raise ValueError(f"task.base must be go2 or ideal, got {self.base!r}")
        if self.controller_format not in ("checkpoint", "torchscript"):
            raise ValueError(f"task.controller_format must be checkpoint or torchscript, got {self.controller_format!r}")
        if self.reset_forward not in (True, False):
            raise ValueError(f"task.reset_forward must be true or false, got {self.reset_forward!r}")


def _finite(x: torch.Tensor) -> torch.Tensor:
    return torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


PROPRIO_SIZE = 3 + 3 + 3 + 4 + 3  # gravity, lin vel, ang vel, previous action, task one-hot
CRITIC_SIZE = PROPRIO_SIZE + 3 + 2 + 1 + 1 + 3 + 1
INIT_STATE_DIM = 8
MIN_VISIBLE = 10  # visible points for the target to count as in view (as SigmaPointTransform's default)  # object index, object x, y, yaw, up-axis, robot x, y, yaw


class LocoManipEnv(BatchedEnv):
    """Batched SigLoMa task as a TorchRL env.

    Keys written: ``"points_c"`` / ``"normals_c"`` [N, P, 3] (object surface in the camera frame,
    OpenCV axes), ``"T_world_cam"`` [N, 4, 4], ``"proprio"`` [N, 16] (projected gravity, base
    linear and angular velocity, previous action, task one-hot; noisy), ``"critic_obs"`` [N, 27]
    (noiseless proprio + privileged pose errors, 27), ``"task_type"`` [N] (0 short, 1 long,
    2 release); ``"reward"``, ``"done"``, ``"terminated"`` (a fall; also success with
    ``success_end="terminate"``), ``"truncated"`` (time limit, and success by default), ``"success"``.
    Action ``"action"`` [N, 4] = [v_x, v_y, w_z, pitch], bounded at ``action_bound_scale`` times the
    clip of paper table 6; the env clips it and r_limit penalises the excess.
    """

    # the statistics of pop_stats that a one-line progress summary shows
    summary_keys = ("success_rate", "uniform/success_rate", "episode_length_s", "fall_rate")


    def __init__(self, cfg: LocoManipConfig, seed: int = 0, controller=None):
        self.cfg = cfg
        cfg.sim.nworld = cfg.num_envs
        cfg.sim.device = cfg.device
        super().__init__(device=cfg.device, batch_size=torch.Size([cfg.num_envs]))
        n, dev = cfg.num_envs, torch.device(cfg.device)
        if cfg.base == "go2":
            if controller is None:
                from .controller import load_controller

                controller = load_controller(cfg.controller, device=dev, obs_size=cfg.controller_obs_size,
                                             controller_format=cfg.controller_format)
            self.base = ControlledGo2(cfg.robot, cfg.sim, cfg.randomization, controller, cfg.min_gravity_z,
                                      reset_forward=cfg.reset_forward)
            self.dt = self.base.dt
        else:
            self.dt = cfg.robot.timestep * cfg.sim.decimation
            self.base = IdealTracker(n, dev, dt=self.dt)
        self.max_steps = int(round(cfg.episode_s / self.dt))
        self.hold_steps = max(1, int(round(cfg.success_hold_s / self.dt)))
        self.bank = ObjectBank(cfg.objects, dev)
        self.asc = ActiveSamplingCurriculum(cfg.asc, INIT_STATE_DIM, dev)
        scale = self.dt if cfg.reward.dt_scale else 1.0
        self.reward_weights = {k: float(v) * scale for k, v in cfg.reward.weights.items() if float(v) != 0.0}
        self.term_names = list(self.reward_weights)
        self._after_physics = (CompiledOrEager(self._after_physics_eager, "speed=auto", "task step")
                               if cfg.compile else self._after_physics_eager)
        if cfg.compile_controller and hasattr(self.base, "compile_controller"):
            self.base.compile_controller()
        if cfg.compile_reset:
            if hasattr(self.base, "compile_reset"):  # the simulated base: state, model fields, controller history
                self.base.compile_reset()
            for name, fn, what in (("_place_camera", self._place_camera_eager, "camera placement"),
                                   ("_reset_task", self._reset_task_eager, "task reset"),
                                   ("_reset_observe", self._reset_observe_eager, "reset observation"),
                                   ("_reset_view", self._view_eager, "reset view"),
                                   ("_reset_pose", self._object_in_camera, "reset object pose")):
                setattr(self, name, CompiledOrEager(fn, "speed=auto", what))

        cam = cfg.robot.camera
        self.cam_rot_b = torch.tensor(cam_rotation_base_cv(cam.pitch_deg), dtype=torch.float32, device=dev)
        self.cam_pos_b = torch.tensor(cam.pos, dtype=torch.float32, device=dev)
        self.intrinsics = (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
        self.clip = torch.tensor(cfg.action_clip, dtype=torch.float32, device=dev)
        self.gripper_b = torch.tensor(cfg.robot.gripper_center, dtype=torch.float32, device=dev)
        self.gripper_b = self.gripper_b.expand(n, 3)
        cr, nc = cfg.camera_randomization, cfg.obs_noise
        self.cam_pos_noise = torch.tensor(cr.pos, dtype=torch.float32, device=dev)
        self.cam_rot_noise = torch.deg2rad(torch.tensor(cr.rot_deg, dtype=torch.float32, device=dev))
        self.obs_noise_scale = torch.tensor([nc.gravity] * 3 + [nc.lin_vel] * 3 + [nc.ang_vel] * 3 + [0.0] * 7,
                                            dtype=torch.float32, device=dev)

        z = lambda *s, **k: torch.zeros(*s, device=dev, **k)  # noqa: E731
        self.obj_idx = z(n, dtype=torch.long)
        self._all_worlds = torch.ones(n, dtype=torch.uint8, device=dev)  # the step's mask of warp_perception
        self.obj_pos = z(n, 3)
        self.obj_rot = torch.eye(3, device=dev).expand(n, 3, 3).clone()
        self.obj_extents = z(n, 3)
        self.task = z(n, dtype=torch.long)
        self.p_opt, self.p_hint, self.u = z(n, 3), z(n, 3), z(n, 3)
        self.yaw_opt, self.pitch_opt = z(n), z(n)
        self.T_base_cam = make_transform(self.cam_rot_b, self.cam_pos_b).expand(n, 4, 4).clone()
        self.last_action = z(n, 4)
        self.hold = z(n, dtype=torch.long)
        self.step_count = z(n, dtype=torch.long)
        # Per-world step limit of the current episode, and whether the world's first (staggered)
        # episode is over, after which every episode runs the full limit (LocoManipConfig.stagger_start).
        self.ep_limit = torch.full((n,), self.max_steps, dtype=torch.long, device=dev)
        self.past_first = torch.ones(n, dtype=torch.bool, device=dev)
        self.init_state = z(n, INIT_STATE_DIM)
        self.init_mode = z(n, dtype=torch.long)
        self.ep_terms = z(n, len(self.term_names))
        self.fixed_objects: torch.Tensor | None = None
        self._stats = self._zero_stats()
        self._make_specs()
        self.set_seed(seed)
        # env steps since the env was built: an episode counts in the statistics and the curriculum
        # only if it ends after step count_after
        self.steps_taken = torch.zeros((), dtype=torch.long, device=dev)
        self.count_after = 0
        if cfg.stagger_start:
            self.ep_limit = torch.randint(1, self.max_steps + 1, (n,), device=dev, generator=self.gen)
            self.past_first.fill_(False)
            self.count_after = self.max_steps

    # -- specs ---------------------------------------------------------------------------------
    def _make_specs(self):
        n, dev, p = self.cfg.num_envs, self.device, self.bank.num_points
        bound = self.clip * self.cfg.action_bound_scale
        self.observation_spec = Composite(
            points_c=Unbounded((n, p, 3), device=dev),
            normals_c=Unbounded((n, p, 3), device=dev),
            T_world_cam=Unbounded((n, 4, 4), device=dev),
            proprio=Unbounded((n, PROPRIO_SIZE), device=dev),
            critic_obs=Unbounded((n, CRITIC_SIZE), device=dev),
            task_type=Categorical(3, (n,), dtype=torch.long, device=dev),
            success=Categorical(2, (n, 1), dtype=torch.bool, device=dev),
            shape=(n,), device=dev,
        )
        self.action_spec = Bounded(-bound.expand(n, 4), bound.expand(n, 4), (n, 4), device=dev)
        self.reward_spec = Unbounded((n, 1), device=dev)
        self.done_spec = self._make_done_spec(n)

    def _rand(self, *shape):
        return torch.rand(*shape, device=self.device, generator=self.gen)

    def _randn(self, *shape):
        return torch.randn(*shape, device=self.device, generator=self.gen)

    # -- episode initialisation ----------------------------------------------------------------
    def _reset_draws(self) -> dict[str, torch.Tensor]:
        """The uniform draws of a reset before the robot's: init mode (when the curriculum is on),
        then the uniform start (release, object, x, y, yaw, up axis), the replayed failure and the
        near-optimal robot pose. All [N] but ``near_xy`` [N, 2]."""
        n = self.cfg.num_envs
        names = (["mode"] if self.asc.cfg.enabled else []) + ["release", "object", "x", "y", "yaw", "up", "replay",
                                                             "near_t", "near_yaw"]
        d = {k: self._rand(n) for k in names}
        d["near_xy"] = self._rand(n, 2)
        return d

    def _uniform_state(self, d: dict, fixed_objects: torch.Tensor | None) -> torch.Tensor:
        """Uniform initial state: robot at the origin facing +x, object 1-3 m ahead, +-1 m aside."""
        n, sp = self.cfg.num_envs, self.cfg.spawn
        obj = self.bank.sample_from(d["release"] < sp.release_prob, d["object"])
        if fixed_objects is not None:  # evaluation: one object per env, chosen by the caller
            obj = fixed_objects
        x = sp.ahead[0] + (sp.ahead[1] - sp.ahead[0]) * d["x"]
        y = sp.aside[0] + (sp.aside[1] - sp.aside[0]) * d["y"]
        yaw = (2 * d["yaw"] - 1) * math.pi
        up = self.bank.up_axis_from(obj, d["up"])
        zero = torch.zeros(n, device=self.device)
        return torch.stack([obj.float(), x, y, yaw, up.float(), zero, zero, zero], -1)

    def _apply_object(self, state: torch.Tensor, mask: torch.Tensor) -> None:
        """Place the objects of ``state`` and compute the task targets (for the envs in ``mask``)."""
        obj = state[:, 0].long()
        rot = self.bank.resting_rotation(obj, state[:, 4].long(), state[:, 3])
        ext = self.bank.extents[obj]
        pos = torch.stack([state[:, 1], state[:, 2], self.bank.resting_height(obj, rot)], -1)
        ttype = self.bank.task_type(obj, self.cfg.geometry.aperture, rot)
        # The approach of tau_short / tau_release looks from the uniform start (the origin).
        tgt = optimal_pose(pos, rot, ext, ttype, torch.zeros_like(pos[:, :2]), self.cfg.geometry)
        m1, m2 = mask.unsqueeze(-1), mask.view(-1, 1, 1)
        self.obj_idx.copy_(torch.where(mask, obj, self.obj_idx))
        self.obj_pos.copy_(torch.where(m1, pos, self.obj_pos))
        self.obj_rot.copy_(torch.where(m2, rot, self.obj_rot))
        self.obj_extents.copy_(torch.where(m1, ext, self.obj_extents))
        self.task.copy_(torch.where(mask, ttype, self.task))
        self.p_opt.copy_(torch.where(m1, tgt.p_opt, self.p_opt))
        self.p_hint.copy_(torch.where(m1, tgt.p_hint, self.p_hint))
        self.u.copy_(torch.where(m1, tgt.u, self.u))
        self.yaw_opt.copy_(torch.where(mask, tgt.yaw, self.yaw_opt))
        self.pitch_opt.copy_(torch.where(mask, tgt.pitch, self.pitch_opt))

    def _near_robot_pose(self, d: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """A robot pose whose EE lies near the hint -> optimal segment, facing the approach."""
        sp = self.cfg.spawn
        t = d["near_t"].unsqueeze(-1)
        ee = self.p_hint + t * (self.p_opt - self.p_hint)
        yaw = self.yaw_opt + sp.near_yaw_noise * (2 * d["near_yaw"] - 1)
        fwd = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
        xy = ee[:, :2] - self.gripper_b[:, 0:1] * fwd + sp.near_xy_noise * (2 * d["near_xy"] - 1)
        return xy, yaw

    def _reset_task_eager(self, mask: torch.Tensor, d: dict, fixed_objects: torch.Tensor | None):
        """Everything of a reset before the robot's, from the draws ``d`` of ``_reset_draws``: the
        initial state by the curriculum's mode (uniform, replayed failure, near-optimal robot pose),
        the objects and task targets, and the episode counters of the worlds in ``mask``. Returns
        the robot's start ``(xy, yaw)``. Compiled as ``self._reset_task`` when
        ``compile_reset`` is on."""
        n = self.cfg.num_envs
        mode = self.asc.modes_from(d.get("mode"), n)
        state = self._uniform_state(d, fixed_objects)
        state = torch.where((mode == INIT_REPLAY).unsqueeze(-1), self.asc.replay_from(d["replay"]), state)
        self._apply_object(state, mask)
        xy, yaw = state[:, 5:7], state[:, 7]
        near_xy, near_yaw = self._near_robot_pose(d)
        near = mode == INIT_NEAR
        xy = torch.where(near.unsqueeze(-1), near_xy, xy)
        yaw = torch.where(near, near_yaw, yaw)
        state = torch.cat([state[:, :5], xy, yaw.unsqueeze(-1)], -1)
        self.init_state.copy_(torch.where(mask.unsqueeze(-1), state, self.init_state))
        self.init_mode.copy_(torch.where(mask, mode, self.init_mode))
        m1 = mask.unsqueeze(-1)
        self.last_action.masked_fill_(m1, 0.0)
        self.ep_terms.masked_fill_(m1, 0.0)
        self.hold.masked_fill_(mask, 0)
        self.step_count.masked_fill_(mask, 0)
        self.ep_limit.masked_fill_(mask & self.past_first, self.max_steps)
        return xy, yaw

    _reset_task = _reset_task_eager

    def _randomize_camera(self, mask: torch.Tensor):
        cr, n = self.cfg.camera_randomization, self.cfg.num_envs
        if not cr.enabled:
            return
        u_pos, u_rot = self._rand(n, 3), self._rand(n, 3)
        self._place_camera(u_pos, u_rot, mask)

    def _place_camera_eager(self, u_pos: torch.Tensor, u_rot: torch.Tensor, mask: torch.Tensor) -> None:
        """The camera mount of the worlds in ``mask`` from uniform draws in [0, 1) (compiled as
        ``self._place_camera`` when ``compile_reset`` is on)."""
        dpos = self.cam_pos_noise * (2 * u_pos - 1)
        drot = self.cam_rot_noise * (2 * u_rot - 1)
        # Perturbation in the base frame: R = Rz(yaw) Ry(pitch) Rx(roll) applied to the nominal mount.
        q = quat_from_euler_zyx(drot[:, 2], drot[:, 1], drot[:, 0])
        rot = quat_to_mat(q) @ self.cam_rot_b
        T = make_transform(rot, self.cam_pos_b + dpos)
        self.T_base_cam.copy_(torch.where(mask.view(-1, 1, 1), T, self.T_base_cam))

    _place_camera = _place_camera_eager

    # -- observations --------------------------------------------------------------------------
    def camera_pose(self) -> torch.Tensor:
        T_wb = make_transform(quat_to_mat(self.base.base_quat), self.base.base_pos)
        return small_matmul(T_wb, self.T_base_cam)

    def _object_in_camera(self, T_wc: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(M [N, 3, 3], t [N, 3])`` with ``p_camera = M p_object + t`` (``self._reset_pose``,
        compiled with ``compile_reset``)."""
        T_wc = self.camera_pose() if T_wc is None else T_wc
        R_cw, t_wc = T_wc[:, :3, :3].transpose(-1, -2), T_wc[:, :3, 3]
        M = small_matmul(R_cw, self.obj_rot)
        t = rotate_vectors(R_cw, (self.obj_pos - t_wc).unsqueeze(-2)).squeeze(-2)
        return M, t

    _reset_pose = _object_in_camera

    def _clouds(self, T_wc: torch.Tensor):
        """The object's surface points and normals in the camera frame (non-finite values as 0)."""
        M, t = self._object_in_camera(T_wc)
        pts = self.bank.points[self.obj_idx]
        nrm = self.bank.normals[self.obj_idx]
        # elementwise (rotate_vectors), not a batched GEMM with an inner size of 3
        points_c = rotate_vectors(M, pts) + t.unsqueeze(1)
        normals_c = rotate_vectors(M, nrm)
        return _finite(points_c), _finite(normals_c)

    def _view_eager(self):
        """``(points_c, normals_c, visible count)`` of the reset's observation: the object's cloud
        in the camera frame and the count of its visible points (``self._reset_view``, compiled
        with ``compile_reset``)."""
        points_c, normals_c = self._clouds(self.camera_pose())
        return points_c, normals_c, self._visible_count(points_c, normals_c)

    _reset_view = _view_eager

    def _masked_view(self, mask: torch.Tensor):
        """The view of the worlds of ``mask`` only (Warp kernel): the reset's under
        ``masked_reset``, the step's (every world, a uint8 mask) under ``warp_perception``."""
        M, t = self._reset_pose()
        return reset_view(mask, M, t, self.obj_idx, self.bank.points, self.bank.normals,
                          PinholeIntrinsics(*self.intrinsics))

    def _visible_count(self, points_c, normals_c) -> torch.Tensor:
        """Points the camera sees (back-face test and image bounds, as SigmaPointTransform)."""
        from ..transforms import visibility_weights

        return visibility_weights(points_c, normals_c, self.intrinsics)[0].sum(-1)

    def _state(self, view: tuple | None = None):
        """The task's state after the physics; ``view``: ``(points_c, normals_c, visible count)``
        computed on its own (``_view_eager``, ``_masked_view``), in place of the step's."""
        b = self.base
        quat = b.base_quat
        yaw, pitch, roll = euler_zyx(quat)
        ee = b.base_pos + quat_rotate(quat, self.gripper_b)
        tgt = Targets(self.p_opt, self.p_hint, self.yaw_opt, self.pitch_opt, self.u)
        err = pose_errors(ee, yaw, pitch, roll, tgt)
        e_pos, e_rot = weighted_errors(err, self.cfg.geometry)
        T_wc = self.camera_pose()
        if view is None:
            points_c, normals_c = self._clouds(T_wc)
            visible = self._visible_count(points_c, normals_c) >= MIN_VISIBLE
        else:
            points_c, normals_c, count = view
            visible = count >= MIN_VISIBLE
        return {
            "ee": ee, "err": err, "e_pos": e_pos, "e_rot": e_rot, "T_wc": T_wc,
            "points_c": points_c, "normals_c": normals_c,
            "d_path": path_distance(ee, tgt), "gravity_b": b.projected_gravity,
            "lin_vel_b": b.lin_vel_b, "ang_vel_b": b.ang_vel_b,
            "success": is_success(err, self.cfg.geometry),
            "visible": visible,
        }

    def _task_onehot(self) -> torch.Tensor:
        # not F.one_hot: its eager range check reads the device on the host every step
        return (self.task.unsqueeze(-1) == torch.arange(3, device=self.task.device)).float()

    def _reset_observe_eager(self, noise: torch.Tensor | None, view: tuple) -> dict:
        """The observation of the state after a reset, with the reset's ``view`` (``_view_eager``;
        ``self._reset_observe``, compiled when ``compile_reset`` is on)."""
        return self._observe(self._state(view), noise)

    _reset_observe = _reset_observe_eager

    def _observe(self, s, noise: torch.Tensor | None = None) -> dict:
        n = self.cfg.num_envs
        onehot = self._task_onehot()
        clean = torch.cat([s["gravity_b"], s["lin_vel_b"], s["ang_vel_b"], self.last_action, onehot], -1)
        noisy = clean
        nc = self.cfg.obs_noise
        if nc.enabled:
            noisy = clean + self.obs_noise_scale * (self._randn(n, PROPRIO_SIZE) if noise is None else noise)
        err = s["err"]
        visible = s["visible"].float().unsqueeze(-1)
        critic = torch.cat([
            clean, err["dp"], err["dyaw"].unsqueeze(-1), err["dpitch"].unsqueeze(-1),
            s["d_path"].unsqueeze(-1), (self.hold.float() / self.hold_steps).unsqueeze(-1),
            self.obj_extents, visible,
        ], -1)
        return {  # the clouds are finite already (_clouds)
            "points_c": s["points_c"], "normals_c": s["normals_c"], "T_world_cam": _finite(s["T_wc"]),
            "proprio": _finite(noisy), "critic_obs": _finite(critic), "task_type": self.task.clone(),
        }

    # -- reset / step --------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n, dev = self.cfg.num_envs, self.device
        mask = self._reset_mask(tensordict)
        xy, yaw = self._reset_task(mask, self._reset_draws(), self.fixed_objects)
        self.base.reset(mask, self.gen, xy, yaw)
        self._randomize_camera(mask)
        # drawn here (the eager observation drew it last, after the draw-free state)
        noise = self._randn(n, PROPRIO_SIZE) if self.cfg.obs_noise.enabled else None
        view = self._masked_view(mask) if self.cfg.masked_reset else self._reset_view()
        obs = self._reset_observe(noise, view)
        false = torch.zeros(n, 1, dtype=torch.bool, device=dev)
        return TensorDict({**obs, "success": false.clone(), "done": false,
                           "terminated": false.clone(), "truncated": false.clone()},
                          batch_size=self.batch_size, device=dev)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        clipped = torch.maximum(torch.minimum(action, self.clip), -self.clip)
        self.base.apply_commands(clipped)
        # drawn here, in the order of the eager code: a compiled function cannot take a Generator
        noise = self._randn(self.cfg.num_envs, PROPRIO_SIZE) if self.cfg.obs_noise.enabled else None
        view = self._masked_view(self._all_worlds) if self.cfg.warp_perception else None
        out = self._after_physics(action, clipped, noise, view)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _after_physics_eager(self, action: torch.Tensor, clipped: torch.Tensor, noise: torch.Tensor | None,
                             view: tuple | None = None) -> dict:
        """Everything of a step after the physics, on tensors only (``compile`` compiles it);
        ``view``: the step's view from the Warp kernel (``warp_perception``)."""
        self.step_count += 1
        self.steps_taken += 1
        s = self._state(view)
        self.hold.copy_(torch.where(s["success"], self.hold + 1, torch.zeros_like(self.hold)))
        succeeded = self.hold >= self.hold_steps
        fell, diverged = self.base.fell_and_diverged()
        self._stats["overflow"] += world_sum(self.base.overflowed().float())
        self._stats["world_steps"] += self.cfg.num_envs
        if self.cfg.success_end == "terminate":
            terminated = succeeded | fell
        else:
            terminated = fell
        truncated = ((self.step_count >= self.ep_limit) | succeeded) & ~terminated
        s.update(action=action, action_clipped=clipped, last_action=self.last_action,
                 v_base=s["lin_vel_b"][:, 0:2],
                 out_of_fov=~s["visible"])
        terms = torch.stack([R.REWARD_TERMS[k](s, self.cfg.reward) * w
                             for k, w in self.reward_weights.items()], -1)
        # a world whose physics diverged this step ends as a fall with no reward: its state (an
        # angular velocity of 1e5 rad/s, say) would give a return of -1e11, whose advantage and
        # value error would dominate the whole batch's update
        terms = torch.where(diverged.unsqueeze(-1), 0.0, torch.nan_to_num(terms, nan=0.0, posinf=0.0, neginf=0.0))
        self.ep_terms += terms
        self.last_action.copy_(action)
        done = terminated | truncated
        failed = fell | (truncated & ~succeeded & is_failure(s["err"], self.cfg.geometry))  # judged at timeout
        # the staggered first episodes all end by step max_steps = count_after
        counted = done & (self.steps_taken > self.count_after)
        self.asc.record(counted, succeeded, failed, self.init_state)
        self._record(counted, succeeded, failed)
        self.past_first |= done
        obs = self._observe(s, noise)
        return {
            **obs, "reward": terms.sum(-1, keepdim=True), "success": succeeded.unsqueeze(-1),
            "done": done.unsqueeze(-1), "terminated": terminated.unsqueeze(-1),
            "truncated": truncated.unsqueeze(-1),
        }

    # -- statistics and curriculum state -------------------------------------------------------
    def _zero_stats(self):
        z = lambda *s: torch.zeros(*s, device=self.device)  # noqa: E731
        # per task type; "uniform_*": the episodes that began from a uniform start (not fed near
        # the goal, not a replayed failure), the training-time counterpart of table 1's trials
        return {"episodes": z(3), "success": z(3), "failure": z(3), "length": z(()),
                "terms": z(len(self.term_names)), "uniform_episodes": z(3), "uniform_success": z(3),
                # world-steps, and those whose physics dropped contacts or constraint rows
                "world_steps": z(()), "overflow": z(())}

    def _record(self, done, succeeded, failed):
        d = done.float()
        onehot = self._task_onehot() * d.unsqueeze(-1)
        self._stats["episodes"] += world_sum(onehot)
        self._stats["success"] += world_sum(onehot * succeeded.float().unsqueeze(-1))
        self._stats["failure"] += world_sum(onehot * failed.float().unsqueeze(-1))
        self._stats["length"] += world_sum(self.step_count.float() * d)
        self._stats["terms"] += world_sum(self.ep_terms * d.unsqueeze(-1))
        uniform = onehot * (self.init_mode == INIT_UNIFORM).float().unsqueeze(-1)
        self._stats["uniform_episodes"] += world_sum(uniform)
        self._stats["uniform_success"] += world_sum(uniform * succeeded.float().unsqueeze(-1))

    def pop_stats(self) -> dict[str, float]:
        """Means over the episodes finished since the last call (one host sync)."""
        p_near, p_fail = self.asc.probabilities()
        s = {k: v.clone() for k, v in self._stats.items()}
        for v in self._stats.values():  # in place: the compiled step holds these tensors
            v.zero_()
        s["p_near"], s["p_fail"], s["rho"] = p_near, p_fail, self.asc.rho
        s["running_success"] = self.asc.success_rate
        s = {k: v.tolist() for k, v in s.items()}
        total = sum(s["episodes"])
        out = {"episodes": total, "asc/p_near": s["p_near"], "asc/p_fail": s["p_fail"], "asc/rho": s["rho"],
               "asc/running_success": s["running_success"]}
        if s["world_steps"] > 0:
            out["physics_overflow_rate"] = s["overflow"] / s["world_steps"]
        if total > 0:  # the means of no episode are left out, not logged as 0
            out["episode_length_s"] = s["length"] / total * self.dt
            out["success_rate"] = sum(s["success"]) / total
        for i, name in enumerate(TASK_NAMES):
            if s["episodes"][i] > 0:
                out[f"success_rate/{name}"] = s["success"][i] / s["episodes"][i]
                out[f"failure_rate/{name}"] = s["failure"][i] / s["episodes"][i]
        n_uniform = sum(s["uniform_episodes"])
        out["uniform/episodes"] = n_uniform
        if n_uniform > 0:
            out["uniform/success_rate"] = sum(s["uniform_success"]) / n_uniform
        for i, name in enumerate(TASK_NAMES):
            if s["uniform_episodes"][i] > 0:
                out[f"uniform/success_rate/{name}"] = s["uniform_success"][i] / s["uniform_episodes"][i]
        if total > 0:
            for name, v in zip(self.term_names, s["terms"]):
                out[f"reward/{name}"] = v / total
        return out

    def sync_distributed(self):
        """Average the curriculum's running success rate over ranks (each rank keeps its own
        failure-replay store)."""
        import torch.distributed as dist

        rate = self.asc.success_rate.clone()
        dist.all_reduce(rate)
        self.asc.success_rate.copy_(rate / dist.get_world_size())

    def extra_state(self) -> dict:
        return {"asc": self.asc.state_dict()}

    def load_extra_state(self, state: dict):
        if "asc" in state:
            self.asc.load_state_dict(state["asc"])

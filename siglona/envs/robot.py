"""The Go2 of siglona, built from the MuJoCo Menagerie model with ``mujoco.MjSpec``.

The physics is the menagerie's ``go2_mjx`` model. On top of it this module adds

* a floor plane (and a light, for rendering),
* the base-mounted two-finger gripper of the facts sheet (centre at (0.41, 0, -0.07) m in the
  base frame, aperture 0.12 m) as non-colliding geometry with mass, and a site at its centre,
* the ego-centric camera (0.305, 0.017, 0.128) m in the base frame, pitched 33 degrees down,
  with the 320 x 180 intrinsics of the facts sheet,
* position actuators in *joint order* (FL, FR, RL, RR x hip, thigh, calf) with kp 30, kd 0.75 and
  the model's torque limits (the menagerie orders its actuators FR, FL, RR, RL),
* collision filtering: robot geoms touch the floor and nothing else.

Visual meshes are dropped for training (they cost load time, not physics) and kept for
rendering (``visual=True``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

JOINT_NAMES = tuple(
    f"{leg}_{part}_joint" for leg in ("FL", "FR", "RL", "RR") for part in ("hip", "thigh", "calf")
)
FOOT_GEOMS = ("FL", "FR", "RL", "RR")
THIGH_BODIES = ("FL_thigh", "FR_thigh", "RL_thigh", "RR_thigh")
CALF_BODIES = ("FL_calf", "FR_calf", "RL_calf", "RR_calf")


@dataclass
class CameraConfig:
    """Ego-centric camera: pose in the base frame and pinhole intrinsics (facts sheet)."""
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"pitch_deg": "[-90, 90]", "width": ">= 1", "height": ">= 1", "fx": "> 0", "fy": "> 0"}


    pos: tuple[float, float, float] = (0.305, 0.017, 0.128)
    pitch_deg: float = 33.0
    width: int = 320
    height: int = 180
    fx: float = 227.38
    fy: float = 227.25
    cx: float = 162.88
    cy: float = 92.34


@dataclass
class RobotConfig:
    """What :func:`build_go2_spec` adds to the menagerie model."""
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"timestep": "> 0", "kp": "> 0", "kd": ">= 0", "start_height": "> 0", "gripper_aperture": "> 0",
              "gripper_mass": ">= 0", "floor_friction": ">= 0"}


    entry: str = "go2_mjx"
    timestep: float = 0.005
    kp: float = 30.0
    kd: float = 0.75
    default_joint_pos: tuple[float, ...] = (
        0.1, 0.8, -1.5,   # FL
        -0.1, 0.8, -1.5,  # FR
        0.1, 1.0, -1.5,   # RL
        -0.1, 1.0, -1.5,  # RR
    )
    start_height: float = 0.42
    gripper: bool = True
    gripper_center: tuple[float, float, float] = (0.41, 0.0, -0.07)
    gripper_aperture: float = 0.12
    gripper_mass: float = 0.3
    camera: CameraConfig = field(default_factory=CameraConfig)
    visual: bool = False
    floor_friction: float = 1.0

    def __post_init__(self):
        if isinstance(self.camera, dict):
            self.camera = CameraConfig(**self.camera)
        if len(self.default_joint_pos) != 12:
            raise ValueError(
                f"robot.default_joint_pos must hold 12 values, got {len(self.default_joint_pos)}"
            )
        for name in ("timestep", "kp", "start_height", "gripper_aperture"):
            if getattr(self, name) <= 0:
                raise ValueError(f"robot.{name} must be positive, got {getattr(self, name)}")
        if self.kd < 0:
            raise ValueError(f"robot.kd must be non-negative, got {self.kd}")


def cam_rotation_base_cv(pitch_deg: float) -> np.ndarray:
    """Rotation base <- camera (OpenCV axes: x right, y down, z forward) for a camera that looks
    along the base x axis pitched ``pitch_deg`` degrees down."""
    p = math.radians(pitch_deg)
    z_c = np.array([math.cos(p), 0.0, -math.sin(p)])
    x_c = np.array([0.0, -1.0, 0.0])
    y_c = np.cross(z_c, x_c)
    return np.stack([x_c, y_c, z_c], axis=1)


def _mat_to_quat(mat: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(mat, dtype=np.float64).reshape(9))
    return quat


def menagerie_go2_spec(entry: str = "go2_mjx") -> mujoco.MjSpec:
    """The Go2 from ``mujoco_menagerie`` (downloaded on first use; ``MENAGERIE_ROOT`` overrides)."""
    import mujoco_menagerie

    return mujoco_menagerie.get("unitree_go2").spec(entry)


def build_go2_spec(cfg: RobotConfig | None = None) -> mujoco.MjSpec:
    """The siglona Go2 as an editable spec (see the module docstring)."""
    cfg = cfg or RobotConfig()
    spec = menagerie_go2_spec(cfg.entry)
    spec.option.timestep = cfg.timestep

    # Actuator torque limits of the model, looked up by joint before the actuators are replaced.
    limits = {}
    for act in list(spec.actuators):
        limits[act.target] = (np.array(act.forcerange).copy(), np.array(act.ctrlrange).copy())
    for act in list(spec.actuators):
        spec.delete(act)

    if not cfg.visual:
        for geom in list(spec.geoms):
            if geom.type == mujoco.mjtGeom.mjGEOM_MESH and geom.contype == 0 and geom.conaffinity == 0:
                spec.delete(geom)
        for mesh in list(spec.meshes):
            spec.delete(mesh)

    # Robot geoms collide with the floor only: contype 0 / conaffinity 1 on the robot, the
    # reverse on the floor, so (robot, robot) pairs never pass the filter.
    for geom in spec.geoms:
        if geom.contype or geom.conaffinity:
            geom.contype, geom.conaffinity = 0, 1

    world = spec.worldbody
    floor = world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05],
        contype=1, conaffinity=0, friction=[cfg.floor_friction, 0.005, 0.0001],
    )
    floor.rgba = [0.25, 0.3, 0.35, 1.0]
    world.add_light(pos=[0, 0, 3.0], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)

    base = spec.body("base")
    base.pos = [0.0, 0.0, cfg.start_height]

    for name in JOINT_NAMES:
        force, ctrl = limits[name]
        act = spec.add_actuator(name=name.replace("_joint", ""), target=name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=cfg.kp, kv=cfg.kd)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = force
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = ctrl

    if cfg.gripper:
        gc = np.array(cfg.gripper_center)
        grip = base.add_body(name="gripper", pos=gc.tolist())
        grip.mass = cfg.gripper_mass
        grip.inertia = [1e-4, 1e-4, 1e-4]
        grip.explicitinertial = True
        grey = [0.35, 0.35, 0.38, 1.0]
        # Mount from the front of the base to the palm, palm, and two fingers that open along y.
        mount_len = gc[0] - 0.30
        grip.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[mount_len / 2, 0.015, 0.01],
                      pos=[-0.04 - mount_len / 2, 0, 0.03], contype=0, conaffinity=0, rgba=grey,
                      mass=0)
        grip.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01, cfg.gripper_aperture / 2 + 0.01, 0.02],
                      pos=[-0.04, 0, 0.0], contype=0, conaffinity=0, rgba=grey, mass=0)
        for side in (1, -1):
            grip.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.04, 0.005, 0.015],
                          pos=[0.0, side * (cfg.gripper_aperture / 2 + 0.005), 0.0],
                          contype=0, conaffinity=0, rgba=grey, mass=0)
        base.add_site(name="gripper_center", pos=gc.tolist(), size=[0.01, 0.01, 0.01])

    cam = cfg.camera
    r_cv = cam_rotation_base_cv(cam.pitch_deg)
    # MuJoCo cameras look along -z with +y up: flip y and z of the OpenCV frame.
    r_mj = r_cv @ np.diag([1.0, -1.0, -1.0])
    camera = base.add_camera(name="ego", pos=list(cam.pos), quat=_mat_to_quat(r_mj).tolist())
    camera.resolution = [cam.width, cam.height]
    camera.focal_pixel = [cam.fx, cam.fy]
    # MuJoCo measures the principal-point offset with the opposite sign of OpenCV's (cx - W/2):
    # tests/test_render.py checks rendered pixels against the pinhole projection.
    camera.principal_pixel = [cam.width / 2.0 - cam.cx, cam.height / 2.0 - cam.cy]
    camera.sensor_size = [cam.width, cam.height]  # in pixels: 1 unit per pixel

    world.add_camera(name="third_person", mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM,
                     pos=[-1.2, -1.2, 0.9], xyaxes=[0.707, -0.707, 0, 0.3, 0.3, 0.9])

    home = spec.add_key(name="stand")
    qpos = np.zeros(7 + 12)
    qpos[2] = cfg.start_height
    qpos[3] = 1.0
    qpos[7:] = cfg.default_joint_pos
    home.qpos = qpos.tolist()
    home.ctrl = list(cfg.default_joint_pos)
    # The menagerie's own keyframe has the actuators of the old order: drop it.
    for key in list(spec.keys):
        if key.name != "stand":
            spec.delete(key)
    return spec


def build_go2_model(cfg: RobotConfig | None = None) -> mujoco.MjModel:
    """Compile :func:`build_go2_spec`."""
    return build_go2_spec(cfg).compile()

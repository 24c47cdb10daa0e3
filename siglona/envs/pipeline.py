"""The SigLoMa training / evaluation pipeline: the loco-manipulation env under the perception
transforms chosen by the ``perception`` config group.

``sim50`` (training): SigmaPointTransform -> SigmaPointNoise -> BlindSpotDrift -> HistoryStack.
``kf5hz``: SigmaPointTransform -> SigmaPointNoise -> LowRateMeasurement (5 Hz, 200 ms) ->
KFUpsample -> HistoryStack. ``raw5hz`` (No KF): the same measurements held until the next one.
The raw clouds are dropped from the rollout (``ExcludeTransform``): they are 2 x P x 3 floats per
step and nothing downstream needs them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torchrl.envs import Compose, ExcludeTransform, TransformedEnv

from siglona.config import ConfigError, from_dict, to_container
from siglona.envs.batched import SyncFreeReset
from siglona.speed import EAGER, SpeedPlan, plan_for


@dataclass
class SigmaConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"alpha_range": "ordered > 0", "min_visible": ">= 1"}

    alpha_range: tuple[float, float] = (1.0, 1.5)
    min_visible: int = 10


@dataclass
class NoiseConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"scale_std": ">= 0", "rot_std": ">= 0", "max_delay_s": ">= 0", "drop_prob": "[0, 1)",
              "refresh_steps": "ordered >= 1"}

    enabled: bool = True
    scale_std: float = 0.1
    rot_std: float = 0.1
    noise_per: str = "frame"
    max_delay_s: float = 0.05
    drop_prob: float = 0.05
    refresh_steps: tuple[int, int] = (1, 2)


@dataclass
class BlindSpotConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"sigma": ">= 0", "d_max": ">= 0"}

    enabled: bool = True
    sigma: float = 0.01
    d_max: float = 0.10


@dataclass
class MeasurementConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"period": ">= 1", "latency": ">= 0"}

    period: int = 10   # steps between detections (5 Hz at 50 Hz control)
    latency: int = 10  # steps of detector latency (200 ms)
    random_phase: bool = True


@dataclass
class HistoryConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"short_len": ">= 1", "long_len": ">= 1", "long_stride": ">= 1"}

    short_len: int = 5
    long_len: int = 10
    long_stride: int = 10
    pad: str = "zero"


@dataclass
class PerceptionConfig:
    mode: str = "sim50"
    sigma: SigmaConfig = field(default_factory=SigmaConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    blind_spot: BlindSpotConfig = field(default_factory=BlindSpotConfig)
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)
    history: HistoryConfig = field(default_factory=HistoryConfig)

    def __post_init__(self):
        if self.mode not in ("sim50", "kf5hz", "raw5hz"):
            raise ValueError(f"perception.mode must be sim50, kf5hz or raw5hz, got {self.mode!r}")


def perception_transforms(pcfg: PerceptionConfig, camera, dt: float, seed: int = 0,
                          speed: SpeedPlan = EAGER) -> list:
    """The transform chain of ``pcfg`` for a camera config (intrinsics) and control period, in
    the form that ``speed`` asks for: compiled steps (``compile_perception``), the Sigma Points'
    partial reset of the reset rows only (``masked_reset``) and their step's moments in one Warp
    kernel (``warp_perception``)."""
    from siglona.transforms import (BlindSpotDrift, HistoryStack, KFUpsample, LowRateMeasurement,
                             PinholeIntrinsics, SigmaPointNoise, SigmaPointTransform)

    compiled = speed.compile_perception
    K = PinholeIntrinsics(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)
    ts = [SigmaPointTransform(intrinsics=K, alpha_range=tuple(pcfg.sigma.alpha_range),
                              min_visible=pcfg.sigma.min_visible, seed=seed, compile=compiled,
                              masked_reset=speed.masked_reset, warp_step=speed.warp_perception)]
    nc = pcfg.noise
    if nc.enabled:
        ts.append(SigmaPointNoise(scale_std=nc.scale_std, rot_std=nc.rot_std, noise_per=nc.noise_per,
                                  max_delay_s=nc.max_delay_s, dt=dt, drop_prob=nc.drop_prob,
                                  refresh_steps=tuple(nc.refresh_steps), seed=seed + 1, compile=compiled))
    if pcfg.mode == "sim50":
        bc = pcfg.blind_spot
        ts.append(BlindSpotDrift(sigma=bc.sigma, d_max=bc.d_max, enabled=bc.enabled, seed=seed + 2,
                                 compile=compiled))
    else:
        mc = pcfg.measurement
        ts.append(LowRateMeasurement(period=mc.period, latency=mc.latency, hold=pcfg.mode == "raw5hz",
                                     random_phase=mc.random_phase, seed=seed + 3))
        if pcfg.mode == "kf5hz":
            ts.append(KFUpsample(dt=dt, max_delay=mc.latency, intrinsics=K))
        else:
            ts.append(_held_measurement_as_sigma())
    hc = pcfg.history
    ts.append(HistoryStack(short_len=hc.short_len, long_len=hc.long_len, long_stride=hc.long_stride,
                           pad=hc.pad, compile=compiled))
    ts.append(ExcludeTransform("points_c", "normals_c"))
    return ts


def _held_measurement_as_sigma():
    """raw5hz: the held measurement is what the policy sees (renamed onto ``sigma_points``)."""
    from torchrl.envs import RenameTransform

    return RenameTransform(in_keys=["sigma_meas"], out_keys=["sigma_points"], create_copy=True)


# the env's speed parts, which the speed plan sets: never from a task config
SPEED_KEYS = ("compile", "compile_mode", "compile_reset", "compile_controller", "masked_reset", "warp_perception")
ENV_KEYS = ("num_envs", "sim")


def _task_kwargs(cfg, device: str, speed: SpeedPlan) -> dict:
    """The task section of ``cfg`` with the env's sizes and the speed plan's env-side parts."""
    unknown = sorted(set(cfg.env) - set(ENV_KEYS))
    if unknown:
        raise ConfigError(f"unknown key(s) {', '.join('env.' + k for k in unknown)}; env accepts: {', '.join(ENV_KEYS)}")
    num_envs = cfg.env.num_envs
    if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs <= 0:
        raise ConfigError(f"env.num_envs must be a positive integer, got {num_envs!r}")
    task = dict(to_container(cfg.task))
    task.pop("name", None)
    chosen = sorted(k for k in SPEED_KEYS if k in task)
    if chosen:
        raise ConfigError(f"task.{chosen[0]} is not a config key: the speed key (auto | eager) decides what "
                          "runs compiled or as Warp kernels")
    sim = dict(to_container(cfg.env.sim))
    sim["graph"] = speed.physics_graph
    return {**task, "num_envs": num_envs, "device": device, "robot": to_container(cfg.robot),
            "sim": sim}


def make_siglona_env(cfg, device: str, controller=None, speed: SpeedPlan | None = None):
    """LocoManipEnv (from ``cfg.task``, ``cfg.robot``, ``cfg.env``) under the perception chain of
    ``cfg.perception``, in the form of ``speed`` (default: the plan of the config's ``speed`` key)."""
    from siglona.envs.loco_manip import LocoManipConfig, LocoManipEnv

    speed = plan_for(cfg, device) if speed is None else speed
    kwargs = _task_kwargs(cfg, device, speed)
    kwargs.update(compile=speed.compile_task, compile_reset=speed.compile_reset,
                  compile_controller=speed.compile_controller, masked_reset=speed.masked_reset,
                  warp_perception=speed.warp_perception)
    lcfg = from_dict(LocoManipConfig, kwargs, "task")
    pcfg = from_dict(PerceptionConfig, cfg.perception, "perception")  # every config error before the env is built
    base = LocoManipEnv(lcfg, seed=int(cfg.seed), controller=controller)
    ts = perception_transforms(pcfg, lcfg.robot.camera, base.dt, seed=int(cfg.seed), speed=speed)
    env = SyncFreeTransformedEnv(base, Compose(*ts))
    # each seeded transform's seed relative to the env's, so that env.set_seed(s) gives the draws
    # of an env built with seed s
    env.transform_seed_offsets = tuple((t, t.seed - int(cfg.seed)) for t in ts if hasattr(t, "set_seed"))
    env.sync_free_reset = speed.sync_free_reset
    env.compile_reset_merge = speed.compile_reset  # the merge of a partial reset, compiled with the rest of it
    return env


class SyncFreeTransformedEnv(SyncFreeReset, TransformedEnv):
    """A ``TransformedEnv`` whose partial resets read nothing on the host when ``sync_free_reset``
    is set (see ``SyncFreeReset``). siglona's transforms reset only the worlds of the mask.

    ``set_seed`` seeds the transforms listed in ``transform_seed_offsets`` (``(transform,
    offset)`` pairs) as well as the base env: TorchRL's ``TransformedEnv.set_seed`` seeds the base
    env only, and siglona's transforms draw their noise from generators of their own."""

    transform_seed_offsets: tuple = ()

    def set_seed(self, seed: int | None = None, static_seed: bool = False):
        out = super().set_seed(seed, static_seed=static_seed)
        if seed is not None:
            for t, offset in self.transform_seed_offsets:
                t.set_seed(int(seed) + offset)
        return out


def make_env(cfg, device: str, speed: SpeedPlan | None = None):
    """The (transformed) TorchRL env that ``cfg.task`` names, in the form of ``speed`` (default:
    the plan of the config's ``speed`` key)."""
    name = str(cfg.task.name)
    speed = plan_for(cfg, device) if speed is None else speed
    if name == "locomotion":
        from siglona.envs.locomotion import LocomotionConfig, LocomotionEnv

        lcfg = from_dict(LocomotionConfig, _task_kwargs(cfg, device, speed), "task")
        env = LocomotionEnv(lcfg, seed=int(cfg.seed))
        env.sync_free_reset = speed.sync_free_reset
        return env
    if name == "siglona":
        return make_siglona_env(cfg, device, speed=speed)
    raise ConfigError(f"task.name={name!r} is unknown; choose locomotion or siglona")

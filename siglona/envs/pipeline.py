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

import torch

from torchrl.envs import Compose, ExcludeTransform, TransformedEnv

from siglona.config import ConfigError, from_dict, to_container
from siglona.envs.batched import SyncFreeReset


@dataclass
class SigmaConfig:
    alpha_range: tuple[float, float] = (1.0, 1.5)
    min_visible: int = 10
    # torch.compile the Sigma Point computation (SigmaPointTransform(compile=)); None: on for CUDA
    # (+6-15 % for env + transforms on an H100), off on the CPU
    compile: bool | None = None

    def __post_init__(self):
        if self.compile not in (None, True, False):
            raise ValueError(f"perception.sigma.compile must be true, false or null, got {self.compile!r}")


@dataclass
class NoiseConfig:
    enabled: bool = True
    scale_std: float = 0.1
    rot_std: float = 0.1
    noise_per: str = "frame"
    max_delay_s: float = 0.05
    drop_prob: float = 0.05
    refresh_steps: tuple[int, int] = (1, 2)
    compile: bool = False  # SigmaPointNoise(compile=): its step through torch.compile (opt-in, not yet timed on a GPU)


@dataclass
class BlindSpotConfig:
    enabled: bool = True
    sigma: float = 0.01
    d_max: float = 0.10
    compile: bool = False  # BlindSpotDrift(compile=): its step through torch.compile (opt-in, not yet timed on a GPU)


@dataclass
class MeasurementConfig:
    period: int = 10   # steps between detections (5 Hz at 50 Hz control)
    latency: int = 10  # steps of detector latency (200 ms)
    random_phase: bool = True


@dataclass
class HistoryConfig:
    short_len: int = 5
    long_len: int = 10
    long_stride: int = 10
    pad: str = "zero"
    compile: bool = False  # HistoryStack(compile=): its step and reset through torch.compile (opt-in, not yet timed on a GPU)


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


def perception_transforms(pcfg: PerceptionConfig, camera, dt: float, seed: int = 0, device=None,
                          masked_reset: bool = False, warp_step: bool = False) -> list:
    """The transform chain of ``pcfg`` for a camera config (intrinsics) and control period, for
    an env on ``device`` (which decides ``sigma.compile: null``); ``masked_reset``: the Sigma
    Points' partial reset of the reset rows only (``env.masked_reset``); ``warp_step``: their
    step's moments in one Warp kernel (``env.warp_perception``)."""
    from siglona.transforms import (BlindSpotDrift, HistoryStack, KFUpsample, LowRateMeasurement,
                             PinholeIntrinsics, SigmaPointNoise, SigmaPointTransform)

    compile_sigma = pcfg.sigma.compile
    if compile_sigma is None:
        compile_sigma = device is not None and torch.device(device).type == "cuda"
    K = PinholeIntrinsics(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)
    ts = [SigmaPointTransform(intrinsics=K, alpha_range=tuple(pcfg.sigma.alpha_range),
                              min_visible=pcfg.sigma.min_visible, seed=seed, compile=compile_sigma,
                              masked_reset=masked_reset, warp_step=warp_step)]
    nc = pcfg.noise
    if nc.enabled:
        ts.append(SigmaPointNoise(scale_std=nc.scale_std, rot_std=nc.rot_std, noise_per=nc.noise_per,
                                  max_delay_s=nc.max_delay_s, dt=dt, drop_prob=nc.drop_prob,
                                  refresh_steps=tuple(nc.refresh_steps), seed=seed + 1, compile=bool(nc.compile)))
    if pcfg.mode == "sim50":
        bc = pcfg.blind_spot
        ts.append(BlindSpotDrift(sigma=bc.sigma, d_max=bc.d_max, enabled=bc.enabled, seed=seed + 2,
                                 compile=bool(bc.compile)))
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
                           pad=hc.pad, compile=bool(hc.compile)))
    ts.append(ExcludeTransform("points_c", "normals_c"))
    return ts


def _held_measurement_as_sigma():
    """raw5hz: the held measurement is what the policy sees (renamed onto ``sigma_points``)."""
    from torchrl.envs import RenameTransform

    return RenameTransform(in_keys=["sigma_meas"], out_keys=["sigma_points"], create_copy=True)


def make_siglona_env(cfg, device: str, controller=None):
    """LocoManipEnv (from ``cfg.task``, ``cfg.robot``, ``cfg.env``) under the perception chain of
    ``cfg.perception``."""
    from siglona.envs.loco_manip import LocoManipConfig, LocoManipEnv

    task = dict(to_container(cfg.task))
    task.pop("name", None)
    common = {"num_envs": int(cfg.env.num_envs), "device": device, "masked_reset": cfg.env.get("masked_reset", False),
              "warp_perception": cfg.env.get("warp_perception", False),
              "robot": to_container(cfg.robot), "sim": to_container(cfg.env.sim)}
    lcfg = from_dict(LocoManipConfig, {**task, **common}, "task")
    base = LocoManipEnv(lcfg, seed=int(cfg.seed), controller=controller)
    pcfg = from_dict(PerceptionConfig, cfg.perception, "perception")
    ts = perception_transforms(pcfg, lcfg.robot.camera, base.dt, seed=int(cfg.seed), device=device,
                               masked_reset=lcfg.masked_reset, warp_step=lcfg.warp_perception)
    env = SyncFreeTransformedEnv(base, Compose(*ts))
    env.sync_free_reset = sync_free_reset(cfg)
    env.compile_reset_merge = lcfg.compile_reset  # the merge of a partial reset, compiled with the rest of it
    return env


class SyncFreeTransformedEnv(SyncFreeReset, TransformedEnv):
    """A ``TransformedEnv`` whose partial resets read nothing on the host when ``sync_free_reset``
    is set (``env.sync_free_reset``; see ``SyncFreeReset``). siglona's transforms reset only the
    worlds of the mask."""


def sync_free_reset(cfg) -> bool:
    """``env.sync_free_reset`` of a config (false where a config predates it)."""
    value = cfg.env.get("sync_free_reset", False)
    if value not in (True, False):
        raise ValueError(f"env.sync_free_reset must be true or false, got {value!r}")
    return bool(value)


def make_env(cfg, device: str):
    """The (transformed) TorchRL env that ``cfg.task`` names."""
    task = dict(to_container(cfg.task))
    name = task.pop("name")
    common = {
        "num_envs": int(cfg.env.num_envs),
        "device": device,
        "robot": to_container(cfg.robot),
        "sim": to_container(cfg.env.sim),
    }
    if name == "locomotion":
        from siglona.envs.locomotion import LocomotionConfig, LocomotionEnv
        
        lcfg = from_dict(LocomotionConfig, {**task, **common}, "task")
        env = LocomotionEnv(lcfg, seed=int(cfg.seed))
        env.sync_free_reset = sync_free_reset(cfg)
        return env
    if name == "siglona":
        return make_siglona_env(cfg, device)
    raise ConfigError(f"task.name={name!r} is unknown; choose locomotion or siglona")

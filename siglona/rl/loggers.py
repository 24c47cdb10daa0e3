"""The run's loggers behind one object, as the trainer sees them: TorchRL's CSV logger (scalars,
plus videos as mp4 files) and a wandb run.

Every iteration's metrics reach wandb in one ``run.log`` call (:meth:`MultiLogger.log_metrics`;
``log_scalar`` calls of one step are gathered into one row as well). ``WANDB_MODE`` in the
environment decides wandb's mode wherever it is set; ``logger.wandb_mode`` applies otherwise.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

WANDB_MODES = ("offline", "online", "disabled")
# what wandb itself accepts in WANDB_MODE (dryrun / run: its older names of offline / online)
WANDB_ENV_MODES = WANDB_MODES + ("dryrun", "run", "shared")


@dataclass
class LoggerConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"video_every": ">= 0", "video_fps": ">= 1"}

    writers: list = field(default_factory=lambda: ["csv", "wandb"])
    project: str = "siglona"
    # wandb's mode where WANDB_MODE is unset; null: pass none (wandb's own default, online).
    # WANDB_MODE in the environment always wins over this key.
    wandb_mode: str | None = "offline"
    group: str | None = None
    video_every: int = 0  # iterations between rollout videos; 0: never
    video_fps: int = 50  # frames per second of logged videos (50: the policy rate, real time)

    def __post_init__(self):
        unknown = set(self.writers) - {"csv", "wandb"}
        if unknown:
            raise ValueError(f"logger.writers: unknown writer(s) {sorted(unknown)}; use csv and/or wandb")
        if self.wandb_mode is not None and self.wandb_mode not in WANDB_MODES:
            raise ValueError(f"logger.wandb_mode must be offline, online, disabled or null, got {self.wandb_mode!r}")
        if self.video_fps <= 0:
            raise ValueError(f"logger.video_fps must be positive, got {self.video_fps}")


def wandb_mode(config_mode: str | None) -> tuple[str | None, str]:
    """``(mode to pass to wandb.init, mode in effect)``.

    ``WANDB_MODE`` in the environment wins: then no mode is passed (``wandb.init(mode=...)``
    would override the variable) and the variable is the mode in effect. Otherwise the
    config's mode is passed, and None (pass nothing) means wandb's default, online.
    """
    env = os.environ.get("WANDB_MODE")
    if env:
        if env not in WANDB_ENV_MODES:
            raise ValueError(f"WANDB_MODE={env!r} is not a wandb mode; use one of {', '.join(WANDB_ENV_MODES)}")
        return None, env
    if config_mode is not None and config_mode not in WANDB_MODES:
        raise ValueError(f"logger.wandb_mode must be offline, online, disabled or null, got {config_mode!r}")
    return config_mode, config_mode or "online"


def init_wandb_run(config_mode: str | None, init=None, **kwargs):
    """A wandb run (``init(**kwargs)``, ``init`` defaulting to ``wandb.init``) in the mode that
    :func:`wandb_mode` resolves, or None where that mode is ``disabled``."""
    passed, effective = wandb_mode(config_mode)
    if effective == "disabled":
        return None
    if init is None:
        import wandb

        init = wandb.init
    if passed is not None:
        kwargs["mode"] = passed
    return init(**kwargs)


def video_frames(video) -> np.ndarray:
    """A video as uint8 ``[T, C, H, W]`` (C 1 or 3), from a tensor or array of that layout or with
    a leading batch dimension of 1 (``[1, T, C, H, W]``, the layout wandb and TorchRL log)."""
    arr = video.detach().cpu().numpy() if hasattr(video, "detach") else np.asarray(video)
    if arr.ndim == 5 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 4 or arr.shape[1] not in (1, 3):
        raise ValueError(f"a video must be [T, C, H, W] or [1, T, C, H, W] with C 1 or 3, got shape {tuple(arr.shape)}")
    if arr.dtype != np.uint8:
        raise ValueError(f"a video must be uint8, got {arr.dtype}")
    return arr


class _CsvBackend:
    """Scalars into TorchRL's CSV files (``<run_dir>/csv/<exp_name>/scalars/<name>.csv``), videos
    as ``<run_dir>/videos/<name>_<step>.mp4``."""

    def __init__(self, exp_name: str, run_dir: Path):
        from torchrl.record.loggers import CSVLogger

        self.logger = CSVLogger(exp_name=exp_name, log_dir=str(run_dir / "csv"))
        self.video_dir = run_dir / "videos"
        self.video_counter: dict[str, int] = {}

    def log_metrics(self, metrics: dict, step):
        for k, v in metrics.items():
            self.logger.log_scalar(k, v, step=step)

    def log_video(self, name: str, frames: np.ndarray, step, fps: int) -> Path:
        from siglona.eval.render import write_mp4

        if step is None:
            step = self.video_counter.get(name, 0)
            self.video_counter[name] = step + 1
        path = self.video_dir / f"{re.sub(r'[^A-Za-z0-9_.-]+', '_', name)}_{step}.mp4"
        write_mp4(path, frames.transpose(0, 2, 3, 1), fps=fps)
        return path

    def log_hparams(self, config: dict):
        self.logger.log_hparams(config)

    def close(self):
        pass


class _WandbBackend:
    """One wandb run: a ``run.log`` call per row of metrics, videos as ``wandb.Video``."""

    def __init__(self, run):
        self.run = run

    def log_metrics(self, metrics: dict, step):
        self.run.log(dict(metrics), step=step)

    def log_video(self, name: str, frames: np.ndarray, step, fps: int):
        import wandb

        self.run.log({name: wandb.Video(frames, fps=fps, format="mp4")}, step=step)

    def log_hparams(self, config: dict):  # the run got the config at init
        pass

    def close(self):
        self.run.finish()


class MultiLogger:
    """Forwards metrics, hyper-parameters and videos to every configured backend.

    Args:
        cfg: the ``logger`` section.
        exp_name: the run's name (wandb's run name, the CSV folder).
        run_dir: where the CSV files, the videos and wandb's offline files go.
        config: the run's resolved config (wandb's run config, the CSV logger's hparams).
        wandb_init: what creates the wandb run (``wandb.init`` where None), called with
            ``wandb.init``'s keyword arguments.
    """

    def __init__(self, cfg: LoggerConfig, exp_name: str, run_dir: str | Path, config: dict | None = None,
                 wandb_init=None):
        self.cfg = cfg
        self.loggers: list = []
        self._pending: dict = {}
        self._pending_step = None
        run_dir = Path(run_dir)
        if "csv" in cfg.writers:
            self.loggers.append(_CsvBackend(exp_name, run_dir))
        if "wandb" in cfg.writers and wandb_mode(cfg.wandb_mode)[1] != "disabled":  # a bad mode raises here
            try:
                run_dir.mkdir(parents=True, exist_ok=True)
                run = init_wandb_run(cfg.wandb_mode, init=wandb_init, name=exp_name, dir=str(run_dir),
                                     project=cfg.project, group=cfg.group, config=config)
                self.loggers.append(_WandbBackend(run))
            except Exception as err:  # wandb missing or unable to start: keep training, say so once
                warnings.warn(f"wandb logging disabled: {err}")
        if config is not None:
            for lg in self.loggers:
                try:
                    lg.log_hparams(config)
                except Exception as err:  # pragma: no cover
                    warnings.warn(f"{type(lg).__name__} could not log the config: {err}")

    def log_metrics(self, metrics: dict, step: int | None = None):
        """Log every metric of ``metrics`` at ``step``: one row (one wandb ``log`` call)."""
        self.flush()
        for lg in self.loggers:
            lg.log_metrics(metrics, step)

    def log_scalar(self, name: str, value: float, step: int | None = None):
        """Log one scalar. Scalars of one step are gathered and go out as one row when a later
        step (or any other call, or :meth:`flush` / :meth:`close`) comes; with ``step=None``
        each goes out at once."""
        if self._pending and step != self._pending_step:
            self.flush()
        if step is None:
            for lg in self.loggers:
                lg.log_metrics({name: value}, None)
            return
        self._pending[name] = value
        self._pending_step = step

    def flush(self):
        """Send the gathered ``log_scalar`` row, if any."""
        if self._pending:
            row, step = self._pending, self._pending_step
            self._pending, self._pending_step = {}, None
            for lg in self.loggers:
                lg.log_metrics(row, step)

    def log_video(self, name: str, video, step: int | None = None, fps: int | None = None):
        """Log a uint8 video ``[T, C, H, W]`` (or ``[1, T, C, H, W]``) at ``fps`` frames per second
        (``logger.video_fps`` where None): an mp4 file for the CSV backend, a ``wandb.Video``."""
        self.flush()
        frames = video_frames(video)
        fps = int(fps or self.cfg.video_fps)
        for lg in self.loggers:
            try:
                lg.log_video(name, frames, step, fps)
            except Exception as err:  # an encoder missing: the run goes on without this video
                warnings.warn(f"{type(lg).__name__} could not log video {name}: {err}")

    def close(self):
        self.flush()
        for lg in self.loggers:
            try:
                lg.close()
            except Exception as err:  # pragma: no cover
                warnings.warn(f"{type(lg).__name__} did not close cleanly: {err}")

"""TorchRL loggers (wandb, csv) behind one object, as the trainer sees them."""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class LoggerConfig:
    backends: list = field(default_factory=lambda: ["csv", "wandb"])
    project: str = "siglona"
    # offline unless the user turns it online (WANDB_MODE=online or logger.wandb_mode=online)
    wandb_mode: str = "offline"
    group: str | None = None
    video_every: int = 0  # iterations between rollout videos; 0: never

    def __post_init__(self):
        unknown = set(self.backends) - {"csv", "wandb"}
        if unknown:
            raise ValueError(f"logger.backends: unknown backend(s) {sorted(unknown)}; use csv and/or wandb")
        if self.wandb_mode not in ("offline", "online", "disabled"):
            raise ValueError(f"logger.wandb_mode must be offline, online or disabled, got {self.wandb_mode!r}")


class MultiLogger:
    """Forwards scalars, hyper-parameters and videos to every configured TorchRL logger."""

    def __init__(self, cfg: LoggerConfig, exp_name: str, run_dir: str | Path, config: dict | None = None):
        self.loggers = []
        run_dir = Path(run_dir)
        if "csv" in cfg.backends:
            from torchrl.record.loggers import CSVLogger

            self.loggers.append(CSVLogger(exp_name=exp_name, log_dir=str(run_dir / "csv")))
        if "wandb" in cfg.backends and cfg.wandb_mode != "disabled":
            try:
                from torchrl.record.loggers import WandbLogger

                mode = os.environ.get("WANDB_MODE", cfg.wandb_mode)
                self.loggers.append(WandbLogger(
                    exp_name=exp_name, offline=mode != "online", save_dir=str(run_dir),
                    project=cfg.project, group=cfg.group, config=config, log_env_packages=False,
                ))
            except Exception as err:  # wandb missing or unable to start: keep training, say so once
                warnings.warn(f"wandb logging disabled: {err}")
        if config is not None:
            for lg in self.loggers:
                if "wandb" not in type(lg).__name__.lower():  # wandb got the config at init
                    try:
                        lg.log_hparams(config)
                    except Exception as err:  # pragma: no cover
                        warnings.warn(f"{type(lg).__name__} could not log the config: {err}")

    def log_scalar(self, name: str, value: float, step: int | None = None):
        for lg in self.loggers:
            lg.log_scalar(name, value, step=step)

    def log_metrics(self, metrics: dict, step: int | None = None):
        for name, value in metrics.items():
            self.log_scalar(name, value, step=step)

    def log_video(self, name: str, video, step: int | None = None, fps: int = 25):
        for lg in self.loggers:
            try:
                lg.log_video(name, video, step=step)
            except Exception as err:  # pragma: no cover
                warnings.warn(f"{type(lg).__name__} could not log video {name}: {err}")

    def close(self):
        for lg in self.loggers:
            exp = getattr(lg, "experiment", None)
            if exp is not None and hasattr(exp, "finish"):
                try:
                    exp.finish()
                except Exception:  # pragma: no cover
                    pass

"""The low-level controller: saving the one ``train.py task=locomotion`` trains, and loading it
(or a TorchScript file, such as the SigLoMa authors') to drive the Go2 at 50 Hz.

A siglona controller file is a plain dict that loads with ``torch.load(weights_only=True)``:
``{"format": "siglona-controller/1", "policy": <policy config>, "actor": <state dict>,
"obs_size": int, "proprio": <ProprioConfig fields>, "action_scale": float, "commit": str, ...}``.
The observation layout is :class:`siglona.envs.go2.ProprioHistory`'s.
"""

from __future__ import annotations

import zipfile
from importlib import resources
from pathlib import Path

import torch

from ..config import to_container

FORMAT = "siglona-controller/1"
DEFAULT_CONTROLLER = "go2_controller.pt"


TRAINED_CONTROLLER = Path("outputs") / "controllers" / DEFAULT_CONTROLLER


def shipped_controller_path() -> Path:
    """The controller shipped in the package (``siglona/assets/go2_controller.pt``)."""
    return Path(str(resources.files("siglona").joinpath("assets", DEFAULT_CONTROLLER)))


def default_controller_path() -> Path:
    """The controller ``task.controller=default`` means: the one shipped in the package if there
    is one, else the last one ``python train.py task=locomotion`` wrote in this directory
    (``outputs/controllers/go2_controller.pt``)."""
    shipped = shipped_controller_path()
    return shipped if shipped.is_file() else Path.cwd() / TRAINED_CONTROLLER


def save_controller(path, parts, cfg, commit: str, iteration: int, frames: int):
    """Save the trained actor of a locomotion run as a controller file."""
    task = to_container(cfg.task)
    state = {
        "format": FORMAT,
        "policy": to_container(cfg.policy),
        "actor": {k: v.detach().cpu() for k, v in parts.actor.state_dict().items()},
        "obs_size": int(task["proprio"]["history"]) * 46,
        "proprio": task["proprio"],
        "action_scale": float(task["action_scale"]),
        "robot": to_container(cfg.robot),
        "commit": commit,
        "iteration": int(iteration),
        "frames": int(frames),
        "command": "python train.py task=locomotion",
    }
    from siglona.checkpoint import save_checkpoint

    save_checkpoint(path, state)


def _is_torchscript(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except zipfile.BadZipFile:
        return False
    return any(n.endswith("constants.pkl") for n in names) and any("/code/" in n for n in names)


class LowLevelController(torch.nn.Module):
    """A deterministic controller: ``forward(policy_obs [N, obs_size]) -> joint action [N, 12]``.

    Args:
        module: the network (an exported siglona actor or a TorchScript module).
        obs_size: its input width.
        meta: what the file says about its observation layout and origin.
    """

    def __init__(self, module: torch.nn.Module, obs_size: int, meta: dict):
        super().__init__()
        self.module = module
        self.obs_size = int(obs_size)
        self.meta = meta

    @torch.no_grad()
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.module(obs)

    @property
    def proprio(self) -> dict:
        return self.meta.get("proprio", {})


def load_controller(path: str | Path | None = None, device="cpu", obs_size: int | None = None) -> LowLevelController:
    """Load a siglona controller file or a TorchScript module (``obs_size`` must then be given
    unless the module's metadata says it)."""
    default = path in (None, "", "default")
    path = default_controller_path() if default else Path(path)
    if not path.is_file():
        hint = (f" (no controller is shipped in {shipped_controller_path()}: train one with "
                f"`python train.py task=locomotion`, or pass task.controller=PATH)") if default else ""
        raise FileNotFoundError(f"controller file {path} does not exist{hint}")
    if _is_torchscript(path):
        module = torch.jit.load(str(path), map_location=device)
        module.eval()
        if obs_size is None:
            raise ValueError(f"{path} is a TorchScript module: pass obs_size (its input width)")
        return LowLevelController(module, obs_size, {"format": "torchscript", "path": str(path)}).to(device)
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{path} is neither a TorchScript module nor a {FORMAT} file")
    from torchrl.data import Composite, Unbounded

    from ..modules import build_policy, export_actor

    n = int(state["obs_size"])
    obs_spec = Composite(policy_obs=Unbounded((1, n)), critic_obs=Unbounded((1, 1)), shape=(1,))
    parts = build_policy(state["policy"], Unbounded((1, 12)), observation_spec=obs_spec)
    parts.actor.load_state_dict(state["actor"])
    module = export_actor(parts.actor).to(device).eval()
    meta = {k: v for k, v in state.items() if k != "actor"}
    meta["path"] = str(path)
    return LowLevelController(module, n, meta).to(device)

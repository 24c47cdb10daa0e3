"""The low-level controller: saving the one ``train.py task=locomotion`` trains, promoting it, and
loading it (or, when asked for explicitly, a TorchScript module such as the SigLoMa authors') to
drive the Go2 at 50 Hz.

A siglona controller file is a plain dict that loads with ``torch.load(weights_only=True)``:
``{"format": "siglona-controller/1", "policy": <policy config>, "actor": <state dict>,
"obs_size": int, "proprio": <ProprioConfig fields>, "action_scale": float, "commit": str, ...}``.
The observation layout is :class:`siglona.envs.go2.ProprioHistory`'s.

A TorchScript file is code: ``torch.jit.load`` runs the methods stored in it (a class's
``__setstate__`` runs while the file loads). So it loads only under
``controller_format="torchscript"`` (``task.controller_format``), never by what the file contains.

``task.controller=default`` is the controller shipped in the package. A locomotion run writes
``RUN_DIR/controller.pt``; ``python -m siglona.envs.controller promote RUN_DIR/controller.pt
[--to PATH]`` checks it and copies it to ``PATH`` (default ``outputs/controllers/go2_controller.pt``),
which a run then uses with ``task.controller=PATH``.
"""

from __future__ import annotations

import argparse
import os
import shutil
from importlib import resources
from pathlib import Path

import torch

from ..checkpoint import CONTROLLER_FORMAT, CheckpointError, expect_kind, is_torchscript, load_checkpoint
from ..config import to_container

FORMAT = CONTROLLER_FORMAT
DEFAULT_CONTROLLER = "go2_controller.pt"
CONTROLLER_FORMATS = ("checkpoint", "torchscript")  # task.controller_format

# Where ``promote`` copies a trained controller by default (relative to the working directory).
TRAINED_CONTROLLER = Path("outputs") / "controllers" / DEFAULT_CONTROLLER


def shipped_controller_path() -> Path:
    """The controller shipped in the package (``siglona/assets/go2_controller.pt``)."""
    return Path(str(resources.files("siglona").joinpath("assets", DEFAULT_CONTROLLER)))


def default_controller_path() -> Path:
    """The controller ``task.controller=default`` means: the one shipped in the package, whatever
    the working directory holds (a trained controller is used only when named by its path)."""
    return shipped_controller_path()


def resolve_controller_path(path: str | Path | None) -> Path:
    """The file that ``task.controller=path`` names (None, "" and "default": the shipped one)."""
    return default_controller_path() if path in (None, "", "default") else Path(path)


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


_OPT_IN = ("task.controller_format=torchscript (python -m siglona.eval.tracking: --controller-format "
           "torchscript)")


def check_controller_format(controller_format: str) -> str:
    """``controller_format`` when it is one of :data:`CONTROLLER_FORMATS`, else a ValueError."""
    if controller_format not in CONTROLLER_FORMATS:
        raise ValueError(f"task.controller_format must be one of {', '.join(CONTROLLER_FORMATS)}, "
                         f"got {controller_format!r}")
    return controller_format


def load_controller(path: str | Path | None = None, device="cpu", obs_size: int | None = None,
                    controller_format: str = "checkpoint") -> LowLevelController:
    """Load the controller at ``path`` (None or "default": the shipped one).

    ``controller_format``: ``"checkpoint"`` (default) loads siglona controller files only, with
    ``torch.load(weights_only=True)``, and refuses a TorchScript file unread; ``"torchscript"``
    also loads TorchScript modules with ``torch.jit.load``, which runs code stored in the file,
    so it is for files from a trusted source, asked for by the caller's own config
    (``task.controller_format``), never by a config read from a checkpoint. A TorchScript
    module needs ``obs_size``, its input width.
    """
    check_controller_format(controller_format)
    default = path in (None, "", "default")
    path = resolve_controller_path(path)
    if not path.is_file():
        hint = (f" (no controller is shipped in {shipped_controller_path()}: train one with `python train.py "
                f"task=locomotion`, then pass task.controller=RUN_DIR/controller.pt, or promote it with "
                f"`python -m siglona.envs.controller promote RUN_DIR/controller.pt`)") if default else ""
        raise FileNotFoundError(f"controller file {path} does not exist{hint}")
    if is_torchscript(path):
        if controller_format != "torchscript":
            raise CheckpointError(
                f"{path} is a TorchScript module, which siglona loads only when asked: torch.jit.load runs "
                f"the code stored in the file while it loads. If you trust where the file came from, pass "
                f"{_OPT_IN}")
        if obs_size is None:
            raise ValueError(f"{path} is a TorchScript module: pass its input width (task.controller_obs_size; "
                             "tracking: --obs-size)")
        module = torch.jit.load(str(path), map_location=device)
        module.eval()
        return LowLevelController(module, obs_size, {"format": "torchscript", "path": str(path)}).to(device)
    state = expect_kind(load_checkpoint(path, map_location="cpu"), "controller", path)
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


def promote_controller(src: str | Path, to: str | Path | None = None) -> Path:
    """Check that ``src`` is a siglona controller file that loads and runs (a TorchScript file is
    refused), then copy it atomically to ``to`` (default :data:`TRAINED_CONTROLLER` in the working
    directory); returns the destination, which a run uses as ``task.controller=<destination>``."""
    src = Path(src)
    ctrl = load_controller(src)
    out = ctrl(torch.zeros(1, ctrl.obs_size))
    if out.shape != (1, 12) or not bool(torch.isfinite(out).all()):
        raise ValueError(f"{src}: on a zero observation the controller gives {out.tolist()}, "
                         "expected 12 finite joint actions")
    dest = Path(to) if to is not None else Path.cwd() / TRAINED_CONTROLLER
    if dest.resolve() == src.resolve():
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_suffix(dest.suffix + ".tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dest)
    return dest


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m siglona.envs.controller",
                                 description="Low-level controller files.")
    sub = ap.add_subparsers(dest="command", required=True)
    pr = sub.add_parser("promote", help="check a trained controller and copy it where runs can name it",
                        description="Check RUN_DIR/controller.pt of `python train.py task=locomotion` (it loads "
                                    "weights-only and gives 12 finite actions) and copy it to --to; a run then "
                                    "uses it with task.controller=<that path> (task.controller=default stays the "
                                    "shipped controller).")
    pr.add_argument("controller", help="the controller file, e.g. outputs/<date>/<time>_locomotion/controller.pt")
    pr.add_argument("--to", default=None, help=f"destination (default: {TRAINED_CONTROLLER})")
    args = ap.parse_args(argv)
    if args.command == "promote":
        try:
            dest = promote_controller(args.controller, args.to)
        except (FileNotFoundError, ValueError) as err:  # CheckpointError is a ValueError
            raise SystemExit(f"promote: {err}") from None
        meta = load_checkpoint(dest, map_location="cpu")
        print(f"{args.controller} -> {dest} (commit {meta.get('commit')}, iteration {meta.get('iteration')}, "
              f"{meta.get('frames')} frames)\nuse it with: task.controller={dest}")


if __name__ == "__main__":
    main()

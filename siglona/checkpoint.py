"""Checkpoint files: written atomically, read with ``torch.load(weights_only=True)``.

A checkpoint is a dict of tensors, numbers and strings; reading one never runs code from the file.
Two kinds are written:

* a policy checkpoint (``siglona.rl.ppo``, ``siglona.deploy.ship``): ``actor``, ``critic``,
  ``iteration``, ``frames``, ``lr``, ``meta`` (``meta["config"]``: the run's resolved config as
  JSON; ``meta["commit"]``), and while training also ``optimizer`` and ``extra`` (env state);
* a low-level controller file (``siglona.envs.controller``): ``format`` = :data:`CONTROLLER_FORMAT`,
  ``policy``, ``actor``, ``obs_size``, ...

Every failure to read a file, or a file of the wrong kind, raises :class:`CheckpointError`
naming the file and what was expected.
"""

from __future__ import annotations

import json
import os
import re
import zipfile
from pathlib import Path
from typing import Mapping, NamedTuple

import torch

CONTROLLER_FORMAT = "siglona-controller/1"
KNOWN_TASKS = ("siglona", "locomotion")  # task.name of the configs in conf/task/
KINDS = ("policy", "controller")

_EXPECTED = "a dict of tensors, numbers and strings written by torch.save"


class CheckpointError(ValueError):
    """A file that is not the siglona checkpoint the caller expects (the message names it)."""


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write ``state`` atomically: to a temporary file beside ``path``, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def zip_names(path: str | Path) -> list[str] | None:
    """The member names of the zip archive at ``path``, or None when it is not one."""
    try:
        with zipfile.ZipFile(path) as zf:
            return zf.namelist()
    except (zipfile.BadZipFile, OSError):
        return None


def is_torchscript(path: str | Path) -> bool:
    """Whether ``path`` is a TorchScript archive: a zip that stores code (``<name>/code/...``)
    or TorchScript constants (``<name>/constants.pkl``), which ``torch.jit.load`` runs or
    unpickles. Reads only the zip's directory."""
    names = zip_names(path) or []
    return any(n.endswith("constants.pkl") or "/code/" in n for n in names)


def _unpickler_detail(msg: str) -> str:
    """The reason in a weights-only unpickler error, without torch's advice around it."""
    found = re.search(r"WeightsUnpickler error:\s*(\S.*?)(?:\n\n|$)", msg, re.S)
    if found is None:
        found = re.search(r"^\s*(.*GLOBAL.*?)\s*$", msg, re.M)
    if found is None:
        return "refused by the weights-only unpickler"
    return " ".join(found.group(1).split()).split(". Please use")[0].rstrip(".")


def _why_unreadable(path: Path, err: Exception) -> str:
    """What a failed weights-only ``torch.load`` of ``path`` says about the file, in one phrase."""
    msg = str(err)
    if "Weights only load failed" in msg:
        detail = _unpickler_detail(msg)
        if "global" in detail.lower():  # a class or function that unpickling would call
            return f"it holds Python objects, refused unread since unpickling them can run code: {detail}"
        return f"not a torch.save file: the weights-only unpickler stops at: {detail}"
    if isinstance(err, EOFError):
        return "the file ends early: truncated or empty"
    names = zip_names(path)
    if "central directory" in msg or (isinstance(err, OSError) and names is None and _is_zip_start(path)):
        return "a damaged zip archive: truncated or corrupted"
    if names is not None:
        return f"a zip archive that torch.save did not write ({' '.join(msg.split())[:160]})"
    return f"not a torch.save file: {type(err).__name__}: {' '.join(msg.split())[:160]}"


def _is_zip_start(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(4) == b"PK\x03\x04"


def load_checkpoint(path: str | Path, map_location=None) -> dict:
    """The state dict saved at ``path`` (tensors and plain values only).

    Raises:
        FileNotFoundError: when ``path`` is not a file.
        CheckpointError: when the file is not a checkpoint: truncated, not written by
            ``torch.save``, a TorchScript archive, a pickle of objects other than tensors and
            plain values (refused unread: loading them would run code), or not a dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist" if not path.exists()
                                else f"checkpoint {path} is not a file")
    if is_torchscript(path):
        raise CheckpointError(
            f"{path} is not a siglona checkpoint (a TorchScript archive, which holds code; "
            f"expected {_EXPECTED})")
    with open(path, "rb"):  # an unreadable file (permissions) raises its own OSError here
        pass
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - UnpicklingError, EOFError, RuntimeError, KeyError, ...
        if "deserialize object on" in str(err):  # tensors saved on a device this machine lacks
            raise CheckpointError(f"{path}: {' '.join(str(err).split())}") from err
        raise CheckpointError(f"{path} is not a siglona checkpoint ({_why_unreadable(path, err)}; "
                              f"expected {_EXPECTED})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} is not a siglona checkpoint (it holds a {type(state).__name__}; "
                              f"expected {_EXPECTED})")
    return state


# -- what a checkpoint is ------------------------------------------------------------------------
class CheckpointInfo(NamedTuple):
    """What a policy checkpoint's stored config says it was trained as (None where absent)."""

    task: str | None      # task.name
    encoder: str | None   # policy.encoder
    run_name: str | None  # run_name (the experiment, e.g. enc_mlp)


def stored_config(state: Mapping) -> dict | None:
    """The resolved training config stored in a policy checkpoint (``meta["config"]``, JSON),
    or None when there is none or it is not a JSON object."""
    meta = state.get("meta") if isinstance(state, Mapping) else None
    text = meta.get("config") if isinstance(meta, Mapping) else None
    if not isinstance(text, str):
        return None
    try:
        config = json.loads(text)
    except json.JSONDecodeError:
        return None
    return config if isinstance(config, dict) else None


def checkpoint_kind(state: Mapping) -> str | None:
    """``"policy"`` (actor weights and a stored training config), ``"controller"`` (a low-level
    controller file) or None."""
    if not isinstance(state, Mapping):
        return None
    if state.get("format") == CONTROLLER_FORMAT:
        return "controller"
    if isinstance(state.get("actor"), Mapping) and stored_config(state) is not None:
        return "policy"
    return None


def checkpoint_info(state: Mapping) -> CheckpointInfo:
    """``(task name, policy encoder, run name)`` of a policy checkpoint, from its stored config."""
    config = stored_config(state) or {}

    def get(section, key):
        sec = config.get(section) if section else config
        value = sec.get(key) if isinstance(sec, Mapping) else None
        return None if value is None else str(value)

    return CheckpointInfo(get("task", "name"), get("policy", "encoder"), get(None, "run_name"))


def _describe(state: Mapping) -> str:
    kind = checkpoint_kind(state)
    if kind == "controller":
        return f"a low-level controller file ({CONTROLLER_FORMAT})"
    if kind == "policy":
        info = checkpoint_info(state)
        return f"a policy checkpoint of task {info.task} (run {info.run_name})"
    if isinstance(state, Mapping) and "actor" in state:
        return "a checkpoint without a stored training config (meta.config)"
    keys = sorted(map(str, state))[:8] if isinstance(state, Mapping) else []
    return f"a dict with keys {keys}" if keys else "an empty dict"


_WANTED = {
    "policy": "a policy checkpoint written by train.py (actor weights and meta.config)",
    "controller": (f"a low-level controller file ({CONTROLLER_FORMAT}: RUN_DIR/controller.pt of "
                   "`python train.py task=locomotion`)"),
}


def expect_kind(state: Mapping, kind: str, path: str | Path) -> Mapping:
    """``state`` (loaded from ``path``) when it is a checkpoint of ``kind`` (one of :data:`KINDS`);
    a policy must also be of a task in :data:`KNOWN_TASKS`. Raises CheckpointError otherwise."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    found = checkpoint_kind(state)
    if found != kind:
        raise CheckpointError(f"{path} is {_describe(state)}, expected {_WANTED[kind]}")
    if kind == "policy":
        task = checkpoint_info(state).task
        if task not in KNOWN_TASKS:
            raise CheckpointError(f"{path} is a policy checkpoint of an unknown task (task.name={task}); "
                                  f"siglona trains {' and '.join(KNOWN_TASKS)}")
    return state


def check_policy_checkpoint(state: Mapping, path: str | Path, task: str | None = None,
                            encoder: str | None = None, run_name: str | None = None) -> CheckpointInfo:
    """Check that ``state`` (loaded from ``path``) is a policy checkpoint trained for ``task``
    (``task.name``) with ``encoder`` (``policy.encoder``); None skips a check. ``run_name`` (the
    run's own name, for the message) is not compared. Returns the checkpoint's info.

    Raises:
        CheckpointError: naming what the checkpoint was trained as and what this run is.
    """
    expect_kind(state, "policy", path)
    info = checkpoint_info(state)
    wanted = {"task.name": task, "policy.encoder": encoder}
    have = {"task.name": info.task, "policy.encoder": info.encoder}
    differ = [k for k, v in wanted.items() if v is not None and str(v) != have[k]]
    if differ:
        mine = ", ".join(f"{k}={have[k]}" for k in differ)
        theirs = ", ".join(f"{k}={wanted[k]}" for k in differ)
        was = f"as {info.run_name} ({mine})" if info.run_name else f"with {mine}"
        this = f"this run is {run_name} ({theirs})" if run_name else f"this run has {theirs}"
        raise CheckpointError(f"{path} was trained {was}, {this}")
    return info


def load_policy_checkpoint(path: str | Path, map_location=None, task: str | None = None,
                           encoder: str | None = None, run_name: str | None = None) -> dict:
    """:func:`load_checkpoint` then :func:`check_policy_checkpoint`: the state of a policy
    checkpoint trained for ``task`` with ``encoder``."""
    state = load_checkpoint(path, map_location=map_location)
    check_policy_checkpoint(state, path, task=task, encoder=encoder, run_name=run_name)
    return state


__all__ = [
    "CONTROLLER_FORMAT", "CheckpointError", "CheckpointInfo", "KINDS", "KNOWN_TASKS", "check_policy_checkpoint",
    "checkpoint_info", "checkpoint_kind", "expect_kind", "is_torchscript", "load_checkpoint",
    "load_policy_checkpoint", "save_checkpoint", "stored_config", "zip_names",
]

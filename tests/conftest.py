"""Test setup: offline Go2 and scanned objects from ../shared, one torch thread (CI has 2 cores)."""

import os
from pathlib import Path

import pytest
import torch

_SHARED = Path(__file__).resolve().parents[1].parent / "shared"
if "MENAGERIE_ROOT" not in os.environ and (_SHARED / "menagerie").is_dir():
    os.environ["MENAGERIE_ROOT"] = str(_SHARED / "menagerie")
if "SIGLONA_OBJECTS" not in os.environ and (_SHARED / "objects").is_dir():
    os.environ["SIGLONA_OBJECTS"] = str(_SHARED / "objects")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MUJOCO_GL", "egl")  # before any test module imports mujoco
torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    if "MENAGERIE_ROOT" not in os.environ:
        skip = pytest.mark.skip(reason="MENAGERIE_ROOT is unset and ../shared/menagerie is absent")
        for item in items:
            if "needs_go2" in item.keywords:
                item.add_marker(skip)


def pytest_configure(config):
    config.addinivalue_line("markers", "needs_go2: uses the Go2 model from mujoco_menagerie")

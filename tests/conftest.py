"""Test setup: the Go2 model and scanned objects found offline, one torch thread (CI has 2 cores).

The Go2 tests (marker ``needs_go2``) run wherever the model is on disk: ``$MENAGERIE_ROOT``,
else ``../shared/menagerie`` (then set as ``MENAGERIE_ROOT``), else the cache of the
``mujoco_menagerie`` package (``$MENAGERIE_CACHE_DIR`` or its per-platform default). Finding it
downloads nothing; without it they are skipped with the places looked at.
"""

import os
from pathlib import Path

import pytest
import torch

_SHARED = Path(__file__).resolve().parents[1].parent / "shared"
GO2 = "unitree_go2"
GO2_ENTRY = "go2_mjx.xml"  # siglona.envs.robot.RobotConfig.entry's file


def _menagerie_cache() -> tuple[Path | None, str]:
    """The Go2 directory in mujoco_menagerie's cache when it is published there (no download:
    the package's own existence test, a sentinel file), and where that is."""
    try:
        import mujoco_menagerie
        from mujoco_menagerie import Cache
    except ImportError:
        return None, "the mujoco_menagerie package (not installed)"
    cache = Cache()  # MENAGERIE_CACHE_DIR or the default (MENAGERIE_ROOT is unset here)
    robot = mujoco_menagerie.get(GO2)
    where = cache.model_path(robot)
    found = cache.is_cached(robot) and (where / GO2_ENTRY).is_file()
    return (where if found else None), f"mujoco_menagerie's cache ({where})"


def locate_go2() -> tuple[str | None, str]:
    """``(how the model is found, None when it is not; where it was looked for)``, and sets
    ``MENAGERIE_ROOT`` to ``../shared/menagerie`` when the model is found there."""
    root = os.environ.get("MENAGERIE_ROOT")
    if root:  # mujoco_menagerie then reads only this directory
        found = (Path(root) / GO2 / GO2_ENTRY).is_file()
        return (f"MENAGERIE_ROOT={root}" if found else None), f"MENAGERIE_ROOT={root}/{GO2}/{GO2_ENTRY}"
    looked = ["$MENAGERIE_ROOT (unset)"]
    shared = _SHARED / "menagerie"
    if (shared / GO2 / GO2_ENTRY).is_file():
        os.environ["MENAGERIE_ROOT"] = str(shared)
        return f"MENAGERIE_ROOT={shared}", str(shared)
    looked.append(f"{shared}/{GO2}/{GO2_ENTRY}")
    cached, where = _menagerie_cache()
    looked.append(where)
    return (f"the mujoco_menagerie cache {cached}" if cached else None), ", ".join(looked)


GO2_FOUND, GO2_LOOKED = locate_go2()
if "SIGLONA_OBJECTS" not in os.environ and (_SHARED / "objects").is_dir():
    os.environ["SIGLONA_OBJECTS"] = str(_SHARED / "objects")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MUJOCO_GL", "egl")  # before any test module imports mujoco
torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    if GO2_FOUND is None:
        skip = pytest.mark.skip(reason=f"the Go2 model is not on this machine; looked in: {GO2_LOOKED}")
        for item in items:
            if "needs_go2" in item.keywords:
                item.add_marker(skip)


def pytest_configure(config):
    config.addinivalue_line("markers", "needs_go2: uses the Go2 model from mujoco_menagerie")

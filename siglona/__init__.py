"""siglona: SigLoMa quadruped loco-manipulation as a modular TorchRL stack."""

import os as _os

# Headless rendering by default (rollout videos); a user's MUJOCO_GL wins. It must be set before
# MuJoCo is first imported.
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

"""Simulation and tasks: the Go2 on MuJoCo Warp, command-tracking locomotion (trains the
low-level controller) and SigLoMa loco-manipulation."""

from .controller import LowLevelController, load_controller
from .loco_manip import LocoManipConfig, LocoManipEnv
from .locomotion import LocomotionConfig, LocomotionEnv
from .robot import RobotConfig, build_go2_model, build_go2_spec
from .sim import SimConfig, WarpSim

__all__ = [
    "LocoManipConfig", "LocoManipEnv", "LocomotionConfig", "LocomotionEnv", "LowLevelController",
    "RobotConfig", "SimConfig", "WarpSim", "build_go2_model", "build_go2_spec", "load_controller",
]

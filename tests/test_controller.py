"""The shipped low-level controller on Warp's CPU device, and controller-file handling."""

import pytest
import torch

from siglona.envs.controller import load_controller, shipped_controller_path
from siglona.envs.locomotion import CommandConfig, LocomotionConfig, LocomotionEnv

pytestmark = pytest.mark.needs_go2


def test_bad_controller_files_fail_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_controller(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    torch.save({"hello": 1}, bad)
    with pytest.raises(ValueError, match="bad.pt"):
        load_controller(bad)
    if not shipped_controller_path().is_file():
        import os

        cwd = os.getcwd()
        os.chdir(tmp_path)
        try:
            with pytest.raises(FileNotFoundError, match="task=locomotion"):
                load_controller("default")
        finally:
            os.chdir(cwd)


@pytest.mark.skipif(not shipped_controller_path().is_file(), reason="no controller shipped yet")
@torch.no_grad()
def test_shipped_controller_stands_and_walks_for_10_s():
    ctrl = load_controller(shipped_controller_path())
    cfg = LocomotionConfig(num_envs=4, device="cpu", episode_s=12.0, push_interval_s=1e9,
                           commands=CommandConfig(resample_s=(1e6, 1e6)))
    env = LocomotionEnv(cfg, seed=3)
    td = env.reset()
    env.commands.copy_(torch.tensor([[0.0, 0, 0, 0], [0.0, 0, 0, 0], [0.5, 0, 0, 0], [0.5, 0, 0, 0]]))
    start = env.robot.base_pos.clone()
    fell = torch.zeros(4, dtype=torch.bool)
    for _ in range(500):  # 10 s at 50 Hz
        td["commands"] = env.commands
        td["action"] = ctrl(td["policy_obs"])
        td = env._step(td)
        fell |= td["terminated"].squeeze(-1)
    assert not fell.any()
    moved = (env.robot.base_pos - start)[:, :2].norm(dim=-1)
    assert (moved[:2] < 0.5).all(), moved      # standing still on a zero command
    assert (moved[2:] > 0.5 * 10 * 0.5).all(), moved  # at least half the commanded 0.5 m/s
    assert (env.robot.base_pos[:, 2] > 0.2).all()

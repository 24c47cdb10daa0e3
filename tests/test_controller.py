"""The shipped low-level controller on Warp's CPU device, and controller-file handling."""

import pytest
import torch

from siglona.checkpoint import CheckpointError
from siglona.envs.controller import load_controller, shipped_controller_path
from siglona.envs.locomotion import CommandConfig, LocomotionConfig, LocomotionEnv

pytestmark = pytest.mark.needs_go2


def test_bad_controller_files_fail_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_controller(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    torch.save({"hello": 1}, bad)
    with pytest.raises(CheckpointError, match=r"bad.pt is a dict with keys \['hello'\], expected a low-level "):
        load_controller(bad)
    torch.save({"format": "siglona-controller/1", "actor": {"w": torch.randn(100, 100)}}, tmp_path / "full.pt")
    (tmp_path / "cut.pt").write_bytes((tmp_path / "full.pt").read_bytes()[:20000])
    with pytest.raises(CheckpointError, match="cut.pt is not a siglona checkpoint .*truncated"):
        load_controller(tmp_path / "cut.pt")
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
                           commands=CommandConfig(interval_s=(1e6, 1e6)))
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


@pytest.mark.skipif(not shipped_controller_path().is_file(), reason="no controller shipped yet")
@torch.no_grad()
def test_compiled_controlled_go2_reset_equals_eager():
    # ControlledGo2.compile_reset (the speed plan's compile_reset): the Go2's state and fields and the
    # controller's first history through torch.compile, from the same draws, equal the eager reset;
    # the worlds outside the mask keep their history. Then compile_controller's step.
    from siglona.config import CompiledOrEager
    from siglona.envs.bases import ControlledGo2
    from siglona.envs.go2 import RandomizationConfig
    from siglona.envs.robot import RobotConfig
    from siglona.envs.sim import SimConfig

    bases = [ControlledGo2(RobotConfig(), SimConfig(nworld=4, device="cpu"), RandomizationConfig(),
                           load_controller(shipped_controller_path())) for _ in range(2)]
    bases[1].compile_reset()
    bases[1].compile_controller()
    mask = torch.tensor([True, False, True, True])
    xy, yaw = torch.tensor([[0.5, 0.0], [0.0, 1.0], [-1.0, 0.2], [0.3, 0.3]]), torch.tensor([0.1, 0.5, -2.0, 3.0])
    for b in bases:
        b.reset(torch.ones(4, dtype=torch.bool), torch.Generator().manual_seed(0), xy, yaw)
        b.apply_commands(torch.tensor([[0.5, 0.0, 0.0, 0.0]]).expand(4, 4))
        b.proprio.buffer[1] += 7.0  # a history that the partial reset must leave alone
        b.reset(mask, torch.Generator().manual_seed(3), xy, yaw)
    eager, compiled = bases
    assert isinstance(compiled._refill, CompiledOrEager) and compiled._refill.compiled is not None
    assert compiled.go2._standing_state.compiled is not None
    assert isinstance(compiled._command, CompiledOrEager) and compiled._command.compiled is not None
    torch.testing.assert_close(compiled.proprio.buffer, eager.proprio.buffer)
    torch.testing.assert_close(compiled.go2.sim.qpos, eager.go2.sim.qpos)
    assert torch.equal(compiled.last_joint_action[mask], torch.zeros(3, 12))
    assert (eager.proprio.buffer[1] > 6.0).any()  # the world outside the mask kept its history
    frames = eager.proprio.buffer[mask]  # a reset world's history: its first frame, five times
    assert torch.equal(frames, frames[:, :1].expand_as(frames))
    for b in bases:  # the compiled controller step (the plan's compile_controller): same targets, same physics
        b.noise_gen = torch.Generator().manual_seed(4)
        for _ in range(3):
            b.apply_commands(torch.tensor([[0.3, 0.1, -0.2, 0.1]]).expand(4, 4))
    torch.testing.assert_close(compiled.go2.sim.ctrl, eager.go2.sim.ctrl)
    torch.testing.assert_close(compiled.last_joint_action, eager.last_joint_action)
    torch.testing.assert_close(compiled.go2.sim.qpos, eager.go2.sim.qpos)
    assert eager.last_joint_action.abs().sum() > 0


def test_siglona_reset_without_forward_pass_gives_the_same_rollout():
    # task.reset_forward=false (the SigLoMa default) skips MuJoCo's forward pass after a reset.
    # Through resets of the full pipeline (env and transforms, sync-free partial resets), every
    # key of every step is the same bit for bit as with the pass, and so is the physics state;
    # what the pass computes (the bodies' positions) differs, so it is the pass that was skipped.
    from _pipeline_runs import assert_same_steps, roll, siglona_envs

    envs = siglona_envs([[f"task.reset_forward={fwd}"] for fwd in ("true", "false")], 4, 0.1)
    assert [e.base_env.base.reset_forward for e in envs] == [True, False]
    runs = []
    for env in envs:
        steps = roll(env, 12, seed=1)
        sim = env.base_env.base.go2.sim
        runs.append((steps, sim.qpos.clone(), sim.qvel.clone(), sim.xpos.clone()))
    (steps_a, qpos_a, qvel_a, xpos_a), (steps_b, qpos_b, qvel_b, xpos_b) = runs
    assert sum(int(s["next", "done"].sum()) for s in steps_a) >= 4  # resets happened

    def equal(x, y, msg):
        assert torch.equal(x, y), msg

    assert_same_steps(steps_a, steps_b, equal)
    assert torch.equal(qpos_a, qpos_b) and torch.equal(qvel_a, qvel_b)
    assert not torch.equal(xpos_a, xpos_b)

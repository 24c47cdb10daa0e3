"""The locomotion task (trains the low-level controller) on Warp's CPU device."""

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from siglona.envs.go2 import PROPRIO_FRAME
from siglona.envs.locomotion import REWARD_TERMS, LocomotionConfig, LocomotionEnv
from siglona.envs.sim import SimConfig

pytestmark = pytest.mark.needs_go2


@pytest.fixture(scope="module")
def env():
    return LocomotionEnv(LocomotionConfig(num_envs=4, device="cpu"), seed=0)


def test_specs(env):
    check_env_specs(env)


def test_history_and_partial_reset(env):
    td = env.reset()
    h = env.cfg.proprio.history
    for _ in range(3):
        prev = td["policy_obs"].view(4, h, PROPRIO_FRAME)
        td = env.step(td.set("action", 0.1 * torch.randn(4, 12)))["next"]
        cur = td["policy_obs"].view(4, h, PROPRIO_FRAME)
        # the window slides by one frame, newest last
        torch.testing.assert_close(cur[:, :-1], prev[:, 1:])
        # the newest frame holds the action just applied
        torch.testing.assert_close(cur[:, -1, -12:], env.last_action)
    before = td["policy_obs"].clone()
    mask = torch.tensor([False, True, False, False])
    # as step_and_maybe_reset does: the current data plus the partial-reset mask
    out = env.reset(td.clone().set("_reset", mask.unsqueeze(-1)))
    after = out["policy_obs"].view(4, h, PROPRIO_FRAME)
    # untouched worlds keep their observation; the reset world starts a constant history
    torch.testing.assert_close(out["policy_obs"][~mask], before[~mask])
    torch.testing.assert_close(after[1], after[1, :1].expand(h, -1))
    assert env.step_count[1] == 0 and (env.step_count[~mask] == 3).all()
    assert after[1, -1, -12:].abs().sum() == 0  # last action cleared


def test_reward_terms_closed_form(env):
    env.reset()
    env.commands.zero_()
    env.commands[:, 0] = 0.5
    s = {"v_heading": torch.tensor([[0.5, 0.0], [0.0, 0.0], [0.5, 0.5], [1.0, 0.0]]),
         "yaw_rate": torch.zeros(4), "pitch": torch.zeros(4)}
    expect = [math.exp(-d / env.cfg.tracking_sigma) for d in (0.0, 0.25, 0.25, 0.25)]
    torch.testing.assert_close(REWARD_TERMS["tracking_lin_vel"](env, s), torch.tensor(expect))
    env.commands[:, 3] = 0.2
    s["pitch"] = torch.tensor([0.2, 0.0, 0.3, 0.2])
    expect = [math.exp(-d**2 / env.cfg.pitch_sigma) for d in (0.0, 0.2, 0.1, 0.0)]
    torch.testing.assert_close(REWARD_TERMS["tracking_pitch"](env, s), torch.tensor(expect))
    # joint-limit term: distance outside the soft limits
    lo, hi = env.soft_limits.unbind(-1)
    q = env.robot.joint_pos
    q.copy_((lo + hi) / 2)
    q[0, 0] = hi[0] + 0.1
    torch.testing.assert_close(REWARD_TERMS["joint_limits"](env, s)[0], torch.tensor(0.1), atol=1e-5, rtol=0)
    assert REWARD_TERMS["joint_limits"](env, s)[1] == 0


def test_fall_terminates(env):
    td = env.reset()
    # tip every world over: upside-down base
    env.robot.sim.qpos[:, 3:7] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    out = env.step(td.set("action", torch.zeros(4, 12)))["next"]
    assert out["terminated"].all() and out["done"].all()


def test_bad_config_is_one_clear_error():
    with pytest.raises(KeyError, match="tracking_foo"):
        LocomotionConfig(num_envs=2, device="cpu", rewards={"tracking_foo": 1.0})
    with pytest.raises(ValueError, match="num_envs"):
        LocomotionConfig(num_envs=0, device="cpu")


def test_compiled_go2_reset_equals_eager():
    # Go2.compile_reset() (the speed plan's compile_reset): the standing state and the randomised model fields
    # through torch.compile give the eager reset's state and fields, from the same draws
    from siglona.config import CompiledOrEager

    envs = [LocomotionEnv(LocomotionConfig(num_envs=4, device="cpu"), seed=0) for _ in range(2)]
    envs[1].robot.compile_reset()
    mask = torch.tensor([True, False, True, True])
    for env in envs:
        env.reset()
        env.robot.reset(mask, torch.Generator().manual_seed(3))
    eager, compiled = envs[0].robot, envs[1].robot
    assert isinstance(compiled._standing_state, CompiledOrEager) and compiled._standing_state.compiled is not None
    assert compiled._model_fields.compiled is not None  # ran compiled, no fallback
    torch.testing.assert_close(compiled.sim.qpos, eager.sim.qpos)
    torch.testing.assert_close(compiled.sim.qvel, eager.sim.qvel)
    for name, field in eager.sim.model_fields.items():
        torch.testing.assert_close(compiled.sim.model_fields[name], field, msg=name)
    torch.testing.assert_close(compiled.friction, eager.friction)
    assert eager.friction[mask].unique().numel() == 3  # the worlds reset drew their own friction


def test_pop_stats_zeroes_the_counters_in_place(env):
    """A CUDA graph of the rollout adds into the counters' memory: after a pop they are the same
    tensors, zero, and the next episodes count from there."""
    n = env.batch_size[0]
    env.reset()
    env.pop_stats()
    held = dict(env._stats)
    env._record(torch.ones(n, dtype=torch.bool))
    assert float(held["episodes"]) == n
    assert env.pop_stats()["episodes"] == n
    assert all(env._stats[k] is v for k, v in held.items())
    assert all(float(v.abs().sum()) == 0.0 for v in env._stats.values())
    env._record(torch.tensor([True] + [False] * (n - 1)))
    assert env.pop_stats()["episodes"] == 1


def test_physics_overflow_rate_counts_the_world_steps_that_dropped_rows(env):
    """With room for one constraint row the Go2 dropped onto the floor gets no contact force and
    sinks into it: every step whose physics asked for more rows (MuJoCo Warp's own row count of
    the step's last physics step) counts as an overflow. With the default room (96 rows) none."""
    import warp as wp

    tight = LocomotionEnv(LocomotionConfig(num_envs=4, device="cpu", sim=SimConfig(njmax=1)), seed=0)
    tight.robot.sim.m.opt.warn_overflow = 0
    rows = wp.to_torch(tight.robot.sim.d.nefc)

    def run(e, steps=12):  # from the reset's height to the floor, and into it
        td = e.reset()
        e.pop_stats()
        asked = 0
        for _ in range(steps):
            td = e.step(td.set("action", torch.zeros(4, 12)))["next"]
            asked += int((rows > 1).sum())  # the tight sim's rows asked for
        return asked, e.pop_stats()["physics_overflow_rate"]

    asked, rate = run(tight)
    assert asked >= 12  # the feet reached the floor in most worlds
    assert rate == pytest.approx(asked / 48)
    assert run(env)[1] == 0.0

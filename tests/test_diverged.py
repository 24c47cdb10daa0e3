"""A world whose physics diverges ends as a fall with zero reward: its exploded state never
reaches PPO as a reward of -1e11."""

from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _env(*extra):
    """The SigLoMa task on 4 worlds of the simulated Go2, eager."""
    from hydra import compose, initialize_config_dir

    from siglona.envs.pipeline import make_siglona_env
    from siglona.speed import EAGER

    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=siglona", "device=cpu", "env.num_envs=4",
                                           "task.stagger_start=false", "task.objects.mix=procedural",
                                           "task.objects.variants=1", *extra])
    return make_siglona_env(cfg, "cpu", speed=EAGER)


@pytest.mark.needs_go2
def test_a_diverged_world_falls_with_zero_reward():
    env = _env()
    td = env.reset()
    sim = env.base_env.base.go2.sim
    max_qvel = sim.cfg.max_qvel
    qvel = sim.qvel.clone()
    qvel[1] = 100.0 * max_qvel  # world 1 explodes; |qvel| stays beyond max_qvel through the step
    sim.qvel.copy_(qvel)
    td["action"] = torch.zeros(4, 4)
    out = env.step(td)["next"]
    reward, terminated = out["reward"].squeeze(-1), out["terminated"].squeeze(-1)
    assert bool(sim.diverged()[1]) and terminated[1] and reward[1] == 0.0
    # the others step on: a reward of the paper's terms (nonzero) and no termination
    others = torch.tensor([0, 2, 3])
    assert not terminated[others].any() and (reward[others] != 0).all() and reward[others].abs().max() < 1.0


@pytest.mark.needs_go2
def test_the_task_logs_the_share_of_world_steps_whose_physics_overflowed():
    """With room for one constraint row every step whose physics asked for more (MuJoCo Warp's
    own row count of the step's last physics step) is an overflow in the task's statistics."""
    import warp as wp

    env = _env("env.sim.njmax=1")
    sim = env.base_env.base.go2.sim
    sim.m.opt.warn_overflow = 0
    rows = wp.to_torch(sim.d.nefc)
    td = env.reset()
    env.base_env.pop_stats()
    asked = 0
    for _ in range(8):
        td = env.step(td.set("action", torch.zeros(4, 4)))["next"]
        asked += int((rows > 1).sum())
    assert asked >= 8
    assert env.base_env.pop_stats()["physics_overflow_rate"] == pytest.approx(asked / 32)

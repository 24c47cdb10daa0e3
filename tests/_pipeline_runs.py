"""The SigLoMa pipeline (Go2, transforms, partial resets) built from the Hydra config on the CPU
and rolled with fixed actions: the same run under two configs or two speed plans, step by step."""

from pathlib import Path

import torch

from _plans import SYNC_FREE

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def siglona_envs(overrides_per_env, num_envs: int, episode_s: float, speeds=None) -> list:
    """One CPU SigLoMa env per override list, each in the form of its speed plan (``speeds``, one
    per env; default: sync-free partial resets, everything else eager): short staggered episodes,
    one object variant."""
    from hydra import compose, initialize_config_dir

    from siglona.envs.pipeline import make_env

    speeds = [SYNC_FREE] * len(overrides_per_env) if speeds is None else list(speeds)
    envs = []
    for extra, speed in zip(overrides_per_env, speeds, strict=True):
        with initialize_config_dir(config_dir=CONF, version_base="1.3"):
            cfg = compose("config", overrides=[
                "device=cpu", f"env.num_envs={num_envs}", "task.objects.variants=1", f"task.episode_s={episode_s}",
                "task.stagger_start=true", *extra])
        envs.append(make_env(cfg, "cpu", speed=speed))
    return envs


def roll(env, steps: int, seed: int) -> list:
    """``steps`` calls of ``step_and_maybe_reset`` from ``env.set_seed(0)`` with uniform actions
    in [-0.4, 0.4] drawn from ``seed``; the step outputs, cloned."""
    gen = torch.Generator().manual_seed(seed)
    n = env.batch_size[0]
    env.set_seed(0)
    td, outs = env.reset(), []
    for _ in range(steps):
        td.set("action", 0.4 * (2 * torch.rand(n, 4, generator=gen) - 1))
        out, td = env.step_and_maybe_reset(td)
        outs.append(out.clone())
    return outs


def assert_same_steps(a_steps, b_steps, compare) -> None:
    """Every key of every step of two runs: the same keys, and ``compare(b, a, message)`` holds."""
    for i, (a, b) in enumerate(zip(a_steps, b_steps, strict=True)):
        keys = a.keys(include_nested=True, leaves_only=True)
        assert set(keys) == set(b.keys(include_nested=True, leaves_only=True))
        for k in keys:
            compare(b.get(k), a.get(k), f"step {i}: {k}")

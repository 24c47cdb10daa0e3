"""The SigLoMa env and policy of the CUDA graph's replay-equals-eager test: short staggered
episodes (resets at every step), sync-free partial resets, nothing compiled (eager ops: no minutes
of compiling), fixed seeds."""

from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from siglona.speed import EAGER

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def graph_test_env(device: str = "cuda", num_envs: int = 64, masked_reset: bool = False,
                   warp_perception: bool = False):
    """``(env, actor)``: the transformed SigLoMa env with the policy's primers appended, and the
    actor on ``device``; the same seeds give the same rollouts. The env's plan is the eager one
    with the physics graph and sync-free partial resets on, and the plan's ``masked_reset`` and
    ``warp_perception`` as given."""
    from siglona.config import to_container
    from siglona.envs.pipeline import make_siglona_env
    from siglona.modules import build_policy

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=[
            f"device={device}", f"env.num_envs={num_envs}", "logger.writers=[csv]", "+experiment=siglona",
            "task.episode_s=0.3", "task.stagger_start=true"])
    speed = EAGER.replace(physics_graph=torch.device(device).type == "cuda", sync_free_reset=True,
                          masked_reset=masked_reset, warp_perception=warp_perception)
    env = make_siglona_env(cfg, device, speed=speed)
    torch.manual_seed(0)
    parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
    for t in parts.primers:
        env.append_transform(t)
    parts.actor.to(device)
    env.set_seed(5)
    return env, parts.actor

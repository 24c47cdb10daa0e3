"""What ``train.py`` runs: build the env, the policy and PPO from a Hydra config, then train."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from siglona.config import from_dict, to_container
from siglona.envs.pipeline import make_env
from siglona.runtime import apply_matmul_precision, git_commit, resolve_device


def _video_callback(cfg, lcfg, logger, parts, device):
    """Every ``logger.video_every`` iterations, roll the current actor in a one-world copy of the
    SigLoMa env and log the ego view (Sigma Points drawn) and a third-person view."""
    if lcfg.video_every <= 0 or str(cfg.task.name) != "siglona":
        return None
    state = {}

    def callback(ppo, logs):
        if ppo.iteration % lcfg.video_every or state.get("off"):
            return
        from omegaconf import OmegaConf

        from siglona.envs.pipeline import make_siglona_env
        from siglona.eval.render import gl_available, record_rollout

        ok, why = gl_available()
        if not ok:
            import warnings

            warnings.warn(f"rollout videos off for this run: {why}")
            state["off"] = True
            return

        if "env" not in state:
            vcfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
            vcfg.env.num_envs = 1
            vcfg.task.stagger_start = False
            state["env"] = make_siglona_env(vcfg, device)
            for t in parts.make_primers() if parts.recurrent else []:
                state["env"].append_transform(t)
        policy = parts.rollout_policy if parts.recurrent else parts.actor
        video = record_rollout(state["env"], policy)
        if video is None:
            return
        for name, frames in video.items():
            logger.log_video(f"video/{name}", torch.from_numpy(frames).unsqueeze(0), step=ppo.frames)

    return callback


def init_distributed(device: str) -> tuple[int, int, str]:
    """(rank, world size, device of this rank). Under ``torchrun`` (WORLD_SIZE > 1) this joins the
    process group (NCCL on CUDA, gloo on CPU) and gives each rank its own GPU."""
    import os

    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    rank, local = dist.get_rank(), int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    return rank, world, device


def close_distributed() -> None:
    """Leave the process group, if one was joined: a barrier first, so that no rank tears its
    connections down while a peer still has a collective in flight (gloo aborts on that)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def train(cfg, run_dir: str | Path):
    """Train with PPO as configured; returns the final logs. Under ``torchrun`` every rank
    simulates ``env.num_envs`` worlds on its own GPU; rank 0 logs and checkpoints."""
    from omegaconf import OmegaConf

    from siglona.rl.loggers import LoggerConfig, MultiLogger
    from siglona.modules import build_policy
    from siglona.checkpoint import load_checkpoint
    from siglona.rl.ppo import PPO, PPOConfig

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    rank, world, device = init_distributed(resolve_device(str(cfg.device)))
    apply_matmul_precision(cfg, device)
    seed = int(cfg.seed) + 1000 * rank  # ranks explore differently
    torch.manual_seed(seed)
    algo = from_dict(PPOConfig, cfg.algo, "algo")
    if world > 1:
        cfg = OmegaConf.merge(cfg, {"seed": seed})
    env = make_env(cfg, device)
    parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
    for t in getattr(parts, "primers", []) or []:
        env.append_transform(t)
    parts.actor.to(device)
    parts.critic.to(device)

    resolved = OmegaConf.to_container(cfg, resolve=True)
    resolved["commit"] = git_commit()
    if rank == 0:
        (run_dir / "config.json").write_text(json.dumps(resolved, indent=2))
    resolved["world_size"] = world
    lcfg = from_dict(LoggerConfig, cfg.logger, "logger")
    logger = MultiLogger(lcfg, exp_name=str(cfg.run_name), run_dir=run_dir, config=resolved) if rank == 0 else None

    base = getattr(env, "base_env", env)
    ppo = PPO(env, parts, algo, logger=logger, run_dir=run_dir, progress=rank == 0,
              get_extra_state=getattr(base, "extra_state", None),
              set_extra_state=getattr(base, "load_extra_state", None))
    ppo.meta = {"config": json.dumps(resolved), "commit": resolved["commit"]}
    if cfg.resume:
        ppo.load_state_dict(load_checkpoint(cfg.resume, map_location=device))
    env.set_seed(seed)
    try:
        video = _video_callback(cfg, lcfg, logger, parts, device) if rank == 0 else None
        logs = ppo.train(on_iteration=video)
    finally:
        if logger is not None:
            logger.close()
    if str(cfg.task.name) == "locomotion" and rank == 0:
        import shutil

        from siglona.envs.controller import TRAINED_CONTROLLER, save_controller

        save_controller(run_dir / "controller.pt", parts, cfg, commit=resolved["commit"],
                        iteration=ppo.iteration, frames=ppo.frames)
        # The newest controller is also where task.controller=default looks next.
        latest = Path.cwd() / TRAINED_CONTROLLER
        latest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run_dir / "controller.pt", latest)
    if world > 1:
        close_distributed()
    return logs

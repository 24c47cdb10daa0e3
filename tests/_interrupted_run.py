"""A trainer run of the point mass in a process of its own, for the signal tests:

    python tests/_interrupted_run.py RUN_DIR MAX_ITERATIONS [RESUME_CHECKPOINT]

It trains with a short pause after each iteration (so that a signal lands while it runs), resumes
from RESUME_CHECKPOINT as ``train.py resume=`` does (the checkpoint's state, its run's
metrics.jsonl continued), and exits as the trainer's ``train`` does after a signal."""

import sys
import time
from pathlib import Path

import torch

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # tests, this checkout
from test_training import PointMass  # noqa: E402

from siglona.checkpoint import load_checkpoint  # noqa: E402
from siglona.modules import build_policy  # noqa: E402
from siglona.rl.ppo import PPOConfig  # noqa: E402
from siglona.rl.trainer import Trainer, _exit_on, continue_metrics  # noqa: E402

POLICY = {"encoder": "flat", "distribution": "normal", "actor_hidden": [16], "critic_hidden": [16],
          "obs_keys": {"flat": ["policy_obs"], "critic": ["critic_obs"]}}


def main(run_dir: str, max_iterations: int, resume: str | None = None) -> None:
    torch.manual_seed(0)
    env = PointMass(n=8)
    parts = build_policy(POLICY, env.action_spec, observation_spec=env.observation_spec)
    cfg = PPOConfig(steps_per_env=4, minibatch_size=32, epochs=1, max_iterations=max_iterations, save_every=1000)
    trainer = Trainer(env, parts, cfg, run_dir=run_dir, progress=False)
    if resume:
        trainer.load_state_dict(load_checkpoint(resume))
        continue_metrics(Path(run_dir), Path(resume).parent / "metrics.jsonl", trainer.iteration)
    print("training", flush=True)
    trainer.train(on_iteration=lambda t, logs: time.sleep(0.05))
    _exit_on(trainer.stop_signal)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else None)

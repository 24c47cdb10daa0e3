"""Watch a SigLoMa policy drive the Go2: ``python -m siglona.play [CHECKPOINT]``.

With a display, MuJoCo's viewer (``mujoco.viewer.launch_passive``) shows world 0 in real time, the
object's surface points in yellow and the Sigma Points the policy sees in red. With ``--video
out.mp4`` (no display needed: MuJoCo renders offscreen through EGL) the ego camera's view with the
Sigma Points drawn goes beside a third-person view, one frame per policy step at the policy rate.

``--agent zero`` (zero actions) or ``--agent random`` (uniform actions in the action spec) replace
the policy for sanity checks; they need no checkpoint (the env's config then comes from the
checkpoint if there is one, else from conf/).

Examples::

    python -m siglona.play                                 # the shipped policy, in the viewer
    python -m siglona.play outputs/.../checkpoint.pt --object apple --seed 3
    python -m siglona.play --video play.mp4 --steps 300    # headless
    python -m siglona.play --agent random --video random.mp4
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

AGENTS = ("policy", "zero", "random")
REPO_CONF = Path(__file__).resolve().parents[1] / "conf"


def make_agent(kind: str, action_spec):
    """A callable on the env's tensordict that writes ``"action"``: zeros (``zero``) or a uniform
    draw from ``action_spec`` (``random``, from torch's global generator)."""
    import torch

    if kind == "zero":
        return lambda td: td.set("action", torch.zeros(action_spec.shape, dtype=action_spec.dtype,
                                                       device=action_spec.device))
    if kind == "random":
        return lambda td: td.set("action", action_spec.rand())
    raise ValueError(f"--agent must be one of {', '.join(AGENTS)}, got {kind!r}")


def _train_config(args) -> tuple[dict, Path | None]:
    """(the training config the env is built from, the checkpoint or None)."""
    from siglona.eval.table1 import check_checkpoint, resolve_checkpoint, shipped_policy_path

    if args.agent == "policy" or args.checkpoint is not None or shipped_policy_path().is_file():
        ckpt = resolve_checkpoint(args.checkpoint or "default")
        return check_checkpoint(ckpt), ckpt
    if not (REPO_CONF / "config.yaml").is_file():
        raise FileNotFoundError(f"--agent {args.agent}: no checkpoint to take the env's config from and no {REPO_CONF}")
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(REPO_CONF), version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=siglona"])
    return OmegaConf.to_container(cfg, resolve=True), None


def build(args, device: str):
    """``(env, agent, checkpoint)``: a one-world evaluation env (no curriculum, one object
    variant) of the checkpoint's config, and what acts in it."""
    import torch

    from siglona.envs.pipeline import make_siglona_env
    from siglona.eval.table1 import load_policy_from_checkpoint, trial_env_config

    train_cfg, ckpt = _train_config(args)
    tcfg = trial_env_config(train_cfg, device, 1, args.seed, objects=[args.object] if args.object else None)
    torch.manual_seed(args.seed)
    env = make_siglona_env(tcfg, device)
    env.set_seed(args.seed)
    if args.agent != "policy":
        return env, make_agent(args.agent, env.action_spec), ckpt
    policy, parts, _, _ = load_policy_from_checkpoint(ckpt, env, device)
    for t in parts.make_primers() if parts.recurrent else []:
        env.append_transform(t)
    return env, policy, ckpt


class EpisodeCount:
    """Episodes ended and succeeded in world 0 (read on the host every step: play draws it anyway)."""

    def __init__(self):
        self.ended = self.succeeded = 0

    def __call__(self, step):
        nxt = step["next"]
        if bool(nxt["done"].reshape(-1)[0]):
            self.ended += 1
            self.succeeded += int(bool(nxt["success"].reshape(-1)[0]))

    def __str__(self):
        return f"{self.ended} episode(s) ended, {self.succeeded} succeeded"


def record_video(env, agent, path: Path, steps: int, width: int, height: int, deterministic: bool) -> dict:
    """Render ``steps`` steps into ``path`` (ego view with Sigma Points | third-person view)."""
    import numpy as np

    from siglona.eval.render import RolloutRenderer, rollout_states, side_by_side, write_mp4

    base = env.base_env
    rr = RolloutRenderer(base.cfg.robot, width=width, height=height)
    frames, count = [], EpisodeCount()
    try:
        for qpos, pts, sigma, step in rollout_states(env, agent, steps, deterministic):
            ego, third = rr.frame(qpos, pts, sigma)
            frames.append(side_by_side(ego, third))
            count(step)
    finally:
        rr.close()
    write_mp4(path, np.stack(frames), fps=round(1.0 / base.dt))
    return {"frames": len(frames), "ended": count.ended, "succeeded": count.succeeded}


def view(env, agent, steps: int, deterministic: bool):
    """Show the rollout in MuJoCo's passive viewer, in real time, until ``steps`` or the window
    closes."""
    import mujoco
    import mujoco.viewer

    from siglona.eval.render import add_points, camera_to_world, go2_view_model, rollout_states

    base = env.base_env
    model = go2_view_model(base.cfg.robot)
    data = mujoco.MjData(model)
    count = EpisodeCount()
    viewer = mujoco.viewer.launch_passive(model, data)
    try:
        t_next = time.perf_counter()
        for qpos, pts, sigma, step in rollout_states(env, agent, steps, deterministic):
            if not viewer.is_running():
                break
            count(step)
            with viewer.lock():
                data.qpos[:] = qpos
                mujoco.mj_forward(model, data)
                scn = viewer.user_scn
                scn.ngeom = 0
                add_points(scn, pts[::4], (0.9, 0.8, 0.2, 1.0))
                if sigma is not None:
                    add_points(scn, camera_to_world(model, data, sigma[sigma[:, 2] > 1e-3]), (0.9, 0.1, 0.1, 1.0),
                               size=0.015)
            viewer.sync()
            t_next += base.dt
            time.sleep(max(0.0, t_next - time.perf_counter()))
    finally:
        # close, then wait for the viewer's thread to let its window go: leaving while it still
        # draws crashes the process at exit (GLXBadDrawable, seen under Xvfb)
        viewer.close()
        deadline = time.perf_counter() + 5.0
        while viewer.is_running() and time.perf_counter() < deadline:
            time.sleep(0.05)
    return count


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m siglona.play", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", nargs="?", default=None,
                    help="a SigLoMa policy checkpoint (default: the shipped siglona/assets/siglona_policy.pt)")
    ap.add_argument("--agent", choices=AGENTS, default="policy",
                    help="policy: the checkpoint's actor; zero / random: zero or uniform random actions")
    ap.add_argument("--video", type=Path, default=None, help="write an mp4 here instead of opening the viewer")
    ap.add_argument("--steps", type=int, default=1500, help="policy steps (50 per second; default 1500)")
    ap.add_argument("--object", default=None, help="the object of every episode (default: the training objects)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="auto", help="auto (cuda if available, else cpu), cpu or cuda[:N]")
    ap.add_argument("--stochastic", action="store_true", help="sample the policy's actions instead of its mean")
    ap.add_argument("--width", type=int, default=320, help="third-person frame width of the video")
    ap.add_argument("--height", type=int, default=240, help="third-person frame height of the video")
    args = ap.parse_args(argv)
    if args.steps <= 0:
        ap.error(f"--steps must be positive, got {args.steps}")
    if args.width <= 0 or args.height <= 0:
        ap.error(f"--width and --height must be positive, got {args.width} x {args.height}")
    if args.object is not None:
        from siglona.envs.objects import object_names

        if args.object not in object_names():
            ap.error(f"--object: unknown object {args.object!r}; known: {', '.join(object_names())}")
    if args.video is None and not has_display():
        ap.error("no display (DISPLAY and WAYLAND_DISPLAY are unset): pass --video out.mp4 to render offscreen")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.video is not None:
        os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco opens a context: offscreen
        from siglona.eval.render import gl_available

        ok, why = gl_available()
        if not ok:
            print(f"--video: {why}", file=sys.stderr)
            return 1
    import torch

    from siglona.runtime import resolve_device

    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else resolve_device(args.device)
    env, agent, ckpt = build(args, device)
    what = f"{args.agent} agent" if args.agent != "policy" else f"policy {ckpt}"
    print(f"play: {what}, object {args.object or 'of the training set'}, seed {args.seed}, device {device}", flush=True)
    deterministic = not args.stochastic
    if args.video is not None:
        out = record_video(env, agent, args.video, args.steps, args.width, args.height, deterministic)
        print(f"play: wrote {out['frames']} frames to {args.video}; {out['ended']} episode(s) ended, "
              f"{out['succeeded']} succeeded", flush=True)
    else:
        count = view(env, agent, args.steps, deterministic)
        print(f"play: {count}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

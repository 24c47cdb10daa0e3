"""Command-tracking benchmark of a low-level controller:
``python -m siglona.eval.tracking [--controller PATH] [--episodes 1000] [--device cuda]``.

Each episode holds one random command [v_x, v_y, w_z, pitch] (zero with probability
``zero_prob``) for ``--seconds`` seconds on the batched MuJoCo Warp Go2 (randomised physics and
observation noise as in training, no pushes). It reports the steady-state RMS tracking error
(after ``--settle`` seconds) per command, the falls per episode, and the same measures for a
few episodes in MuJoCo's C engine (sim-to-sim: same model, same controller, ``mujoco.mj_step``).
For the episodes told to stand still (zero velocities) it also reports how far the base drifts
after the settling time: the mean of |displacement in x, y| / time and of |yaw change| / time
(``--zero-prob 1`` makes every episode one of those).
"""

from __future__ import annotations

import argparse
import json
import math

import mujoco
import numpy as np
import torch

from siglona.envs.controller import CONTROLLER_FORMATS, load_controller
from siglona.envs.go2 import ProprioConfig
from siglona.envs.locomotion import CommandConfig, LocomotionConfig, LocomotionEnv
from siglona.envs.robot import RobotConfig, build_go2_model
from siglona.envs.sim import SimConfig
from siglona.speed import SPEEDS, SpeedPlan, resolve_speed


def _summary(err_sq: np.ndarray, falls: np.ndarray) -> dict:
    rms = np.sqrt(np.nanmean(err_sq, axis=0))
    return {"rms_v_x": float(rms[0]), "rms_v_y": float(rms[1]), "rms_w_z": float(rms[2]),
            "rms_pitch": float(rms[3]), "falls_per_episode": float(falls.mean()), "episodes": int(len(falls))}


@torch.no_grad()
def warp_tracking(controller, episodes: int, seconds: float, settle: float, device: str, seed: int = 0,
                  zero_prob: float = 0.1, speed: SpeedPlan | None = None):
    """Tracking errors on MuJoCo Warp, one episode per world; the physics in the form of the
    speed plan (default: ``speed=auto``'s on ``device``)."""
    from siglona.envs.rotations import euler_zyx
    from siglona.envs.task import wrap

    cfg = LocomotionConfig(num_envs=episodes, device=device, episode_s=seconds + 1.0, push_interval_s=1e9,
                           commands=CommandConfig(interval_s=(1e6, 1e6), zero_prob=zero_prob),
                           proprio=ProprioConfig(**controller.meta.get("proprio", {})),
                           sim=SimConfig(graph=(speed or resolve_speed("auto", device, quiet=True)).physics_graph))
    env = LocomotionEnv(cfg, seed=seed)
    td = env.reset()
    steps = int(round(seconds / env.dt))
    start = int(round(settle / env.dt))
    cmd = env.commands.clone()
    alive = torch.ones(episodes, dtype=torch.bool, device=env.device)
    sq = torch.zeros(episodes, 4, device=env.device)
    count = torch.zeros(episodes, device=env.device)
    for t in range(steps):
        td["action"] = controller(td["policy_obs"])
        td = env._step(td)
        r = env.robot
        v, wz = r.heading_velocity()
        meas = torch.stack([v[:, 0], v[:, 1], wz, r.base_pitch()], -1)
        alive &= ~td["terminated"].squeeze(-1)
        if t == start:
            p0, yaw0 = r.base_pos[:, :2].clone(), euler_zyx(r.base_quat)[0]
            yaw_turned = torch.zeros_like(yaw0)
        if t > start:  # yaw unwrapped step by step
            yaw = euler_zyx(r.base_quat)[0]
            yaw_turned += wrap(yaw - yaw0)
            yaw0 = yaw
        if t >= start:
            w = alive.float()
            sq += w.unsqueeze(-1) * (meas - cmd).square()
            count += w
    err = (sq / count.clamp_min(1).unsqueeze(-1)).cpu().numpy()
    err[(count == 0).cpu().numpy()] = np.nan
    out = _summary(err, (~alive).float().cpu().numpy())
    still = alive & (cmd[:, :3] == 0).all(-1)  # told to stand still (the pitch may be commanded)
    held = max(steps - 1 - start, 1) * env.dt
    if start < steps and bool(still.any()):
        drift = (r.base_pos[:, :2] - p0).norm(dim=-1) / held
        out.update(still_episodes=int(still.sum()), still_drift_m_per_s=float(drift[still].mean()),
                   still_yaw_drift_rad_per_s=float((yaw_turned.abs() / held)[still].mean()))
    return out


def _quat_rotate_inv(q, v):
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return R.T @ v, R


@torch.no_grad()
def mujoco_c_tracking(controller, episodes: int, seconds: float, settle: float, seed: int = 0):
    """The same controller (on the CPU) stepping MuJoCo's C engine (no randomisation, no observation noise)."""
    pc = ProprioConfig(**controller.meta.get("proprio", {}))
    robot = RobotConfig()
    m = build_go2_model(robot)
    default = np.array(robot.default_joint_pos)
    scale = float(controller.meta.get("action_scale", 0.25))
    cscale = np.array(pc.command_scale)
    rng = np.random.default_rng(seed)
    cc = CommandConfig()
    dt = m.opt.timestep * 4
    sq, falls = [], []
    for _ in range(episodes):
        cmd = np.array([rng.uniform(*cc.v_x), rng.uniform(*cc.v_y), rng.uniform(*cc.w_z), rng.uniform(*cc.pitch)])
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        mujoco.mj_forward(m, d)
        hist = None
        last = np.zeros(12)
        acc, n, fell = np.zeros(4), 0, False
        for t in range(int(round(seconds / dt))):
            q = d.qpos[3:7].copy()
            g, R = _quat_rotate_inv(q, np.array([0.0, 0.0, -1.0]))
            frame = np.concatenate([d.qvel[3:6] * pc.ang_vel_scale, g, cmd * cscale, d.qpos[7:19] - default,
                                    d.qvel[6:18] * pc.joint_vel_scale, last])
            hist = np.tile(frame, (pc.history, 1)) if hist is None else np.vstack([hist[1:], frame])
            obs = torch.as_tensor(hist.reshape(1, -1), dtype=torch.float32)
            act = controller(obs).cpu().numpy()[0]
            d.ctrl[:] = default + scale * act
            for _ in range(4):
                mujoco.mj_step(m, d)
            last = act
            if g[2] > -0.5 or not np.isfinite(d.qpos).all():
                fell = True
                break
            if t * dt >= settle:
                yaw = math.atan2(R[1, 0], R[0, 0])
                c, s = math.cos(yaw), math.sin(yaw)
                v = d.qvel[0:3]
                wz = (R @ d.qvel[3:6])[2]
                pitch = math.asin(np.clip(g[0], -1, 1))
                meas = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], wz, pitch])
                acc += (meas - cmd) ** 2
                n += 1
        sq.append(acc / max(n, 1) if n else np.full(4, np.nan))
        falls.append(float(fell))
    return _summary(np.array(sq), np.array(falls))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controller", default=None, help="controller file (default: the shipped one)")
    ap.add_argument("--controller-format", default="checkpoint", choices=CONTROLLER_FORMATS,
                    help="torchscript: also load a TorchScript module (runs the file's code at load; "
                         "for trusted files only; needs --obs-size)")
    ap.add_argument("--obs-size", type=int, default=None, help="input width of a TorchScript controller")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--speed", default="auto", choices=SPEEDS, help="the speed plan (siglona.speed)")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--settle", type=float, default=2.0)
    ap.add_argument("--c-episodes", type=int, default=10, help="episodes in MuJoCo C (sim-to-sim)")
    ap.add_argument("--zero-prob", type=float, default=0.1, help="share of stand-still episodes")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    ctrl = load_controller(args.controller, device=args.device, obs_size=args.obs_size,
                           controller_format=args.controller_format)
    out = {"device": torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu",
           "controller": ctrl.meta.get("path"), "commit": ctrl.meta.get("commit")}
    out["warp"] = warp_tracking(ctrl, args.episodes, args.seconds, args.settle, args.device, zero_prob=args.zero_prob,
                                speed=resolve_speed(args.speed, args.device))
    if args.c_episodes > 0:
        out["mujoco_c"] = mujoco_c_tracking(ctrl.to("cpu"), args.c_episodes, args.seconds, args.settle)
    print(json.dumps(out, indent=2))
    goals = {"rms_v_x": 0.1, "rms_v_y": 0.1, "rms_w_z": 0.15, "rms_pitch": 0.05, "falls_per_episode": 0.01}
    print(f"\n{'metric':<20}{'goal':>10}{'MuJoCo Warp':>14}{'MuJoCo C':>12}")
    for k, goal in goals.items():
        c = out.get("mujoco_c", {}).get(k, float("nan"))
        print(f"{k:<20}{goal:>10.3g}{out['warp'][k]:>14.3f}{c:>12.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()

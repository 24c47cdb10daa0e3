"""Command-tracking locomotion of the Go2: the task that trains siglona's low-level controller.

The controller maps a 5-frame proprioceptive history (no privileged state, as in SLR) to 12
joint-position offsets and tracks the 4 commands that the SigLoMa policy outputs:
[v_x, v_y, w_z, pitch]. The critic sees privileged state. Reward terms are small named functions
below, their weights live in the config (``conf/task/locomotion.yaml``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded

from .batched import BatchedEnv
from .go2 import Go2, InitConfig, ProprioConfig, ProprioHistory, RandomizationConfig
from .reduce import world_sum
from .robot import RobotConfig
from .sim import SimConfig

COMMAND_NAMES = ("v_x", "v_y", "w_z", "pitch")


@dataclass
class CommandConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"v_x": "ordered [-inf, inf]", "v_y": "ordered [-inf, inf]", "w_z": "ordered [-inf, inf]",
              "pitch": "ordered [-inf, inf]", "zero_prob": "[0, 1]", "interval_s": "ordered > 0"}

    v_x: tuple[float, float] = (-0.5, 1.0)
    v_y: tuple[float, float] = (-0.5, 0.5)
    w_z: tuple[float, float] = (-1.0, 1.0)
    pitch: tuple[float, float] = (-0.57, 0.57)
    zero_prob: float = 0.1  # probability that a resample is "stand still" (velocities zero)
    interval_s: tuple[float, float] = (4.0, 8.0)

    def __post_init__(self):
        for name in COMMAND_NAMES + ("interval_s",):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"commands.{name}: low {lo} > high {hi}")
        if not 0.0 <= self.zero_prob <= 1.0:
            raise ValueError(f"commands.zero_prob must lie in [0, 1], got {self.zero_prob}")


DEFAULT_REWARD_WEIGHTS = {
    "tracking_lin_vel": 1.5,
    "tracking_ang_vel": 0.75,
    "tracking_pitch": 1.0,
    "lin_vel_z": -2.0,
    "ang_vel_xy": -0.05,
    "roll": -5.0,
    "torques": -2.0e-4,
    "joint_acc": -2.5e-7,
    "action_rate": -0.01,
    "feet_air_time": 1.0,
    "collisions": -1.0,
    "joint_limits": -10.0,
    "stand_still": -0.5,
    "termination": -0.0,
}


@dataclass
class LocomotionConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"num_envs": ">= 1", "episode_s": "> 0", "action_scale": "> 0", "tracking_sigma": "> 0",
              "pitch_sigma": "> 0", "air_time_target": ">= 0", "soft_joint_limit": "(0, 1]",
              "push_interval_s": "> 0", "push_vel": ">= 0", "min_gravity_z": "[-1, 1]"}

    num_envs: int = 4096
    device: str = "cuda"
    episode_s: float = 20.0
    action_scale: float = 0.25
    tracking_sigma: float = 0.25
    pitch_sigma: float = 0.05
    air_time_target: float = 0.5
    soft_joint_limit: float = 0.9
    push_interval_s: float = 8.0
    push_vel: float = 0.5
    min_gravity_z: float = -0.5  # terminate when the projected gravity's z rises above this
    commands: CommandConfig = field(default_factory=CommandConfig)
    rewards: dict = field(default_factory=lambda: dict(DEFAULT_REWARD_WEIGHTS))
    robot: RobotConfig = field(default_factory=RobotConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    init: InitConfig = field(default_factory=InitConfig)
    proprio: ProprioConfig = field(default_factory=ProprioConfig)

    def __post_init__(self):
        unknown = set(self.rewards) - set(REWARD_TERMS)
        if unknown:
            raise KeyError(f"unknown reward term(s) {sorted(unknown)} in task.rewards; "
                           f"known: {sorted(REWARD_TERMS)}")
        if self.num_envs <= 0:
            raise ValueError(f"num_envs must be positive, got {self.num_envs}")
        if self.episode_s <= 0:
            raise ValueError(f"episode_s must be positive, got {self.episode_s}")


# -- reward terms: each takes the env and the step's state dict, returns [N] ---------------------
def tracking_lin_vel(env, s):
    err = (env.commands[:, 0:2] - s["v_heading"]).square().sum(-1)
    return torch.exp(-err / env.cfg.tracking_sigma)


def tracking_ang_vel(env, s):
    return torch.exp(-(env.commands[:, 2] - s["yaw_rate"]).square() / env.cfg.tracking_sigma)


def tracking_pitch(env, s):
    return torch.exp(-(env.commands[:, 3] - s["pitch"]).square() / env.cfg.pitch_sigma)


def lin_vel_z(env, s):
    return env.robot.lin_vel_w[:, 2].square()


def ang_vel_xy(env, s):
    return env.robot.ang_vel_b[:, 0:2].square().sum(-1)


def roll(env, s):
    return env.robot.projected_gravity[:, 1].square()


def torques(env, s):
    return env.robot.torques.square().sum(-1)


def joint_acc(env, s):
    return env.robot.joint_acc.square().sum(-1)


def action_rate(env, s):
    return (s["action"] - env.last_action).square().sum(-1)


def feet_air_time(env, s):
    moving = (env.commands[:, 0:3].abs().sum(-1) > 0.1).float()
    return ((env.air_time - env.cfg.air_time_target) * s["first_contact"]).sum(-1) * moving


def collisions(env, s):
    return s["contacts"]["legs"].float()


def joint_limits(env, s):
    lo, hi = env.soft_limits.unbind(-1)
    q = env.robot.joint_pos
    return ((lo - q).clamp_min(0) + (q - hi).clamp_min(0)).sum(-1)


def stand_still(env, s):
    still = (env.commands[:, 0:3].abs().sum(-1) < 0.1).float()
    return (env.robot.joint_pos - env.robot.default_joint_pos).abs().sum(-1) * still


def termination(env, s):
    return s["terminated"].float()


REWARD_TERMS = {f.__name__: f for f in (
    tracking_lin_vel, tracking_ang_vel, tracking_pitch, lin_vel_z, ang_vel_xy, roll, torques,
    joint_acc, action_rate, feet_air_time, collisions, joint_limits, stand_still, termination)}


class LocomotionEnv(BatchedEnv):
    """Batched Go2 command tracking on MuJoCo Warp, as a TorchRL env.

    Keys written: ``"policy_obs"`` [N, 5 * 46] (proprioceptive history), ``"critic_obs"`` [N, 60]
    (noiseless frame + privileged state), ``"commands"`` [N, 4]; ``"reward"``, ``"done"``,
    ``"terminated"``, ``"truncated"``. Action: ``"action"`` [N, 12] joint-target offsets
    (target = default + 0.25 * action). Partial resets through ``"_reset"``.

    Example:
        >>> env = LocomotionEnv(LocomotionConfig(num_envs=16, device="cpu"))
        >>> td = env.rollout(10)
    """

    # the statistics of pop_stats that a one-line progress summary shows
    summary_keys = ("reward/tracking_lin_vel", "episode_length_s", "fall_rate")


    def __init__(self, cfg: LocomotionConfig, seed: int = 0):
        self.cfg = cfg
        cfg.sim.nworld = cfg.num_envs
        cfg.sim.device = cfg.device
        super().__init__(device=cfg.device, batch_size=torch.Size([cfg.num_envs]))
        self.robot = Go2(cfg.robot, cfg.sim, cfg.randomization, cfg.init, cfg.action_scale)
        n, dev = cfg.num_envs, self.robot.device
        self.dt = self.robot.dt
        self.max_steps = int(round(cfg.episode_s / self.dt))
        self.push_every = max(1, int(round(cfg.push_interval_s / self.dt)))
        self.proprio = ProprioHistory(self.robot, cfg.proprio)
        self.reward_weights = {k: float(v) * self.dt for k, v in cfg.rewards.items() if float(v) != 0.0}
        lo, hi = self.robot.joint_limits.unbind(-1)
        mid, half = (lo + hi) / 2, (hi - lo) / 2 * cfg.soft_joint_limit
        self.soft_limits = torch.stack([mid - half, mid + half], -1)
        c = cfg.commands
        self.cmd_lo = torch.tensor([c.v_x[0], c.v_y[0], c.w_z[0], c.pitch[0]], device=dev)
        self.cmd_hi = torch.tensor([c.v_x[1], c.v_y[1], c.w_z[1], c.pitch[1]], device=dev)

        self.commands = torch.zeros(n, 4, device=dev)
        self.cmd_timer = torch.zeros(n, dtype=torch.long, device=dev)
        self.last_action = torch.zeros(n, 12, device=dev)
        self.air_time = torch.zeros(n, 4, device=dev)
        self.step_count = torch.zeros(n, dtype=torch.long, device=dev)
        self.term_names = list(self.reward_weights)
        self.ep_terms = torch.zeros(n, len(self.term_names), device=dev)
        self._stats = self._zero_stats()
        self.critic_size = 46 + 3 + 1 + 4 + 1 + 1 + 4
        self._make_specs()
        self.set_seed(seed)

    # -- specs ---------------------------------------------------------------------------------
    def _make_specs(self):
        n, dev = self.cfg.num_envs, self.device
        self.observation_spec = Composite(
            policy_obs=Unbounded((n, self.proprio.size), device=dev),
            critic_obs=Unbounded((n, self.critic_size), device=dev),
            commands=Unbounded((n, 4), device=dev),
            shape=(n,), device=dev,
        )
        self.action_spec = Unbounded((n, 12), device=dev)
        self.reward_spec = Unbounded((n, 1), device=dev)
        self.done_spec = self._make_done_spec(n)

    # -- commands ------------------------------------------------------------------------------
    def _resample_commands(self, mask: torch.Tensor):
        n, dev, g = self.cfg.num_envs, self.device, self.gen
        u = torch.rand(n, 4, device=dev, generator=g)
        cmd = self.cmd_lo + (self.cmd_hi - self.cmd_lo) * u
        still = torch.rand(n, device=dev, generator=g) < self.cfg.commands.zero_prob
        cmd[:, 0:3] = torch.where(still.unsqueeze(-1), torch.zeros_like(cmd[:, 0:3]), cmd[:, 0:3])
        self.commands.copy_(torch.where(mask.unsqueeze(-1), cmd, self.commands))
        lo, hi = self.cfg.commands.interval_s
        steps = ((lo + (hi - lo) * torch.rand(n, device=dev, generator=g)) / self.dt).long().clamp_min(1)
        self.cmd_timer.copy_(torch.where(mask, steps, self.cmd_timer))

    # -- observations --------------------------------------------------------------------------
    def _critic_obs(self, contacts, frame: torch.Tensor) -> torch.Tensor:
        r = self.robot
        v_heading, _ = r.heading_velocity()  # after this step's push
        obs = torch.cat([
            frame, v_heading, r.lin_vel_w[:, 2:3], r.base_pos[:, 2:3], contacts["feet"].float(),
            r.friction.unsqueeze(-1), r.added_mass.unsqueeze(-1), self.air_time,
        ], -1)
        return torch.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)

    def _observe(self, contacts, reset: torch.Tensor | None) -> dict:
        """Observations; at a (partial) reset only the worlds in ``reset`` restart their history.
        The critic sees the same frame without the observation noise."""
        clean = self.proprio.clean_frame(self.commands, self.last_action)
        frame = self.proprio.add_noise(clean, self.gen)
        hist = self.proprio.push(frame) if reset is None else self.proprio.refill(frame, reset)
        return {
            "policy_obs": hist.clone(),
            "critic_obs": self._critic_obs(contacts, clean),
            "commands": self.commands.clone(),
        }

    # -- reset / step --------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n, dev = self.cfg.num_envs, self.device
        mask = self._reset_mask(tensordict)
        self.robot.reset(mask, self.gen)
        self._resample_commands(mask)
        m1 = mask.unsqueeze(-1)
        self.last_action.masked_fill_(m1, 0.0)
        self.air_time.masked_fill_(m1, 0.0)
        self.ep_terms.masked_fill_(m1, 0.0)
        self.step_count.masked_fill_(mask, 0)
        obs = self._observe(self.robot.contacts(), mask)
        false = torch.zeros(n, 1, dtype=torch.bool, device=dev)
        return TensorDict({**obs, "done": false, "terminated": false.clone(), "truncated": false.clone()},
                          batch_size=self.batch_size, device=dev)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        r, cfg = self.robot, self.cfg
        action = tensordict.get("action")
        r.apply_action(action)
        self.step_count += 1

        contacts = r.contacts()
        feet = contacts["feet"]
        first_contact = (self.air_time > 0) & feet
        self.air_time += self.dt
        v_heading, yaw_rate = r.heading_velocity()
        diverged = r.diverged()
        self._stats["overflow"] += world_sum(r.sim.overflowed().float())
        self._stats["world_steps"] += r.num_envs
        fell = contacts["base"] | (r.projected_gravity[:, 2] > cfg.min_gravity_z)
        terminated = fell | diverged
        truncated = (self.step_count >= self.max_steps) & ~terminated
        state = {
            "action": action, "contacts": contacts, "first_contact": first_contact.float(),
            "v_heading": v_heading, "yaw_rate": yaw_rate, "pitch": r.base_pitch(),
            "terminated": terminated,
        }
        terms = torch.stack([REWARD_TERMS[k](self, state) * w for k, w in self.reward_weights.items()], -1)
        # a diverged world ends with no reward: its exploded state's terms would dwarf the batch's
        terms = torch.where(diverged.unsqueeze(-1), 0.0, torch.nan_to_num(terms, nan=0.0, posinf=0.0, neginf=0.0))
        reward = terms.sum(-1)
        self.ep_terms += terms
        self.air_time.masked_fill_(feet, 0.0)
        self.last_action.copy_(action)

        # Commands resampled mid-episode; random pushes.
        self.cmd_timer -= 1
        self._resample_commands(self.cmd_timer <= 0)
        push = (self.step_count % self.push_every == 0).unsqueeze(-1)
        kick = cfg.push_vel * (2 * torch.rand(cfg.num_envs, 2, device=self.device, generator=self.gen) - 1)
        r.sim.qvel[:, 0:2] += torch.where(push, kick, torch.zeros_like(kick))

        done = terminated | truncated
        self._record(done)
        obs = self._observe(contacts, None)
        return TensorDict({
            **obs, "reward": reward.unsqueeze(-1), "done": done.unsqueeze(-1),
            "terminated": terminated.unsqueeze(-1), "truncated": truncated.unsqueeze(-1),
        }, batch_size=self.batch_size, device=self.device)

    # -- episode statistics (device accumulators, read once per iteration) -----------------------
    def _zero_stats(self):
        dev = self.device
        return {"episodes": torch.zeros((), device=dev), "length": torch.zeros((), device=dev),
                "terms": torch.zeros(len(self.term_names), device=dev),
                "fell": torch.zeros((), device=dev),
                # world-steps whose physics dropped contacts or constraint rows
                "overflow": torch.zeros((), device=dev), "world_steps": torch.zeros((), device=dev)}

    def _record(self, done: torch.Tensor):
        d = done.float()
        self._stats["episodes"] += world_sum(d)
        self._stats["length"] += world_sum(self.step_count.float() * d)
        self._stats["terms"] += world_sum(self.ep_terms * d.unsqueeze(-1))
        self._stats["fell"] += world_sum((self.step_count < self.max_steps).float() * d)

    def pop_stats(self) -> dict[str, float]:
        """Means over the episodes finished since the last call (one host sync)."""
        s = {k: v.clone() for k, v in self._stats.items()}
        for v in self._stats.values():  # in place: a CUDA graph of the rollout adds into these
            v.zero_()
        s = {k: v.tolist() for k, v in s.items()}
        n = max(s["episodes"], 1.0)
        out = {"episodes": s["episodes"], "episode_length_s": s["length"] / n * self.dt,
               "fall_rate": s["fell"] / n, "diverged_total": float(self.robot.num_diverged.item())}
        if s["world_steps"] > 0:
            out["physics_overflow_rate"] = s["overflow"] / s["world_steps"]
        for name, v in zip(self.term_names, s["terms"]):
            out[f"reward/{name}"] = v / n
        return out

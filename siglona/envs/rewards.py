"""The seven reward terms of SigLoMa (paper table 3), each a small function of the step's state.

E(x) = exp(-||x||^2 / sigma_track) with sigma_track = 0.04 and k = 1. Weights live in the config
(``conf/task/siglona.yaml``); ``use_hint=False`` (the No Hint ablation) drops r_hint's path term.
"""

from __future__ import annotations

import torch


def kernel(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """E(x) for scalars [N] (x is a norm) or vectors [N, D]."""
    sq = x.square() if x.dim() == 1 else x.square().sum(-1)
    return torch.exp(-sq / sigma)


def r_hint(s, p):
    base = kernel(s["e_rot"], p.sigma) * (1.0 + p.k * kernel(s["e_pos"], p.sigma))
    if not p.use_hint:
        return base
    return kernel(s["d_path"], p.sigma) * base


def r_opt(s, p):
    return s["success"].float() * kernel(s["e_pos"], p.sigma) * kernel(s["e_rot"], p.sigma) \
        * kernel(s["v_base"], p.sigma)


def r_miss(s, p):
    return s["out_of_fov"].float()


def r_roll(s, p):
    return s["gravity_b"][:, 1].square()


def r_ang(s, p):
    return s["ang_vel_b"][:, 0:2].square().sum(-1)


def r_smooth(s, p):
    return (s["action"] - s["last_action"]).square().sum(-1)


def r_limit(s, p):
    return (s["action_clipped"] - s["action"]).square().sum(-1)


REWARD_TERMS = {f.__name__: f for f in (r_hint, r_opt, r_miss, r_roll, r_ang, r_smooth, r_limit)}
DEFAULT_WEIGHTS = {"r_hint": 0.4, "r_opt": 20.0, "r_miss": -0.1, "r_roll": -2.0, "r_ang": -0.1,
                   "r_smooth": -0.01, "r_limit": -0.1}

"""Active Sampling Curriculum (paper section 3.4, table 6) and its failure-replay store.

rho = min(s / s_thresh, 1) with s the running success rate; each reset draws its initial state
from near-optimal feeding with P_near(rho), from replayed failures with P_fail(rho), and uniformly
otherwise, with P_i(rho) = p_end + (p_start - p_end) exp(-lambda rho).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .reduce import world_cumsum, world_sum

INIT_UNIFORM, INIT_NEAR, INIT_REPLAY = 0, 1, 2


@dataclass
class ASCConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"s_thresh": "(0, 1]", "lam": ">= 0", "near_start": "[0, 1]", "near_end": "[0, 1]",
              "fail_start": "[0, 1]", "fail_end": "[0, 1]", "success_ema": "(0, 1]", "replay_size": ">= 1"}

    enabled: bool = True
    s_thresh: float = 0.15
    lam: float = 5.0
    near_start: float = 0.8
    near_end: float = 0.1
    fail_start: float = 0.2
    fail_end: float = 0.5
    success_ema: float = 0.01  # weight of one finished episode in the running success rate
    replay_size: int = 8192

    def __post_init__(self):
        if self.s_thresh <= 0 or self.lam < 0 or self.replay_size <= 0:
            raise ValueError("task.asc: s_thresh and replay_size must be positive, lam non-negative")
        for name in ("near_start", "near_end", "fail_start", "fail_end", "success_ema"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"task.asc.{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.near_start + self.fail_start > 1.0 + 1e-9 or self.near_end + self.fail_end > 1.0 + 1e-9:
            raise ValueError("task.asc: near + fail probabilities must not exceed 1")


def asc_probabilities(rho: torch.Tensor | float, cfg: ASCConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(P_near, P_fail) at curriculum progress rho."""
    rho = torch.as_tensor(rho, dtype=torch.float32)
    decay = torch.exp(-cfg.lam * rho)
    p_near = cfg.near_end + (cfg.near_start - cfg.near_end) * decay
    p_fail = cfg.fail_end + (cfg.fail_start - cfg.fail_end) * decay
    return p_near, p_fail


class ActiveSamplingCurriculum:
    """Running success rate, init-mode sampling and a ring buffer of failed initial states.

    Initial states are flat float vectors of a fixed width (the env decides their layout).
    Everything stays on device; no host syncs.
    """

    def __init__(self, cfg: ASCConfig, state_dim: int, device):
        self.cfg = cfg
        self.device = torch.device(device)
        self.success_rate = torch.zeros((), device=self.device)
        # the ring buffer plus one scratch row that takes the writes of the episodes not stored
        self._rows = torch.zeros(cfg.replay_size + 1, state_dim, device=self.device)
        self.store = self._rows[:-1]
        self.count = torch.zeros((), dtype=torch.long, device=self.device)  # total pushed
        self.ptr = torch.zeros((), dtype=torch.long, device=self.device)

    @property
    def rho(self) -> torch.Tensor:
        return (self.success_rate / self.cfg.s_thresh).clamp(max=1.0)

    def probabilities(self) -> tuple[torch.Tensor, torch.Tensor]:
        return asc_probabilities(self.rho, self.cfg)

    def record(self, done: torch.Tensor, success: torch.Tensor, failed: torch.Tensor,
               init_state: torch.Tensor):
        """Update the running success rate with finished episodes and store failed starts."""
        n_done = world_sum(done.float())
        rate = world_sum((success & done).float()) / n_done.clamp_min(1.0)
        # Exponential moving average weighted by how many episodes finished.
        w = 1.0 - (1.0 - self.cfg.success_ema) ** n_done
        self.success_rate.copy_(self.success_rate + w * (rate - self.success_rate))
        fail = failed & done
        order = world_cumsum(fail.long()) - 1
        slot = (self.ptr + order) % self.cfg.replay_size
        slot = torch.where(fail, slot, torch.full_like(slot, self.cfg.replay_size))  # scratch row
        self._rows.index_put_((slot,), init_state.to(self._rows.dtype))
        k = world_sum(fail.long())
        self.ptr.copy_((self.ptr + k) % self.cfg.replay_size)
        self.count.copy_(self.count + k)

    def sample_modes(self, n: int, gen: torch.Generator) -> torch.Tensor:
        """Init mode per env (INIT_UNIFORM / INIT_NEAR / INIT_REPLAY); replay needs a stored failure."""
        u = torch.rand(n, device=self.device, generator=gen) if self.cfg.enabled else None
        return self.modes_from(u, n)

    def modes_from(self, u: torch.Tensor | None, n: int) -> torch.Tensor:
        """``sample_modes`` from its uniform draw ``u`` [n] (None when the curriculum is off: it
        draws nothing then)."""
        if not self.cfg.enabled:
            return torch.full((n,), INIT_UNIFORM, dtype=torch.long, device=self.device)
        p_near, p_fail = (p.to(self.device) for p in self.probabilities())
        mode = torch.full((n,), INIT_UNIFORM, dtype=torch.long, device=self.device)
        mode = torch.where(u < p_near, INIT_NEAR, mode)
        replay = (u >= p_near) & (u < p_near + p_fail) & (self.count > 0)
        return torch.where(replay, INIT_REPLAY, mode)

    def sample_replay(self, n: int, gen: torch.Generator) -> torch.Tensor:
        """n stored failed initial states, uniformly among those held (rows of zeros if none)."""
        return self.replay_from(torch.rand(n, device=self.device, generator=gen))

    def replay_from(self, u: torch.Tensor) -> torch.Tensor:
        """``sample_replay`` from its uniform draw ``u`` [n]."""
        held = self.count.clamp(max=self.cfg.replay_size).clamp_min(1)
        idx = (u * held).long().clamp(max=self.cfg.replay_size - 1)
        return self.store[idx]

    def state_dict(self) -> dict:
        return {"success_rate": self.success_rate.clone(), "store": self.store.clone(),
                "count": self.count.clone(), "ptr": self.ptr.clone()}

    def load_state_dict(self, state: dict):
        for k in ("success_rate", "store", "count", "ptr"):
            getattr(self, k).copy_(state[k].to(self.device))

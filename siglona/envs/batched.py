"""What siglona's batched TorchRL envs share: a seeded device generator and the done spec."""

from __future__ import annotations

import torch
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase


class BatchedEnv(EnvBase):
    """An ``EnvBase`` over ``[num_envs]`` worlds with one ``torch.Generator`` on the env's device
    (``self.gen``, reseeded by ``set_seed``) and ``done`` / ``terminated`` / ``truncated`` specs
    of shape ``[num_envs, 1]``."""

    batch_locked = True

    def _set_seed(self, seed: int | None):
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(int(seed) if seed is not None else 0)
        return seed

    def _make_done_spec(self, n: int) -> Composite:
        flag = lambda: Categorical(2, (n, 1), dtype=torch.bool, device=self.device)  # noqa: E731
        return Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(n,), device=self.device)

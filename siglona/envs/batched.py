"""What siglona's batched TorchRL envs share: a seeded device generator, the done spec, and
partial resets without host reads (``SyncFreeReset``)."""

from __future__ import annotations

import torch
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase


class SyncFreeReset:
    """Mixin for a TorchRL env (an ``EnvBase`` or a ``TransformedEnv``) whose partial resets never
    read the device on the host, with ``sync_free_reset = True``.

    TorchRL's ``step_and_maybe_reset`` asks ``done.any()`` on the host before it resets, and its
    partial reset checks on the host that the reset worlds are no longer done and whether every
    world was reset: on CUDA each of these waits for the GPU, every step. Here the reset runs every
    step, with ``"_reset"`` set to the ``"done"`` flags on the device, and its result is merged into
    the worlds that were done by ``torch.where``, as TorchRL merges a partial reset. A reset with no
    world done then changes nothing. The env must keep what a partial reset promises anyway: its
    ``_reset`` changes only the worlds of the mask and returns ``done`` false. Only the flat done
    group (``"done"``, ``"terminated"``, ``"truncated"``; reset key ``"_reset"``) takes this path;
    any other layout, and ``sync_free_reset = False``, run TorchRL's own.
    """

    sync_free_reset: bool = False

    def _sync_free(self) -> bool:
        return bool(self.sync_free_reset) and self._simple_done and list(self.reset_keys) == ["_reset"]

    def any_done(self, tensordict) -> bool:
        done = tensordict.get("done", None)
        if not self._sync_free() or done is None:
            return super().any_done(tensordict)
        tensordict.set("_reset", done.clone())
        return True

    def _reset_proc_data(self, tensordict, tensordict_reset):
        if not self._sync_free() or tensordict is None or "_reset" not in tensordict.keys():
            return super()._reset_proc_data(tensordict, tensordict_reset)
        self._complete_done(self.full_done_spec, tensordict_reset)
        reset = tensordict.pop("_reset").reshape(tensordict.shape)
        tensordict.where(~reset, other=tensordict_reset, out=tensordict, pad=0, update_batch_size=True)
        return tensordict


class BatchedEnv(SyncFreeReset, EnvBase):
    """An ``EnvBase`` over ``[num_envs]`` worlds with one ``torch.Generator`` on the env's device
    (``self.gen``, reseeded by ``set_seed``), ``done`` / ``terminated`` / ``truncated`` specs
    of shape ``[num_envs, 1]``, and ``SyncFreeReset`` (off unless ``sync_free_reset`` is set)."""

    batch_locked = True

    def _set_seed(self, seed: int | None):
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(int(seed) if seed is not None else 0)
        return seed

    def _make_done_spec(self, n: int) -> Composite:
        flag = lambda: Categorical(2, (n, 1), dtype=torch.bool, device=self.device)  # noqa: E731
        return Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(n,), device=self.device)

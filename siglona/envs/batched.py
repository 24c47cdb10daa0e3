"""What siglona's batched TorchRL envs share: a seeded device generator, the done spec, and
partial resets without host reads (``SyncFreeReset``)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase


def _where_merge(keep, both_old, both_new, only_old, only_new):
    """``torch.where`` of each leaf pair on ``keep`` [N] (True: the step's value), with zero for
    a leaf that only one side has (TorchRL's ``pad=0``)."""
    def cond(x):
        return keep.view(keep.shape + (1,) * (x.ndim - keep.ndim))

    zero = lambda x: torch.zeros((), dtype=x.dtype, device=x.device)  # noqa: E731
    return ([torch.where(cond(o), o, n) for o, n in zip(both_old, both_new)],
            [torch.where(cond(o), o, zero(o)) for o in only_old],
            [torch.where(cond(n), zero(n), n) for n in only_new])


class ResetMerge:
    """What TorchRL's partial reset does last, ``tensordict.where(~reset, other=tensordict_reset,
    out=tensordict, pad=0)`` (the reset worlds take the reset's values, a key that only one side
    has is zero where it is missing), as one compiled function over the flat leaves.

    The eager merge is one ``torch.where`` per key through tensordict's Python (and a scalar
    host-to-device copy per key that only one side has): about 80 ops per reset for the SigLoMa
    env. ``compile=False`` runs the same leaves eagerly, with the zeros made on the device (what
    the sync-free reset uses when the merge is not compiled). Compiled with
    ``torch.compile(dynamic=False)`` (inductor's default mode, so that the results are fresh
    tensors, never CUDA-graph buffers that the next call overwrites); its graph is reused while
    the keys, shapes and dtypes stay the same. A leaf that is not a plain tensor,
    or a batch shape other than the mask's, takes tensordict's own merge.
    """

    def __init__(self, compile: bool = True):
        from ..config import CompiledOrEager

        self.compile = bool(compile)
        self.fn = CompiledOrEager(_where_merge, "speed=auto", "reset merge") if compile else _where_merge
        self._split = {}

    def __call__(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase, reset: torch.Tensor):
        keys_old = tuple(tensordict.keys(include_nested=True, leaves_only=True))
        keys_new = tuple(tensordict_reset.keys(include_nested=True, leaves_only=True))
        split = self._split.get((keys_old, keys_new))
        if split is None:
            in_new, in_old = set(keys_new), set(keys_old)
            split = ([k for k in keys_new if k in in_old], [k for k in keys_old if k not in in_new],
                     [k for k in keys_new if k not in in_old])
            self._split[(keys_old, keys_new)] = split
        both, only_old, only_new = split
        olds = [tensordict.get(k) for k in both]
        news = [tensordict_reset.get(k) for k in both]
        old_only = [tensordict.get(k) for k in only_old]
        new_only = [tensordict_reset.get(k) for k in only_new]
        n = tuple(reset.shape)
        if not all(type(t) is torch.Tensor and tuple(t.shape[:len(n)]) == n
                   for t in (*olds, *news, *old_only, *new_only)):
            return tensordict.where(~reset, other=tensordict_reset, out=tensordict, pad=0, update_batch_size=True)
        outs = self.fn(~reset, olds, news, old_only, new_only)
        for keys, vals in zip((both, only_old, only_new), outs):
            for k, v in zip(keys, vals):
                tensordict.set(k, v)
        return tensordict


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
    # The merge of a partial reset into the step's data through ``ResetMerge`` (one compiled
    # function) instead of tensordict's per-key ``where``, on either path; the SigLoMa pipeline sets
    # it with the speed plan's ``compile_reset``.
    compile_reset_merge: bool = False
    _reset_merge: ResetMerge | None = None

    def _flat_reset(self) -> bool:
        return self._simple_done and list(self.reset_keys) == ["_reset"]

    def _sync_free(self) -> bool:
        return bool(self.sync_free_reset) and self._flat_reset()

    def _merge_reset(self, tensordict, tensordict_reset, reset):
        # tensordict's where pads a key that only one side has with a scalar made on the host: a
        # host-to-device copy that waits for the GPU (and that a CUDA graph capture cannot hold,
        # siglona.rl.graphed). The sync-free path merges through ResetMerge, eager unless compiled.
        compiled = bool(self.compile_reset_merge)
        if not compiled and not self._sync_free():
            return tensordict.where(~reset, other=tensordict_reset, out=tensordict, pad=0, update_batch_size=True)
        if self._reset_merge is None or self._reset_merge.compile != compiled:
            self._reset_merge = ResetMerge(compile=compiled)
        return self._reset_merge(tensordict, tensordict_reset, reset)

    def any_done(self, tensordict) -> bool:
        done = tensordict.get("done", None)
        if not self._sync_free() or done is None:
            return super().any_done(tensordict)
        tensordict.set("_reset", done.clone())
        return True

    def _reset_proc_data(self, tensordict, tensordict_reset):
        if tensordict is None or "_reset" not in tensordict.keys() or not self._flat_reset():
            return super()._reset_proc_data(tensordict, tensordict_reset)
        if self._sync_free():
            self._complete_done(self.full_done_spec, tensordict_reset)
            reset = tensordict.pop("_reset").reshape(tensordict.shape)
            return self._merge_reset(tensordict, tensordict_reset.exclude("_reset"), reset)
        if not self.compile_reset_merge:
            return super()._reset_proc_data(tensordict, tensordict_reset)
        # TorchRL's own partial reset (its checks, which read the device, and its full-reset
        # branch), with the merge through ResetMerge
        self._complete_done(self.full_done_spec, tensordict_reset)
        self._reset_check_done(tensordict, tensordict_reset)
        reset = tensordict.pop("_reset")
        node_reset = tensordict_reset.exclude("_reset")
        if reset.all():
            tensordict.update(node_reset, update_batch_size=True)
            return tensordict
        return self._merge_reset(tensordict, node_reset, reset.reshape(tensordict.shape))


class BatchedEnv(SyncFreeReset, EnvBase):
    """An ``EnvBase`` over ``[num_envs]`` worlds with one ``torch.Generator`` on the env's device
    (``self.gen``, reseeded by ``set_seed``), ``done`` / ``terminated`` / ``truncated`` specs
    of shape ``[num_envs, 1]``, and ``SyncFreeReset`` (off unless ``sync_free_reset`` is set)."""

    batch_locked = True

    def _set_seed(self, seed: int | None):
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(int(seed) if seed is not None else 0)
        return seed

    def _reset_mask(self, tensordict: TensorDictBase | None) -> torch.Tensor:
        """The worlds to reset (bool [num_envs]): TorchRL's ``"_reset"`` entry, else every world."""
        n = int(self.batch_size[0])
        if tensordict is not None and "_reset" in tensordict.keys():
            return tensordict.get("_reset").reshape(n)
        return torch.ones(n, dtype=torch.bool, device=self.device)

    def _make_done_spec(self, n: int) -> Composite:
        flag = lambda: Categorical(2, (n, 1), dtype=torch.bool, device=self.device)  # noqa: E731
        return Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(n,), device=self.device)

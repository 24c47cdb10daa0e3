"""Shared plumbing of the stateful perception transforms (reset key, generator, lazy state)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from siglona.transforms.geometry import lazy_generator, reset_mask


def ring_get(buf: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
    """``buf[slot]`` for a 0-d long ``slot`` on ``buf``'s device, without reading it on the host."""
    return buf.index_select(0, slot.reshape(1)).squeeze(0)


def ring_put(buf: torch.Tensor, slot: torch.Tensor, value: torch.Tensor) -> None:
    """``buf[slot] = value`` for a 0-d long ``slot``, in place, without a host read."""
    buf.index_copy_(0, slot.reshape(1), value.unsqueeze(0))


class PerceptionTransform(Transform):
    """Base class: per-env state allocated lazily, a private ``torch.Generator``, reset masks.

    Subclasses implement ``_init_state(batch_shape, device, dtype)`` (allocate everything as
    if all envs were just reset), ``_step_state(...)`` and ``_reset_state(...)`` through their
    own ``_call`` / ``_reset``. The state lives in plain attributes, is (re)allocated when the
    batch shape or device of the incoming data changes (a Python-level shape check, no host
    sync), and is dropped by :meth:`clone`, so that clones never share buffers.

    Outside an environment, calling the transform (``transform(td)``) runs one step
    (``_call``); the first call allocates the state as if every env had just been reset.
    """

    def __init__(self, in_keys, out_keys, *, seed: int = 0, reset_key=None):
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.seed = int(seed)
        self._generator: torch.Generator | None = None
        self._user_reset_key = reset_key
        self._state_batch_shape: torch.Size | None = None
        self._state_device: torch.device | None = None

    # ------------------------------------------------------------------ compiled step
    # the pure tensor function of a subclass's step (a staticmethod), which ``compiled`` sends
    # through ``torch.compile``; the subclass calls it as ``self._step_fn``
    _pure_step = None
    # the same for the partial reset's computation after its draws (``self._reset_fn``), if any
    _pure_reset = None

    @property
    def compiled(self) -> bool:
        """Whether the step's (and the reset's) pure function goes through ``torch.compile``
        (settable)."""
        return self._step_fn is not type(self)._pure_step

    @compiled.setter
    def compiled(self, on: bool):
        from siglona.config import CompiledOrEager  # a failing compiler: one warning, then eager

        flag = f"{type(self).__name__}(compile=True)"
        fn = type(self)._pure_step
        self._step_fn = CompiledOrEager(fn, flag, "step") if on else fn
        reset = type(self)._pure_reset
        if reset is not None:
            self._reset_fn = CompiledOrEager(reset, flag, "reset") if on else reset

    # ------------------------------------------------------------------ plumbing
    @property
    def reset_key(self):
        if self._user_reset_key is not None:
            return self._user_reset_key
        parent = self.parent
        if parent is not None:
            keys = parent.reset_keys
            if len(keys) > 1:
                raise RuntimeError(
                    f"{type(self).__name__}: the parent env has several reset keys {keys}; "
                    "pass reset_key= to the constructor."
                )
            if len(keys) == 1:
                return keys[0]
        return "_reset"

    def generator(self, device) -> torch.Generator:
        """The transform's own generator, on ``device`` (created from ``seed`` on first use)."""
        self._generator = lazy_generator(self._generator, self.seed, device)
        return self._generator

    def set_seed(self, seed: int) -> None:
        """Re-seeds the transform's generator: the draws after this call are those of a new
        transform built with ``seed``. An existing generator is re-seeded in place, so a CUDA
        graph that registered it replays the new seed's draws."""
        self.seed = int(seed)
        if self._generator is not None:
            self._generator.manual_seed(self.seed)

    def _state_matches(self, batch_shape, device) -> bool:
        return self._state_batch_shape == torch.Size(batch_shape) and self._state_device == torch.device(device)

    def _mark_state(self, batch_shape, device) -> None:
        self._state_batch_shape = torch.Size(batch_shape)
        self._state_device = torch.device(device)

    def _clear_state(self) -> None:
        self._state_batch_shape = None
        self._state_device = None

    def clone(self):
        other = super().clone()
        other._clear_state()
        other._generator = None
        return other

    def _get_reset_mask(self, tensordict, batch_shape, device) -> torch.Tensor:
        return reset_mask(tensordict, self.reset_key, batch_shape, device)

    def _get_input(self, tensordict: TensorDictBase, key):
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__}: key {key!r} not found in {tensordict}")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

"""Observation encoders: the dual-horizon Sigma Point encoder of SigLoMa (§3.4) and its ablations.

The plain-tensor cores (:class:`SigmaEncoder`, :class:`FlatEncoder`) hold the weights and are
what :func:`siglona.modules.export_actor` traces; :class:`EncoderModule` is the TensorDict
wrapper that reads keys, runs the optional recurrent part (torchrl's ``GRUModule``) and writes
the fused feature.

Variants (``variant`` / cfg ``encoder``):

=======  ========================================================================================
tcn      SigLoMa. Long window ``[*B, T_l, F]`` (5 Hz) through the causal :class:`~.tcn.TCN` (last
         step's feature); short window ``[*B, T_s, F]`` (50 Hz) flattened (or through a small
         MLP if ``short_hidden`` is non-empty); concatenated with proprio.
mlp      Enc-MLP ablation. The long window flattened through an MLP (default [128, 32]: about
         the TCN's parameter count and the same 32-wide output) instead of the TCN.
gru      Enc-GRU ablation. A GRU over the per-step Sigma Point frame (the newest frame of the
         short window, ``short[..., -1, :]``) replaces the long-window encoder; its hidden state
         lives in the tensordict (carried across env steps, reset by ``is_init``). The short
         window and proprio are kept as in ``tcn`` so that only the long-horizon encoder changes.
none     No-TCN ablation. Short window + proprio only.
flat     No Sigma Points: the given flat keys ``[*B, D_i]`` concatenated (low-level controller).
=======  ========================================================================================

Fused feature of the Sigma Point variants, in this order:
``[short_net(short), long_net(long) | gru(frame), proprio, *extras]`` (extras: privileged critic
keys, each ``[*B, D]``).

Why the short window is flattened by default: it is only 5 x 21 = 105 numbers, the first
layer (512 wide) of the actor MLP already is a learned linear map of it, and flattening keeps
the newest frame exact (it matters most for the final alignment). ``short_hidden`` (cfg
``short_encoder_hidden``) switches to an MLP for experiments.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, expand_as_right, unravel_key
from torch import nn
from torchrl.envs import TensorDictPrimer
from torchrl.envs.transforms.utils import _get_reset
from torchrl.modules import GRUModule

from .tcn import TCN, make_activation

__all__ = [
    "ENCODERS",
    "make_mlp",
    "SigmaEncoder",
    "FlatEncoder",
    "EncoderModule",
    "make_gru_module",
    "make_recurrent_primers",
    "ZeroStatePrimer",
]

ENCODERS = ("tcn", "mlp", "gru", "none", "flat")
SIGMA_ENCODERS = ("tcn", "mlp", "gru", "none")


def make_mlp(
    in_features: int,
    hidden: Sequence[int],
    activation: str = "elu",
    out_features: int | None = None,
) -> nn.Sequential:
    """``Linear -> act`` for each hidden size, then a plain ``Linear(out_features)`` if given."""
    layers: list[nn.Module] = []
    c = int(in_features)
    for h in hidden:
        layers += [nn.Linear(c, int(h)), make_activation(activation)]
        c = int(h)
    if out_features is not None:
        layers.append(nn.Linear(c, int(out_features)))
    seq = nn.Sequential(*layers)
    seq.out_features = int(out_features) if out_features is not None else c
    return seq


class SigmaEncoder(nn.Module):
    """Dual-horizon Sigma Point encoder (plain tensors).

    ``forward(proprio, short, long, *extras)`` for ``tcn`` / ``mlp``;
    ``forward(proprio, short, recurrent_feature, *extras)`` for ``gru`` (the GRU itself runs
    outside, in :class:`EncoderModule` or the exported actor);
    ``forward(proprio, short, *extras)`` for ``none``. Returns ``[*B, out_features]``.

    Args:
        variant: ``tcn``, ``mlp``, ``gru`` or ``none``.
        proprio_dim: size of the proprioceptive vector.
        short_shape: ``(T_s, F)`` of the short window.
        long_shape: ``(T_l, F)`` of the long window (``tcn``, ``mlp``).
        extra_dims: sizes of extra flat inputs appended at the end (privileged critic keys).
        activation: activation name.
        tcn_channels, tcn_kernel_size, tcn_dropout, tcn_convs_per_block, tcn_impl: the TCN (``tcn``).
        mlp_hidden: hidden sizes of the long-window MLP (``mlp``); its last size is the output.
        short_hidden: hidden sizes of an optional short-window MLP; empty: flatten.
        recurrent_dim: size of the recurrent feature (``gru``).
    """

    def __init__(
        self,
        variant: str,
        proprio_dim: int,
        short_shape: Sequence[int],
        long_shape: Sequence[int] | None = None,
        extra_dims: Sequence[int] = (),
        *,
        activation: str = "elu",
        tcn_channels: Sequence[int] = (32, 32, 32),
        tcn_kernel_size: int = 5,
        tcn_dropout: float = 0.1,
        tcn_convs_per_block: int = 2,
        tcn_impl: str = "auto",
        mlp_hidden: Sequence[int] = (128, 32),
        short_hidden: Sequence[int] = (),
        recurrent_dim: int | None = None,
    ) -> None:
        super().__init__()
        if variant not in SIGMA_ENCODERS:
            raise ValueError(f"encoder: unknown variant {variant!r}, expected one of {SIGMA_ENCODERS}")
        self.variant = variant
        self.proprio_dim = int(proprio_dim)
        self.short_shape = tuple(int(s) for s in short_shape)
        self.extra_dims = [int(d) for d in extra_dims]
        if len(self.short_shape) != 2:
            raise ValueError(f"short_shape must be (T, F), got {self.short_shape}")
        t_s, f_s = self.short_shape
        self.short_net = make_mlp(t_s * f_s, short_hidden, activation) if short_hidden else nn.Identity()
        short_out = self.short_net.out_features if short_hidden else t_s * f_s

        self.long_net: nn.Module | None
        long_out = 0
        if variant in ("tcn", "mlp"):
            if long_shape is None or len(long_shape) != 2:
                raise ValueError(f"encoder {variant!r} needs long_shape (T, F), got {long_shape}")
            self.long_shape = tuple(int(s) for s in long_shape)
            t_l, f_l = self.long_shape
            if variant == "tcn":
                self.long_net = TCN(
                    f_l, tcn_channels, tcn_kernel_size, tcn_dropout, activation, tcn_convs_per_block,
                    impl=tcn_impl,
                )
                long_out = self.long_net.out_features
            else:
                if not mlp_hidden:
                    raise ValueError("mlp_encoder_hidden must be non-empty for encoder 'mlp'")
                self.long_net = nn.Sequential(nn.Flatten(-2), make_mlp(t_l * f_l, mlp_hidden, activation))
                long_out = int(mlp_hidden[-1])
        elif variant == "gru":
            if recurrent_dim is None or recurrent_dim <= 0:
                raise ValueError("encoder 'gru' needs a positive recurrent_dim")
            self.long_net = None
            self.long_shape = None
            long_out = int(recurrent_dim)
        else:
            self.long_net = None
            self.long_shape = None
        self.has_long_input = variant in ("tcn", "mlp", "gru")
        self.out_features = short_out + long_out + self.proprio_dim + sum(self.extra_dims)

    def forward(self, proprio: torch.Tensor, short: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:
        parts = [self.short_net(short.flatten(-2))]
        if self.has_long_input:
            long, extras = rest[0], rest[1:]
            parts.append(long if self.long_net is None else self.long_net(long))
        else:
            extras = rest
        parts.append(proprio)
        parts.extend(extras)
        return torch.cat(parts, dim=-1)


class FlatEncoder(nn.Module):
    """Concatenation of flat inputs ``[*B, D_i]`` along the last dim (``flat`` variant)."""

    def __init__(self, in_dims: Sequence[int]) -> None:
        super().__init__()
        self.in_dims = [int(d) for d in in_dims]
        if not self.in_dims:
            raise ValueError("the flat encoder needs at least one key")
        self.out_features = sum(self.in_dims)
        self.has_long_input = False

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return tensors[0] if len(tensors) == 1 else torch.cat(tensors, dim=-1)


def make_gru_module(
    input_size: int,
    hidden_size: int,
    *,
    in_key: NestedKey,
    out_key: NestedKey,
    hidden_key: NestedKey,
    num_layers: int = 1,
    backend: str = "scan",
    device: torch.device | str | None = None,
) -> GRUModule:
    """torchrl ``GRUModule`` reading ``[in_key, hidden_key, "is_init"]`` and writing
    ``[out_key, ("next", *hidden_key)]``; hidden state ``[*B, num_layers, hidden_size]``.

    ``backend`` is its ``recurrent_backend`` for sequences (recurrent mode): ``scan`` restarts
    the recurrence at ``is_init`` by masking, with fixed shapes (no host reads, compilable);
    ``pad`` splits each row at ``is_init`` into padded trajectories for cuDNN, which needs the
    split lengths on the host. Both give the same outputs; step mode is the same for both."""
    hidden_key = unravel_key(hidden_key)
    next_hidden = ("next", *hidden_key) if isinstance(hidden_key, tuple) else ("next", hidden_key)
    return GRUModule(
        input_size=input_size,
        hidden_size=hidden_size,
        num_layers=num_layers,
        in_keys=[in_key, hidden_key, "is_init"],
        out_keys=[out_key, next_hidden],
        recurrent_backend=backend,
        device=device,
    )


class ZeroStatePrimer(TensorDictPrimer):
    """``TensorDictPrimer`` of constant defaults (a recurrent state's zeros) whose reset never reads
    on the host: it writes the default where ``"_reset"`` is set and keeps the stored value
    elsewhere, with no ``_reset.any()`` first. The result is TorchRL's primer's; random or callable
    defaults run TorchRL's own reset."""

    def _reset_func(self, tensordict, tensordict_reset):
        defaults = self.default_value
        if self.random or callable(defaults) or any(callable(v) for v in defaults.values()):
            return super()._reset_func(tensordict, tensordict_reset)
        parent = self.parent
        if parent is not None and parent.batch_locked and self.primers.shape[: len(parent.shape)] != parent.batch_size:
            self.primers = self._expand_shape(self.primers)
        reset = _get_reset(self.reset_key, tensordict)
        for key, spec in self.primers.items(True, True):
            value = torch.full(spec.shape, defaults[key], device=spec.device, dtype=spec.dtype)
            prev = tensordict.get(key, None)
            if prev is None:
                prev = torch.zeros_like(value)
            tensordict_reset.set(key, torch.where(expand_as_right(reset, value), value, prev))
        self._validated = True
        return tensordict_reset


def make_recurrent_primers(gru_modules: Iterable[GRUModule], init_key: str = "is_init") -> list:
    """Transforms an env needs for the recurrent policy: ``InitTracker`` (writes ``is_init``)
    then one :class:`ZeroStatePrimer` per GRU (zero hidden state at reset, hidden key in the
    specs so that ``step_mdp`` carries ``("next", hidden)`` to the root)."""
    from torchrl.envs import InitTracker

    primers = [ZeroStatePrimer(m.make_tensordict_primer().primers, expand_specs=True) for m in gru_modules]
    return [InitTracker(init_key=init_key), *primers]


class EncoderModule(TensorDictModuleBase):
    """TensorDict wrapper of an encoder core.

    Reads ``data_keys`` (in the core's input order) and, when ``gru`` is given, the GRU's
    hidden key and ``is_init``; writes ``out_key`` (the fused feature). With a GRU it first
    writes the newest short-window frame ``data_keys[1][..., -1, :]`` to the GRU's input key
    and runs the GRU (step mode by default; under ``torchrl.modules.set_recurrent_mode(True)``
    over ``[B, T]`` sequences). torchrl's semantics: in step mode the hidden state is zeroed
    where ``is_init``; in recurrent mode each segment starting at ``is_init`` starts from the
    *stored* hidden entry of that step, which the ``TensorDictPrimer`` sets to zero at resets
    (GAE relies on this for its "next" pass, so the stored state is deliberately not zeroed).
    """

    def __init__(
        self,
        core: SigmaEncoder | FlatEncoder,
        data_keys: Sequence[NestedKey],
        out_key: NestedKey,
        gru: GRUModule | None = None,
    ) -> None:
        super().__init__()
        self.core = core
        self.gru = gru
        self.data_keys = [unravel_key(k) for k in data_keys]
        self.out_key = unravel_key(out_key)
        in_keys = list(self.data_keys)
        out_keys = [self.out_key]
        if gru is not None:
            if not isinstance(core, SigmaEncoder) or core.variant != "gru":
                raise ValueError("a GRU goes with a SigmaEncoder of variant 'gru'")
            in_keys += [gru.in_keys[1], gru.in_keys[2]]
            out_keys += [gru.in_keys[0], *gru.out_keys]
        self.in_keys = in_keys
        self.out_keys = out_keys

    def _gru_step(self, tensordict: TensorDictBase, frame: torch.Tensor) -> None:
        """One GRU step, torchrl's step mode (hidden state zeroed where ``is_init``) without its
        ``is_init.any()`` host read: the zeroing is a ``where``."""
        gru = self.gru.gru
        hidden_key, init_key = self.gru.in_keys[1], self.gru.in_keys[2]
        batch = frame.shape[:-1]
        hidden = tensordict.get(hidden_key, None)
        if hidden is None:
            hidden = frame.new_zeros(*batch, gru.num_layers, gru.hidden_size)
        else:
            hidden = torch.where(tensordict.get(init_key)[..., None], 0.0, hidden)
        out, hidden = gru(frame.reshape(-1, 1, frame.shape[-1]),
                          hidden.reshape(-1, gru.num_layers, gru.hidden_size).transpose(0, 1).contiguous())
        tensordict.set(self.gru.out_keys[0], out.reshape(*batch, gru.hidden_size))
        tensordict.set(self.gru.out_keys[1], hidden.transpose(0, 1).reshape(*batch, gru.num_layers, gru.hidden_size))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensors = [tensordict.get(k) for k in self.data_keys]
        if self.gru is not None:
            frame = tensors[1][..., -1, :]
            tensordict.set(self.gru.in_keys[0], frame)
            if self.gru.recurrent_mode:
                self.gru(tensordict)
            else:
                self._gru_step(tensordict, frame)
            tensors.insert(2, tensordict.get(self.gru.out_keys[0]))
        tensordict.set(self.out_key, self.core(*tensors))
        return tensordict

"""Running observation normalisation as a TensorDict module.

:class:`ObsNormalizer` keeps a running mean / variance / count per observation key and writes
the normalised value beside the raw one, under ``(out_prefix, *key)`` (``("obs_norm", key)`` by
default). The raw observation is never overwritten: the rollout stores raw observations and
the PPO loss re-runs the actor (normaliser included) on them, with the statistics of the time
of the loss.

Statistics are per feature: a key of feature size ``F`` may arrive as ``[*B, F]`` or as a
window ``[*B, T, F]``; every leading element (batch and time alike) counts as one sample.

Reads:  ``in_keys`` (raw observations, nested keys allowed).
Writes: ``out_keys`` = ``[(out_prefix, *key) for key in in_keys]``.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> norm = ObsNormalizer({"proprio": 4, "sigma_short": 21})
    >>> td = TensorDict(proprio=torch.randn(8, 4) * 3 + 1,
    ...                 sigma_short=torch.randn(8, 5, 21), batch_size=[8])
    >>> norm.update(td)          # once per iteration, on the collected batch
    >>> td = norm(td)
    >>> td["obs_norm", "proprio"].shape, td["obs_norm", "sigma_short"].shape
    (torch.Size([8, 4]), torch.Size([8, 5, 21]))
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn

__all__ = ["RunningMeanVar", "ObsNormalizer", "norm_key"]


def norm_key(key: NestedKey, prefix: str = "obs_norm") -> tuple[str, ...]:
    """The key under which the normalised value of ``key`` is written."""
    key = unravel_key(key)
    return (prefix, *key) if isinstance(key, tuple) else (prefix, key)


def _module_name(key: NestedKey) -> str:
    key = unravel_key(key)
    parts = key if isinstance(key, tuple) else (key,)
    return "/".join(parts).replace(".", "_")


def _distributed() -> bool:
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


class RunningMeanVar(nn.Module):
    """Running per-feature mean and (population) variance of a stream of batches.

    Buffers (all in ``state_dict``): ``mean`` and ``var`` (float64, shape ``feature_shape``)
    and ``count`` (int64 scalar). Before the first update ``mean = 0`` and ``var = 1``, so
    :meth:`normalize` is the identity.

    :meth:`update` merges the statistics of a whole batch ``[*, *feature_shape]`` at once
    with Chan et al.'s parallel formula, in place (the buffers keep their storage, so views
    held elsewhere, e.g. by a functional loss, see the new values) and without a host sync.

    Args:
        feature_shape: trailing shape the statistics are kept for (usually ``(F,)``).
        eps: added to the variance before the square root.
        clip: if given, the normalised value is clamped to ``[-clip, clip]``.
    """

    def __init__(
        self,
        feature_shape: int | Sequence[int],
        *,
        eps: float = 1e-6,
        clip: float | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if isinstance(feature_shape, int):
            feature_shape = (feature_shape,)
        self.feature_shape = torch.Size(feature_shape)
        if len(self.feature_shape) == 0 or any(int(s) <= 0 for s in self.feature_shape):
            raise ValueError(f"feature_shape must be non-empty and positive, got {tuple(feature_shape)}")
        if eps <= 0:
            raise ValueError(f"eps must be > 0, got {eps}")
        if clip is not None and clip <= 0:
            raise ValueError(f"clip must be > 0 or None, got {clip}")
        self.eps = float(eps)
        self.clip = None if clip is None else float(clip)
        self.frozen = False
        kw = dict(dtype=torch.float64, device=device)
        self.register_buffer("mean", torch.zeros(self.feature_shape, **kw))
        self.register_buffer("var", torch.ones(self.feature_shape, **kw))
        self.register_buffer("count", torch.zeros((), dtype=torch.int64, device=device))

    def _check(self, x: torch.Tensor) -> None:
        nf = len(self.feature_shape)
        if x.shape[x.ndim - nf :] != self.feature_shape:
            raise ValueError(
                f"expected trailing shape {tuple(self.feature_shape)}, got tensor of shape {tuple(x.shape)}"
            )

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merges the batch ``x`` of shape ``[*, *feature_shape]`` into the statistics."""
        if self.frozen:
            return
        self._check(x)
        x = x.detach().reshape(-1, *self.feature_shape).to(torch.float64)
        n_b = x.shape[0]
        if n_b == 0:
            return
        var_b, mean_b = torch.var_mean(x, dim=0, correction=0)
        if _distributed():
            # Batch moments of every rank merged, so all ranks keep identical statistics.
            flat = torch.cat([x.new_tensor([float(n_b)]), mean_b.reshape(-1) * n_b,
                              (var_b + mean_b.square()).reshape(-1) * n_b])
            torch.distributed.all_reduce(flat)
            k = mean_b.numel()
            n_b = flat[0]
            mean_b = (flat[1:1 + k] / n_b).reshape(mean_b.shape)
            var_b = (flat[1 + k:] / n_b).reshape(var_b.shape) - mean_b.square()
        n_a = self.count.to(torch.float64)
        tot = n_a + n_b
        delta = mean_b - self.mean
        w_b = n_b / tot
        m2 = self.var * n_a + var_b * n_b + delta.square() * (n_a * w_b)
        self.mean.add_(delta * w_b)
        self.var.copy_(m2 / tot)
        self.count.add_(torch.as_tensor(n_b).round().to(torch.int64))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - mean) / sqrt(var + eps)``, computed in ``x.dtype``; optional clamp."""
        mean = self.mean.to(x.dtype)
        inv_std = torch.rsqrt(self.var + self.eps).to(x.dtype)
        y = (x - mean) * inv_std
        if self.clip is not None:
            y = y.clamp(-self.clip, self.clip)
        return y

    def extra_repr(self) -> str:
        return f"feature_shape={tuple(self.feature_shape)}, eps={self.eps}, clip={self.clip}"


class ObsNormalizer(TensorDictModuleBase):
    """Per-key running normalisation of observations (a TensorDict module).

    Args:
        feature_shapes: mapping from observation key (nested keys as tuples) to the feature
            shape its statistics are kept for; an int ``F`` means ``(F,)``. Windowed keys
            ``[*B, T, F]`` take ``F`` only: their statistics are shared over ``T``.
        out_prefix: normalised values are written to ``(out_prefix, *key)``.
        eps: added to the variance before the square root.
        clip: clamp of the normalised value; ``None`` (default) clips nothing.

    Methods:
        ``forward(td)``: writes the normalised keys; the statistics do not change.
        ``update(td)``: merges the raw ``in_keys`` of a (collected) batch into the statistics,
            every leading dimension counting as samples; a no-op while ``frozen``.
        ``subset(keys)``: a normaliser over some of the keys that *shares* their statistics
            (the actor reads only its own keys, the critic its own plus privileged keys).

    The state (``mean``, ``var``, ``count`` per key) is in ``state_dict``, all plain tensors,
    so checkpoints load with ``torch.load(weights_only=True)``. ``frozen`` is a mode, not
    state: set it for evaluation.
    """

    def __init__(
        self,
        feature_shapes: Mapping[NestedKey, int | Sequence[int]],
        *,
        out_prefix: str = "obs_norm",
        eps: float = 1e-6,
        clip: float | None = None,
        device: torch.device | str | None = None,
        _stats: Mapping[NestedKey, RunningMeanVar] | None = None,
    ) -> None:
        super().__init__()
        keys = [unravel_key(k) for k in feature_shapes]
        if len(set(keys)) != len(keys):
            raise ValueError(f"duplicate keys in {keys}")
        if not keys:
            raise ValueError("ObsNormalizer needs at least one key")
        self.out_prefix = out_prefix
        self.in_keys = keys
        self.out_keys = [norm_key(k, out_prefix) for k in keys]
        self.stats = nn.ModuleDict()
        for key in keys:
            name = _module_name(key)
            if name in self.stats:
                raise ValueError(f"keys {keys} collide after sanitising ({name!r})")
            if _stats is not None:
                self.stats[name] = _stats[key]
            else:
                self.stats[name] = RunningMeanVar(feature_shapes[key], eps=eps, clip=clip, device=device)

    # -- access -------------------------------------------------------------------------
    def stat(self, key: NestedKey) -> RunningMeanVar:
        """The :class:`RunningMeanVar` of ``key``."""
        return self.stats[_module_name(key)]

    def subset(self, keys: Sequence[NestedKey]) -> ObsNormalizer:
        """A normaliser over ``keys`` (in that order) sharing this one's statistics."""
        keys = [unravel_key(k) for k in keys]
        missing = [k for k in keys if k not in self.in_keys]
        if missing:
            raise KeyError(f"keys {missing} are not normalised by this module (it has {self.in_keys})")
        stats = {k: self.stat(k) for k in keys}
        return ObsNormalizer(
            {k: tuple(s.feature_shape) for k, s in stats.items()}, out_prefix=self.out_prefix, _stats=stats
        )

    @property
    def frozen(self) -> bool:
        return all(s.frozen for s in self.stats.values())

    @frozen.setter
    def frozen(self, value: bool) -> None:
        for s in self.stats.values():
            s.frozen = bool(value)

    # -- tensordict API -----------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key, out_key in zip(self.in_keys, self.out_keys):
            tensordict.set(out_key, self.stat(key).normalize(tensordict.get(key)))
        return tensordict

    @torch.no_grad()
    def update(self, tensordict: TensorDictBase) -> None:
        """Merges the raw ``in_keys`` of ``tensordict`` into the statistics (no-op if frozen)."""
        for key in self.in_keys:
            self.stat(key).update(tensordict.get(key))

    def normalize(self, key: NestedKey, x: torch.Tensor) -> torch.Tensor:
        """Tensor API: normalises ``x`` with the statistics of ``key``."""
        return self.stat(key).normalize(x)

"""Actor and critic for PPO, built from a config: :func:`build_policy` and :func:`export_actor`.

Graph (every arrow a TensorDict; the normaliser is one module whose statistics both networks
share, each network runs it first, so neither ever reads stale normalised values from data)::

    actor  = ProbabilisticActor( normaliser[actor keys] -> EncoderModule -> head MLP -> loc, scale )
             -> TanhNormal(low, high) | IndependentNormal -> "action", "action_log_prob"
    critic = TensorDictSequential( normaliser[critic keys] -> EncoderModule -> ValueOperator(MLP) )
             -> "state_value"

Actor and critic have their own encoder (no shared weights). Both read the normalised keys
``("obs_norm", key)``; the raw keys stay untouched in the tensordict.

Config keys (plain dict or OmegaConf; defaults in :data:`DEFAULT_POLICY_CFG`; an unknown key
is an error):

================================  ===========================================================
``encoder``                       ``tcn`` (default) | ``mlp`` | ``gru`` | ``none`` | ``flat``
``actor_hidden``                  actor MLP sizes, [512, 256, 128]
``critic_hidden``                 critic MLP sizes, [512, 256, 128]
``activation``                    ``elu`` (also relu, tanh, silu, gelu, leaky_relu)
``tcn``                           ``{channels: [32,32,32], kernel_size: 5, dropout: 0.1,
                                  convs_per_block: 2, impl: auto}``; ``impl``: ``auto``
                                  (gemm on CUDA; on CPU last, conv for sequences) | ``conv``
                                  | ``gemm`` | ``last``, see :class:`siglona.modules.TCN`
``mlp_encoder_hidden``            long-window MLP of ``mlp``, [128, 32]
``short_encoder_hidden``          short-window MLP, [] = flatten (default)
``gru``                           ``{hidden_size: 32, num_layers: 1, backend: scan}``;
                                  ``backend``: torchrl ``GRUModule``'s ``recurrent_backend``
                                  for sequences, ``scan`` (resets by masking: no host reads,
                                  compilable) | ``pad`` (split at resets, cuDNN)
``distribution``                  ``tanh_normal`` (default; bounded to the action spec's
                                  low/high) | ``normal`` (IndependentNormal, unbounded)
``init_std``                      initial std of the state-independent scale (1.0); for
                                  ``tanh_normal`` it is the std before the tanh
``obs_keys``                      ``{proprio: proprio, short: sigma_short, long: sigma_long,
                                  critic: [critic_obs], flat: [policy_obs]}``; a nested key is
                                  a list of strings (``[agent, obs]``)
``normalize_obs``                 true
``normalizer``                    ``{eps: 1e-6, clip: null}``
================================  ===========================================================

``obs_keys.critic`` are extra (privileged) keys the critic concatenates to its input; for
``flat`` they *are* the critic input (``critic_obs`` holds everything the critic sees) unless
the list is empty, in which case the critic reads the actor's ``flat`` keys.

Using the parts in PPO:

- ``ClipPPOLoss(parts.actor, parts.critic)`` finds ``"action"`` and ``"action_log_prob"`` (the
  torchrl 0.14 default log-prob key, not ``"sample_log_prob"``) from the actor.
- ``parts.normalizer.update(batch)`` changes the policy: the stored log-probs were taken
  with the old statistics, so call it *after* the epochs of an iteration (before the next
  collection); called before the loss, the first-epoch ratio is no longer 1.
- Checkpoints: the statistics are buffers of both ``actor`` and ``critic`` state dicts.
- TCN dropout (table 6: 0.1) is active in ``train()`` mode only: collect in ``eval()`` or
  accept dropout noise in the ratio.
- ``gru``: add ``parts.primers`` to the env, collect with ``parts.rollout_policy``, run the
  loss *and* GAE under ``torchrl.modules.set_recurrent_mode(True)`` on ``[num_envs, T]``
  sequences (minibatches of whole env rows), and build GAE with ``deactivate_vmap=True``
  (the recurrent critic cannot be vmapped over root / next).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict.nn import (
    AddStateIndependentNormalScale,
    InteractionType,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torch import distributions as D
from torchrl.modules import GRUModule, IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions.continuous import SafeTanhTransform, _PatchedAffineTransform, _PatchedComposeTransform

from .encoders import (
    ENCODERS,
    EncoderModule,
    FlatEncoder,
    SigmaEncoder,
    make_gru_module,
    make_mlp,
    make_recurrent_primers,
)
from .normalizer import ObsNormalizer, RunningMeanVar, norm_key
from .tcn import TCN

__all__ = [
    "DEFAULT_POLICY_CFG",
    "PolicyConfig",
    "DISTRIBUTIONS",
    "PolicyParts",
    "build_policy",
    "export_actor",
    "ExportedActor",
    "ActorHead",
    "BoundedTanhNormal",
]

DISTRIBUTIONS = ("tanh_normal", "normal")
GRU_BACKENDS = ("scan", "pad")
ACTOR_FEATURE_KEY = "actor_feature"
CRITIC_FEATURE_KEY = "critic_feature"
ACTOR_HIDDEN_KEY = "actor_gru_hidden"
CRITIC_HIDDEN_KEY = "critic_gru_hidden"

@dataclass
class TCNConfig:
    channels: list = field(default_factory=lambda: [32, 32, 32])
    kernel_size: int = 5
    dropout: float = 0.1
    convs_per_block: int = 2
    # how the TCN computes (the same network): auto, conv, gemm or last (siglona.modules.TCN); a
    # constructor argument for tests and benchmarks, not a config key
    impl: str = "auto"


@dataclass
class GRUConfig:
    hidden_size: int = 32
    num_layers: int = 1
    # torchrl GRUModule's recurrent_backend for sequences: scan (resets by masking, no host reads,
    # compilable) or pad (split at resets, cuDNN); a constructor argument, not a config key
    backend: str = "scan"


@dataclass
class ObsKeysConfig:
    # each a key: a string or a list of strings (a nested key)
    proprio: Any = "proprio"
    short: Any = "sigma_short"
    long: Any = "sigma_long"
    critic: Any = field(default_factory=lambda: ["critic_obs"])
    flat: Any = field(default_factory=lambda: ["policy_obs"])


@dataclass
class NormalizerConfig:
    eps: float = 1e-6
    clip: float | None = None


@dataclass
class PolicyConfig:
    """The ``policy`` config group (keys in the module docstring); every value is checked when
    the config is made (:func:`resolve_policy_cfg` turns it into the builder's dict)."""

    encoder: str = "tcn"
    actor_hidden: list = field(default_factory=lambda: [512, 256, 128])
    critic_hidden: list = field(default_factory=lambda: [512, 256, 128])
    activation: str = "elu"
    tcn: TCNConfig = field(default_factory=TCNConfig)
    mlp_encoder_hidden: list = field(default_factory=lambda: [128, 32])
    short_encoder_hidden: list = field(default_factory=list)
    gru: GRUConfig = field(default_factory=GRUConfig)
    distribution: str = "tanh_normal"
    init_std: float = 1.0
    obs_keys: ObsKeysConfig = field(default_factory=ObsKeysConfig)
    normalize_obs: bool = True
    normalizer: NormalizerConfig = field(default_factory=NormalizerConfig)

    def __post_init__(self):
        _validate(dataclasses.asdict(self))


# ---------------------------------------------------------------------------------------
# config
# ---------------------------------------------------------------------------------------
def _to_plain(cfg: Any) -> Any:
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(cfg, (DictConfig, ListConfig)):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    if isinstance(cfg, Mapping):
        return {k: _to_plain(v) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple)):
        return [_to_plain(v) for v in cfg]
    return cfg


def _check_sizes(cfg: Mapping, name: str, allow_empty: bool = True) -> list[int]:
    path = name.split(".")
    value = cfg
    for p in path:
        value = value[p]
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name!r} must be a list of positive ints, got {value!r}")
    if not allow_empty and not value:
        raise ValueError(f"{name!r} must not be empty")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ValueError(f"{name}[{i}] must be a positive int, got {v!r}")
    return [int(v) for v in value]


def _check_pos_int(cfg: Mapping, name: str) -> int:
    a, b = name.split(".") if "." in name else (name, None)
    v = cfg[a] if b is None else cfg[a][b]
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise ValueError(f"{name!r} must be a positive int, got {v!r}")
    return int(v)


def _as_key(value: Any, name: str) -> NestedKey:
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, str) for v in value):
        return unravel_key(tuple(value))
    raise ValueError(f"{name!r} must be a key (a string or a list of strings), got {value!r}")


def _as_key_list(value: Any, name: str) -> list[NestedKey]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name!r} must be a list of keys, got {value!r}")
    return [_as_key(v, f"{name}[{i}]") for i, v in enumerate(value)]


def resolve_policy_cfg(cfg: Any) -> dict:
    """The builder's dict of ``cfg`` (a :class:`PolicyConfig`, a mapping or an OmegaConf node over
    the defaults), validated: a ValueError naming the key (``policy.tcn.kernal``) otherwise."""
    from siglona.config import from_dict

    if not isinstance(cfg, PolicyConfig):
        user = _to_plain(cfg) if cfg is not None else {}
        if not isinstance(user, Mapping):
            raise ValueError(f"policy cfg must be a mapping, got {type(cfg).__name__}")
        groups = {f.name for f in dataclasses.fields(PolicyConfig) if dataclasses.is_dataclass(f.type)
                  or f.name in ("tcn", "gru", "obs_keys", "normalizer")}
        cfg = from_dict(PolicyConfig, {k: v for k, v in user.items() if not (k in groups and v is None)}, "policy")
    return _validate(dataclasses.asdict(cfg))


def _validate(c: dict) -> dict:
    """Checks the builder's dict ``c`` (ValueError naming the key) and turns its keys into
    tensordict keys; returns it."""
    if c["encoder"] not in ENCODERS:
        raise ValueError(f"'encoder' must be one of {ENCODERS}, got {c['encoder']!r}")
    if c["distribution"] not in DISTRIBUTIONS:
        raise ValueError(f"'distribution' must be one of {DISTRIBUTIONS}, got {c['distribution']!r}")
    for name in ("actor_hidden", "critic_hidden", "short_encoder_hidden"):
        _check_sizes(c, name)
    _check_sizes(c, "tcn.channels", allow_empty=False)
    _check_sizes(c, "mlp_encoder_hidden", allow_empty=False)
    for name in ("tcn.kernel_size", "tcn.convs_per_block", "gru.hidden_size", "gru.num_layers"):
        _check_pos_int(c, name)
    if c["gru"]["backend"] not in GRU_BACKENDS:
        raise ValueError(f"'gru.backend' must be one of {GRU_BACKENDS}, got {c['gru']['backend']!r}")
    if c["tcn"]["impl"] not in TCN.IMPLS:
        raise ValueError(f"'tcn.impl' must be one of {TCN.IMPLS}, got {c['tcn']['impl']!r}")
    d = c["tcn"]["dropout"]
    if isinstance(d, bool) or not isinstance(d, (int, float)) or not 0.0 <= d < 1.0:
        raise ValueError(f"'tcn.dropout' must be in [0, 1), got {d!r}")
    s = c["init_std"]
    if isinstance(s, bool) or not isinstance(s, (int, float)) or not s > 0:
        raise ValueError(f"'init_std' must be > 0, got {s!r}")
    e = c["normalizer"]["eps"]
    if isinstance(e, bool) or not isinstance(e, (int, float)) or not e > 0:
        raise ValueError(f"'normalizer.eps' must be > 0, got {e!r}")
    cl = c["normalizer"]["clip"]
    if cl is not None and (isinstance(cl, bool) or not isinstance(cl, (int, float)) or not cl > 0):
        raise ValueError(f"'normalizer.clip' must be > 0 or null, got {cl!r}")
    if not isinstance(c["normalize_obs"], bool):
        raise ValueError(f"'normalize_obs' must be a bool, got {c['normalize_obs']!r}")
    ok = c["obs_keys"]
    ok["proprio"] = _as_key(ok["proprio"], "obs_keys.proprio")
    ok["short"] = _as_key(ok["short"], "obs_keys.short")
    ok["long"] = _as_key(ok["long"], "obs_keys.long")
    ok["critic"] = _as_key_list(ok["critic"], "obs_keys.critic")
    ok["flat"] = _as_key_list(ok["flat"], "obs_keys.flat")
    if c["encoder"] == "flat" and not ok["flat"]:
        raise ValueError("'obs_keys.flat' must not be empty for encoder 'flat'")
    return c



# the builder's dict of the defaults
DEFAULT_POLICY_CFG: dict[str, Any] = dataclasses.asdict(PolicyConfig())

# ---------------------------------------------------------------------------------------
# shapes
# ---------------------------------------------------------------------------------------
def _spec_shape(observation_spec: Any, key: NestedKey, ndim: int) -> tuple[int, ...]:
    """Trailing ``ndim`` dims of ``key``'s shape (spec batch dims, if any, are dropped)."""
    key = unravel_key(key)
    if isinstance(observation_spec, Mapping):
        shape = observation_spec.get(key)
        if shape is None and isinstance(key, tuple):
            shape = observation_spec.get(".".join(key))
        if shape is None:
            raise KeyError(f"observation key {key!r} not in the given shapes {list(observation_spec)}")
        shape = getattr(shape, "shape", shape)
    else:
        try:
            shape = observation_spec[key].shape
        except KeyError:
            raise KeyError(f"observation key {key!r} not in the observation spec") from None
    shape = tuple(int(s) for s in (shape if isinstance(shape, (tuple, list, torch.Size)) else (shape,)))
    if len(shape) < ndim:
        raise ValueError(f"observation {key!r} has shape {shape}, expected at least {ndim} dims")
    return shape[len(shape) - ndim :]


def _action_bounds(action_spec: Any, device: Any) -> tuple[torch.Tensor, torch.Tensor]:
    space = getattr(action_spec, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None:
        raise ValueError("distribution 'tanh_normal' needs a bounded action spec (with space.low / space.high)")
    low = torch.as_tensor(low, dtype=torch.float32).reshape(-1, action_spec.shape[-1])
    high = torch.as_tensor(high, dtype=torch.float32).reshape(-1, action_spec.shape[-1])
    # a batched env's spec repeats the bounds over its batch dims: keep one row
    if not (torch.equal(low, low[:1].expand_as(low)) and torch.equal(high, high[:1].expand_as(high))):
        raise ValueError("action bounds differ across the spec's batch dims; per-env bounds are not supported")
    low, high = low[0], high[0]
    if not bool((high > low).all()):
        raise ValueError(f"action spec: high must be > low, got low={low.tolist()} high={high.tolist()}")
    if device is not None:
        low, high = low.to(device), high.to(device)
    return low, high


class BoundedTanhNormal(TanhNormal):
    """torchrl's ``TanhNormal`` for bounds fixed when the policy is built, without host syncs.

    ``TanhNormal.__init__`` reads ``(high > low).all()`` and ``(high != 1).any()`` back to the
    host on every construction, i.e. twice per collection step and per loss minibatch on CUDA.
    Here the bounds are checked once (:func:`_action_bounds`) and the distribution is built the
    same way as torchrl builds it for non-trivial bounds: a (safe) tanh, then the affine map of
    ``[-1, 1]`` onto ``[low, high]``.
    """

    def __init__(self, loc, scale, low, high, upscale=5.0, event_dims=None, tanh_loc=False, safe_tanh=True):
        self.non_trivial_max = self.non_trivial_min = True
        self.tanh_loc = tanh_loc
        self._event_dims = min(1, loc.ndim) if event_dims is None else event_dims
        self.device = loc.device
        self.upscale = upscale
        self.low, self.high = low, high
        tanh = SafeTanhTransform() if safe_tanh else D.TanhTransform()
        self._t = _PatchedComposeTransform([tanh, _PatchedAffineTransform(loc=(high + low) / 2, scale=(high - low) / 2)])
        self.update(loc, scale)


# ---------------------------------------------------------------------------------------
# modules
# ---------------------------------------------------------------------------------------
class ActorHead(nn.Module):
    """Actor MLP: feature -> ``loc`` (the last layer starts small: actions near the centre)
    and a state-independent ``scale = exp(log_std)`` initialised to ``init_std``."""

    def __init__(self, in_features: int, hidden: Sequence[int], action_dim: int, activation: str, init_std: float):
        super().__init__()
        self.mlp = make_mlp(in_features, hidden, activation, out_features=action_dim)
        last = self.mlp[-1]
        with torch.no_grad():
            last.weight.mul_(0.01)
            last.bias.zero_()
        self.scale = AddStateIndependentNormalScale(action_dim, scale_mapping="exp", init_value=math.log(init_std))

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # float32 out under autocast (the speed plan's bf16 update), so that log-probabilities and PPO's ratio stay exact
        return self.scale(self.mlp(feature).float())


class Float32(nn.Module):
    """``x.float()``: the last layer of a value MLP, float32 out under autocast (a no-op otherwise)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.float()


@dataclass
class PolicyParts:
    """What :func:`build_policy` returns.

    Attributes:
        actor: ``ProbabilisticActor`` writing ``"action"``, ``"loc"``, ``"scale"`` and
            ``"action_log_prob"`` (``log_prob_key``).
        critic: ``TensorDictSequential`` (normaliser, encoder, ``ValueOperator``) writing
            ``"state_value"``.
        normalizer: the shared :class:`ObsNormalizer` over all keys either network reads (call
            ``normalizer.update(batch)`` once per iteration), or None.
        primers: transforms the env needs (``InitTracker`` + ``TensorDictPrimer``s for ``gru``,
            empty otherwise); append them to the env (``make_primers()`` for further envs).
        recurrent: whether the networks are recurrent (run the loss and value estimation
            under ``torchrl.modules.set_recurrent_mode(True)`` on ``[B, T]`` sequences).
        rollout_policy: the module the collector should run: the actor, or for ``gru`` the
            actor followed by the critic's normaliser and encoder, so that the critic's hidden
            state is carried through the rollout as well (its value head does not run).
        actor_in_keys: raw observation keys the actor reads, the input order of
            :func:`export_actor`.
        log_prob_key: ``"action_log_prob"`` (torchrl 0.14's default).
    """

    actor: ProbabilisticActor
    critic: TensorDictModuleBase
    normalizer: ObsNormalizer | None
    primers: list = field(default_factory=list)
    recurrent: bool = False
    rollout_policy: TensorDictModuleBase | None = None
    actor_in_keys: list = field(default_factory=list)
    log_prob_key: NestedKey = "action_log_prob"
    cfg: dict = field(default_factory=dict)

    def make_primers(self) -> list:
        """Fresh copies of ``primers`` (a transform has one parent: one list per env)."""
        return [t.clone() for t in self.primers]


def _build_encoder(
    c: dict,
    role: str,
    data_keys: list,
    read_keys: list,
    shapes: dict,
    extra_keys: list,
    device: Any,
) -> tuple[EncoderModule, GRUModule | None]:
    variant = c["encoder"]
    ok = c["obs_keys"]
    out_key = ACTOR_FEATURE_KEY if role == "actor" else CRITIC_FEATURE_KEY
    if variant == "flat":
        core = FlatEncoder([shapes[k][-1] for k in data_keys])
        return EncoderModule(core, read_keys, out_key), None
    gru = None
    recurrent_dim = None
    if variant == "gru":
        recurrent_dim = c["gru"]["hidden_size"]
        gru = make_gru_module(
            shapes[ok["short"]][-1],
            recurrent_dim,
            in_key=f"{role}_gru_in",
            out_key=f"{role}_gru_out",
            hidden_key=ACTOR_HIDDEN_KEY if role == "actor" else CRITIC_HIDDEN_KEY,
            num_layers=c["gru"]["num_layers"],
            backend=c["gru"]["backend"],
            device=device,
        )
    core = SigmaEncoder(
        variant,
        proprio_dim=shapes[ok["proprio"]][-1],
        short_shape=shapes[ok["short"]],
        long_shape=shapes.get(ok["long"]) if variant in ("tcn", "mlp") else None,
        extra_dims=[shapes[k][-1] for k in extra_keys],
        activation=c["activation"],
        tcn_channels=c["tcn"]["channels"],
        tcn_kernel_size=c["tcn"]["kernel_size"],
        tcn_dropout=float(c["tcn"]["dropout"]),
        tcn_convs_per_block=c["tcn"]["convs_per_block"],
        tcn_impl=c["tcn"]["impl"],
        mlp_hidden=c["mlp_encoder_hidden"],
        short_hidden=c["short_encoder_hidden"],
        recurrent_dim=recurrent_dim,
    )
    return EncoderModule(core, read_keys, out_key, gru=gru), gru


def build_policy(
    cfg: Any,
    action_spec: Any,
    observation_spec: Any,
    *,
    device: torch.device | str | None = None,
) -> PolicyParts:
    """Builds actor, critic, shared normaliser and env primers from ``cfg``.

    Args:
        cfg: policy config (see the module docstring), dict or OmegaConf.
        action_spec: the env's action spec (``env.action_spec``, batch dims allowed); bounded
            for ``tanh_normal``. Its last dim is the action size.
        observation_spec: the env's observation spec (a torchrl ``Composite``, batch dims
            allowed) or a mapping ``key -> shape``. Windows are read as their last two dims
            ``(T, F)``, vector keys as their last dim.
        device: where parameters, buffers and action bounds live.
    """
    c = resolve_policy_cfg(cfg)
    variant = c["encoder"]
    ok = c["obs_keys"]

    # --- which raw keys each network reads, in the core's input order --------------------
    shapes: dict = {}
    if variant == "flat":
        actor_keys = list(ok["flat"])
        critic_keys = list(ok["critic"]) or list(ok["flat"])
        actor_extra: list = []
        critic_extra: list = []
        for k in {*actor_keys, *critic_keys}:
            shapes[k] = _spec_shape(observation_spec, k, 1)
    else:
        shapes[ok["proprio"]] = _spec_shape(observation_spec, ok["proprio"], 1)
        shapes[ok["short"]] = _spec_shape(observation_spec, ok["short"], 2)
        base = [ok["proprio"], ok["short"]]
        if variant in ("tcn", "mlp"):
            shapes[ok["long"]] = _spec_shape(observation_spec, ok["long"], 2)
            base.append(ok["long"])
        actor_extra = []
        critic_extra = [k for k in ok["critic"]]
        for k in critic_extra:
            shapes[k] = _spec_shape(observation_spec, k, 1)
        actor_keys = base
        critic_keys = base + critic_extra
    for keys in (actor_keys, critic_keys):
        if len(set(keys)) != len(keys):
            raise ValueError(f"'obs_keys' lists a key twice: {keys}")

    # --- normaliser ------------------------------------------------------------------------
    normalizer = None
    if c["normalize_obs"]:
        all_keys = list(dict.fromkeys([*actor_keys, *critic_keys]))
        normalizer = ObsNormalizer(
            {k: (shapes[k][-1],) for k in all_keys},
            eps=float(c["normalizer"]["eps"]),
            clip=None if c["normalizer"]["clip"] is None else float(c["normalizer"]["clip"]),
            device=device,
        )

    def read(keys):
        return [norm_key(k) for k in keys] if normalizer is not None else list(keys)

    # --- actor -------------------------------------------------------------------------------
    action_dim = int(action_spec.shape[-1])
    actor_enc, actor_gru = _build_encoder(c, "actor", actor_keys, read(actor_keys), shapes, actor_extra, device)
    head = ActorHead(actor_enc.core.out_features, c["actor_hidden"], action_dim, c["activation"], float(c["init_std"]))
    actor_modules = [] if normalizer is None else [normalizer.subset(actor_keys)]
    actor_modules += [actor_enc, TensorDictModule(head, in_keys=[ACTOR_FEATURE_KEY], out_keys=["loc", "scale"])]
    if c["distribution"] == "tanh_normal":
        low, high = _action_bounds(action_spec, device)
        dist_class, dist_kwargs = BoundedTanhNormal, {"low": low, "high": high}
    else:
        dist_class, dist_kwargs = IndependentNormal, {}
    actor = ProbabilisticActor(
        TensorDictSequential(*actor_modules),
        in_keys=["loc", "scale"],
        out_keys=["action"],
        spec=action_spec,
        distribution_class=dist_class,
        distribution_kwargs=dist_kwargs,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )

    # --- critic ------------------------------------------------------------------------------
    critic_enc, critic_gru = _build_encoder(
        c, "critic", critic_keys, read(critic_keys), shapes, critic_extra, device
    )
    value_net = make_mlp(critic_enc.core.out_features, c["critic_hidden"], c["activation"], out_features=1)
    value_net.append(Float32())  # no parameters: the state dict's keys stay those of the MLP
    critic_modules = [] if normalizer is None else [normalizer.subset(critic_keys)]
    critic_modules += [critic_enc, ValueOperator(value_net, in_keys=[CRITIC_FEATURE_KEY], out_keys=["state_value"])]
    critic = TensorDictSequential(*critic_modules)

    if device is not None:
        actor.to(device)
        critic.to(device)

    recurrent = variant == "gru"
    primers = make_recurrent_primers([actor_gru, critic_gru]) if recurrent else []
    # a recurrent critic must see every step too, to carry its hidden state through the rollout;
    # only its encoder runs (no "state_value" in the data: GAE stacks root and "next" entries)
    rollout_policy = TensorDictSequential(actor, TensorDictSequential(*critic_modules[:-1])) if recurrent else actor
    log_prob_key = actor.log_prob_keys[0]
    return PolicyParts(
        actor=actor,
        critic=critic,
        normalizer=normalizer,
        primers=primers,
        recurrent=recurrent,
        rollout_policy=rollout_policy,
        actor_in_keys=list(actor_keys),
        log_prob_key=log_prob_key,
        cfg=c,
    )


# ---------------------------------------------------------------------------------------
# export
# ---------------------------------------------------------------------------------------
class _GRUStep(nn.Module):
    """One step of an ``nn.GRU`` on ``x [*B, F]``, ``h [*B, L, H]`` -> ``(y [*B, H], h' [*B, L, H])``."""

    def __init__(self, gru: nn.GRU):
        super().__init__()
        self.gru = gru

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lead = x.shape[:-1]
        hs = h.shape[-2:]
        y, hn = self.gru(x.reshape(-1, 1, x.shape[-1]), h.reshape(-1, hs[0], hs[1]).transpose(0, 1).contiguous())
        return y[:, 0].reshape(*lead, hs[1]), hn.transpose(0, 1).reshape(*lead, hs[0], hs[1])


class ExportedActor(nn.Module):
    """Deterministic actor on plain tensors (normaliser + encoder + actor MLP + mean action).

    ``forward(*obs)`` takes the raw observations in the order of ``input_keys``
    (``[proprio, short]`` + ``[long]`` for tcn / mlp, or the flat keys) with any leading batch
    dims and returns the action ``[*B, A]``: ``low + (high - low) (tanh(loc) + 1) / 2`` for
    ``tanh_normal`` (exactly the TanhNormal's deterministic sample), ``loc`` for ``normal``.

    Recurrent (``gru``) actors take the hidden state last and return it too:
    ``forward(*obs, hidden) -> (action, hidden_next)``, ``hidden`` ``[*B, num_layers, H]``;
    pass zeros at an episode start (that is what ``is_init`` does in torchrl).

    Built by :func:`export_actor` from copies of the weights (a snapshot in eval mode);
    ``torch.jit.trace`` it with example inputs of the deployment batch shape.
    """

    def __init__(
        self,
        input_keys: Sequence[NestedKey],
        stats: Sequence[RunningMeanVar] | None,
        core: nn.Module,
        head_mlp: nn.Module,
        gru: nn.GRU | None,
        low: torch.Tensor | None,
        high: torch.Tensor | None,
    ):
        super().__init__()
        self.input_keys = [unravel_key(k) for k in input_keys]
        self.stats = nn.ModuleList(stats) if stats is not None else None
        self.core = core
        self.head = head_mlp
        self.gru = _GRUStep(gru) if gru is not None else None
        self.recurrent = gru is not None
        self.bounded = low is not None
        if low is not None:
            self.register_buffer("mid", (high + low) / 2)
            self.register_buffer("half_range", (high - low) / 2)

    def forward(self, *inputs: torch.Tensor):
        n = len(self.input_keys)
        if len(inputs) != n + int(self.recurrent):
            raise ValueError(f"expected {n + int(self.recurrent)} tensors ({self.input_keys}"
                             f"{' + hidden' if self.recurrent else ''}), got {len(inputs)}")
        obs = list(inputs[:n])
        if self.stats is not None:
            obs = [s.normalize(x) for s, x in zip(self.stats, obs)]
        hidden = None
        if self.gru is not None:
            y, hidden = self.gru(obs[1][..., -1, :], inputs[n])
            obs.insert(2, y)
        loc = self.head(self.core(*obs))
        if self.bounded:
            lim = 1.0 - torch.finfo(loc.dtype).resolution
            action = self.mid + self.half_range * loc.tanh().clamp(-lim, lim)
        else:
            action = loc
        if hidden is not None:
            return action, hidden
        return action


def _find(module: nn.Module, cls: type) -> list:
    return [m for m in module.modules() if isinstance(m, cls)]


def export_actor(actor: ProbabilisticActor) -> ExportedActor:
    """A plain, deterministic ``nn.Module`` copy of an actor made by :func:`build_policy`.

    See :class:`ExportedActor` for the input order (``exported.input_keys``) and outputs.
    The copy is in eval mode (TCN dropout off) and shares no storage with ``actor``.
    """
    encoders = _find(actor, EncoderModule)
    heads = _find(actor, ActorHead)
    if len(encoders) != 1 or len(heads) != 1:
        raise ValueError("export_actor expects an actor built by siglona.modules.build_policy")
    enc, head = encoders[0], heads[0]
    norms = [m for m in actor.modules() if isinstance(m, ObsNormalizer)]
    if norms:
        norm = norms[0]
        prefix = norm.out_prefix
        input_keys = [k[1:] if len(k) > 2 else k[1] for k in enc.data_keys]
        if [norm_key(k, prefix) for k in input_keys] != list(enc.data_keys):
            raise ValueError("the actor's encoder does not read the normaliser's outputs")
        stats = [copy.deepcopy(norm.stat(k)) for k in input_keys]
    else:
        input_keys, stats = list(enc.data_keys), None
    dist_module = actor.module[-1]
    dist_class = dist_module.distribution_class
    if issubclass(dist_class, TanhNormal):
        kw = dist_module.distribution_kwargs
        low = torch.as_tensor(kw.get("low", -1.0), dtype=torch.float32).clone()
        high = torch.as_tensor(kw.get("high", 1.0), dtype=torch.float32).clone()
        if kw.get("tanh_loc", False):
            raise ValueError("export_actor does not support TanhNormal(tanh_loc=True)")
    elif dist_class is IndependentNormal:
        low = high = None
    else:
        raise ValueError(f"export_actor: unsupported distribution {dist_class.__name__}")
    gru = copy.deepcopy(enc.gru.gru) if enc.gru is not None else None
    if gru is not None and not isinstance(gru, nn.GRU):
        raise ValueError("export_actor needs the cuDNN-style nn.GRU (not python_based)")
    exported = ExportedActor(
        input_keys, stats, copy.deepcopy(enc.core), copy.deepcopy(head.mlp), gru, low, high
    )
    param = next(actor.parameters())
    return exported.to(param.device).eval()

"""Networks: observation normaliser, TCN, dual-horizon encoders, actor / critic for PPO."""

from .encoders import (
    ENCODERS,
    EncoderModule,
    FlatEncoder,
    SigmaEncoder,
    ZeroStatePrimer,
    make_gru_module,
    make_mlp,
    make_recurrent_primers,
)
from .normalizer import ObsNormalizer, RunningMeanVar, norm_key
from .policy import (
    DEFAULT_POLICY_CFG,
    PolicyConfig,
    DISTRIBUTIONS,
    ActorHead,
    BoundedTanhNormal,
    ExportedActor,
    PolicyParts,
    build_policy,
    export_actor,
    resolve_policy_cfg,
)
from .tcn import TCN, TemporalBlock, make_activation

__all__ = [
    "ENCODERS",
    "DISTRIBUTIONS",
    "DEFAULT_POLICY_CFG",
    "PolicyConfig",
    "ActorHead",
    "BoundedTanhNormal",
    "EncoderModule",
    "ExportedActor",
    "FlatEncoder",
    "ObsNormalizer",
    "PolicyParts",
    "RunningMeanVar",
    "SigmaEncoder",
    "TCN",
    "TemporalBlock",
    "ZeroStatePrimer",
    "build_policy",
    "export_actor",
    "make_activation",
    "make_gru_module",
    "make_mlp",
    "make_recurrent_primers",
    "norm_key",
    "resolve_policy_cfg",
]

"""The speed plan: which parts of a run are compiled, CUDA-graphed, Warp-kernelled or bf16.

One config key chooses it, ``speed``:

* ``auto`` (default): the fastest form every part has on this device. On CUDA with a
  feed-forward policy that is the whole fast path: the collection of a batch and the PPO update
  each replayed as one CUDA graph (:mod:`siglona.rl.graphed`, :mod:`siglona.rl.update_graph`),
  partial resets without host reads whose object view and Sigma Points skip the worlds not
  reset, the step's view and Sigma Point moments as Warp kernels, the task step, the reset, the
  controller step, the perception transforms, the policy call and the loss through
  ``torch.compile``, and the loss's forward in bf16. Where a part cannot run (a CPU, a recurrent
  policy, several processes) it runs eagerly, and :func:`resolve_speed` says so once.
* ``eager``: everything eagerly, in float32 (debugging, equivalence tests).

:func:`resolve_speed` turns (speed, device, policy kind, world size) into a frozen
:class:`SpeedPlan` once per run; the env, the transforms, the collector and the update read that
plan and nothing else. A part that fails at run time (a CUDA graph capture, a compiled function's
first call) falls back to its eager form with one warning that names it.
"""

from __future__ import annotations

import dataclasses
import sys
import warnings
from dataclasses import dataclass

import torch

from siglona.config import ConfigError

SPEEDS = ("auto", "eager")


@dataclass(frozen=True)
class SpeedPlan:
    """What runs fast. Every field off is the eager run; :func:`resolve_speed` fills it."""

    # physics: the ``decimation`` substeps captured as one CUDA graph (Warp; CUDA only)
    physics_graph: bool = False
    # torch.compile of the env's torch code: the task step after the physics, the reset's maths
    # (with TorchRL's merge of a partial reset), the low-level controller's step
    compile_task: bool = False
    compile_reset: bool = False
    compile_controller: bool = False
    # torch.compile of the perception transforms' steps (Sigma Points, noise, blind spot, history)
    compile_perception: bool = False
    # partial resets without host reads (every step over every world, merged by torch.where),
    # the reset's view and Sigma Points for the reset worlds only (Warp kernels), and the step's
    # view and Sigma Point moments as Warp kernels, one pass over the cloud each
    sync_free_reset: bool = False
    masked_reset: bool = False
    warp_perception: bool = False
    # the PPO loss (forward and backward) and GAE's critic calls through torch.compile
    compile_loss: bool = False
    # the collector's policy call through torch.compile
    compile_policy: bool = False
    # one CUDA graph for the collection of a batch / for the whole update
    cudagraph_rollout: bool = False
    cudagraph_update: bool = False
    # the loss's forward under torch.autocast(bfloat16); parameters, Adam, GAE and collection stay float32
    bf16: bool = False

    def __post_init__(self):
        if self.masked_reset and not self.sync_free_reset:
            raise ConfigError("SpeedPlan: masked_reset needs sync_free_reset (it resets every world each step)")
        if self.cudagraph_rollout and not self.sync_free_reset:
            raise ConfigError("SpeedPlan: cudagraph_rollout needs sync_free_reset (a graph cannot read the "
                              "reset mask on the host)")
        if self.cudagraph_update and not self.compile_loss:
            raise ConfigError("SpeedPlan: cudagraph_update needs compile_loss (TorchRL's eager loss reads the "
                              "entropy on the host)")

    def replace(self, **changes) -> SpeedPlan:
        return dataclasses.replace(self, **changes)

    @property
    def warms_up(self) -> bool:
        """Whether a first call compiles (``compile_*``) or captures a CUDA graph (``cudagraph_*``)."""
        return any(getattr(self, f.name) for f in dataclasses.fields(self)
                   if f.name.startswith(("compile_", "cudagraph_")))

    def summary(self) -> str:
        """The parts that are on, in one line."""
        on = [f.name for f in dataclasses.fields(self) if getattr(self, f.name)]
        return ", ".join(on) if on else "everything eager"


EAGER = SpeedPlan()

# Everything on: what ``auto`` runs on CUDA with a feed-forward policy in one process.
FULL = SpeedPlan(physics_graph=True, compile_task=True, compile_reset=True, compile_controller=True,
                 compile_perception=True, sync_free_reset=True, masked_reset=True, warp_perception=True,
                 compile_loss=True, compile_policy=True, cudagraph_rollout=True, cudagraph_update=True,
                 bf16=True)

# What a recurrent (Enc-GRU) policy keeps of it: the env side. Its loss unrolls the GRU over whole
# sequences, which the rollout graph, the update graph and bf16 do not support, and the sync-free
# reset pays only inside the rollout graph.
_RECURRENT_OFF = ("sync_free_reset", "masked_reset", "compile_loss", "compile_policy", "cudagraph_rollout",
                  "cudagraph_update", "bf16")

_said: set[str] = set()


def _say_once(message: str) -> None:
    """Warn once a process, at the first caller outside this module (``resolve_speed`` is reached
    directly or through ``plan_for``), so that the warning names the code that asked for the plan."""
    if message in _said:
        return
    _said.add(message)
    frame, level = sys._getframe(0), 1
    while frame is not None and frame.f_code.co_filename == __file__:
        frame, level = frame.f_back, level + 1
    warnings.warn(message, stacklevel=level)


def resolve_speed(speed: str, device, recurrent: bool = False, world_size: int = 1,
                  quiet: bool = False) -> SpeedPlan:
    """The plan of ``speed`` (``auto`` or ``eager``) for a run on ``device`` with a feed-forward
    (``recurrent=False``) or recurrent policy in ``world_size`` processes. Each part that ``auto``
    leaves eager here is named once in a warning (``quiet`` leaves the warning out)."""
    if speed not in SPEEDS:
        raise ConfigError(f"speed must be one of {', '.join(SPEEDS)}, got {speed!r}")
    if speed == "eager":
        return EAGER
    if torch.device(device).type != "cuda":
        # torch.compile on a CPU costs minutes of compiling for little gain, and CUDA graphs and
        # bf16 products need a GPU: a CPU run is the eager run
        if not quiet:
            _say_once(f"speed=auto on {device}: CUDA graphs, torch.compile and bf16 are for CUDA devices; "
                      "running eagerly")
        return EAGER
    plan = FULL
    if recurrent:
        plan = plan.replace(**{k: False for k in _RECURRENT_OFF})
        if not quiet:
            _say_once("speed=auto with a recurrent (gru) policy: the CUDA graphs of collection and update, the "
                      "compiled loss and policy call, bf16 and the sync-free reset are off (they need a "
                      "feed-forward policy); the env's compiled steps and Warp kernels stay on")
    if world_size > 1 and plan.cudagraph_update:
        plan = plan.replace(cudagraph_update=False)
        if not quiet:
            _say_once(f"speed=auto with {world_size} processes: the PPO update runs outside a CUDA graph (its "
                      "gradient all-reduce cannot be captured)")
    return plan


def recurrent_policy(cfg) -> bool:
    """Whether a run config's policy is recurrent (the Enc-GRU encoder)."""
    return (cfg.get("policy") or {}).get("encoder", "tcn") == "gru"


def plan_for(cfg, device, world_size: int = 1, quiet: bool = False) -> SpeedPlan:
    """:func:`resolve_speed` for a run config: its ``speed`` and its policy's encoder."""
    return resolve_speed(str(cfg.get("speed", "auto")), device, recurrent=recurrent_policy(cfg),
                         world_size=world_size, quiet=quiet)


# Keys through which a run config once chose speed parts one by one; a stored run config (the
# ``meta`` of a checkpoint) may still hold them, and the speed plan decides them now.
_LEGACY_KEYS = {
    "task": ("compile", "compile_mode", "compile_reset", "compile_controller"),
    "env": ("sync_free_reset", "masked_reset", "warp_perception"),
    "algo": ("compile", "compile_mode", "compile_policy", "cudagraph_policy", "cudagraph_rollout",
             "cudagraph_update", "amp"),
    "eval": ("compile_task",),
}


def without_speed_keys(config: dict) -> dict:
    """A copy of a stored run config without the per-part speed keys, whatever its age."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in config.items()}
    for group, keys in _LEGACY_KEYS.items():
        for key in keys:
            if isinstance(out.get(group), dict):
                out[group].pop(key, None)
    policy = out.get("policy")
    if isinstance(policy, dict):  # how the TCN and the GRU compute, not what
        out["policy"] = {k: ({kk: vv for kk, vv in v.items() if (k, kk) not in (("tcn", "impl"), ("gru", "backend"))}
                             if isinstance(v, dict) else v) for k, v in policy.items()}
    perception = out.get("perception")
    if isinstance(perception, dict):
        out["perception"] = {k: ({kk: vv for kk, vv in v.items() if kk != "compile"} if isinstance(v, dict) else v)
                             for k, v in perception.items()}
    return out

"""Collection replayed as one CUDA graph: ``GraphedCollector``.

A SigLoMa collector step is launch-bound on a GPU: dispatched eagerly, the GPU idles most of an
env step while the host dispatches a few hundred small kernels per step. ``GraphedCollector`` records one whole batch (``steps`` x [policy, ``step_and_maybe_reset``]
of a batched env, MuJoCo Warp physics included) as one CUDA graph once, and from then on each
batch is one graph replay: the host issues one launch per batch instead of thousands.

What a graph needs from the env, and how this module gets or checks it:

* **No host reads in the step path.** The env's partial resets must be the sync-free ones
  (the plan's ``sync_free_reset``, see :class:`siglona.envs.batched.SyncFreeReset`; they merge a
  reset without tensordict's host-made pads). The last warm-up batch runs as the capture will
  (on its stream, the physics as kernel launches) under torch's sync debug mode, so an op that
  still waits for the GPU is named there (and a stream's first-use setup, such as cuBLAS
  workspaces, happens outside the capture); a failed capture gives one warning that names the
  first error, and the collector runs eagerly.
* **Physics inside the capture.** :class:`siglona.envs.sim.WarpSim` launches its kernels, not its
  own Warp graphs, while torch captures (a graph cannot be launched into a capturing stream),
  Warp is told of the capture (``wp.capture_begin(external=True)``), and the solver loop runs as
  plain launches (``wp.capture_while`` would restart the capture under a new id, out of torch's
  allocator pool; :meth:`WarpSim.external_capture`).
* **Random draws.** Every CUDA ``torch.Generator`` reachable from the env and the policy is
  registered with the graph (``CUDAGraph.register_generator_state``), so each replay draws new
  numbers; the policy's sampling uses the default generator, which torch registers itself.
* **State across batches.** siglona's transforms keep their state functionally (``self.x =
  f(self.x)``): a new tensor each step. A graph replays the addresses of its capture, so the
  state it ends a batch with must be where the next replay starts reading. At capture,
  :func:`tensor_state` lists every tensor attribute reachable from the env and the policy; after
  the last step every attribute that the rollout rebound is copied back into the tensor it held
  before (captured too) and the attribute is set back to it. Containers of state must be
  updated in place: a dict or list of tensors that a step replaces turns the graph off. The
  collector keeps those tensors, and before each replay it hands in the state that eager use of
  the env or the policy rebound since the last batch (an eager step between batches: its values
  are copied into the captured tensors, and the attributes set back to them). Without that, the
  captured tensors could be freed and reused by other allocations while the graph still reads
  and writes them (an illegal memory access when a profiler steps the env eagerly between the
  capture and the replays).
* **Python state.** A Python number that the step changes (a ring index kept as an ``int``) would
  be frozen at its capture value, and so would a TensorDict attribute the step replaces. The
  eager warm-up batches compare every number attribute (and which TensorDicts are held) before
  and after; if one changed, the collector says so (naming it) and collects eagerly.

:meth:`GraphedCollector.rollout_eager` runs the same rollout (and the same state hand-over)
without a graph: on the CPU it stands in for the replay in tests, and it is what the collector
falls back to. A batch is a ``TensorDict`` ``[num_envs, steps]`` in the graph's own memory: the
next batch overwrites it, so clone what must outlive one iteration.
"""

from __future__ import annotations

import contextlib
import numbers

import torch
from tensordict import TensorDictBase
from torch import nn

from siglona.rl.capture import CapturedGraph, sync_debug, warn_fallback

__all__ = ["GraphedCollector", "check_graphable", "tensor_state", "python_state", "Identity", "generators",
           "sync_debug", "warn_fallback"]

# objects of these packages are walked into for state (the env, its transforms and the policy)
_WALK_PACKAGES = ("siglona", "torchrl", "tensordict.nn")


def _walkable(obj) -> bool:
    mod = type(obj).__module__ or ""
    return isinstance(obj, nn.Module) or any(mod == p or mod.startswith(p + ".") for p in _WALK_PACKAGES)


def _children(obj):
    """(key, value) pairs of the containers and objects that hold state."""
    if isinstance(obj, dict):
        return list(obj.items())
    if isinstance(obj, (list, tuple)):
        return list(enumerate(obj))
    d = getattr(obj, "__dict__", None)
    return list(d.items()) if isinstance(d, dict) else []


def _walk(roots, visit):
    """Depth-first over the objects reachable from ``roots``: ``visit(owner, key, value, path)``
    for every attribute, dict entry or list item; walks into dicts, lists, tuples and the objects
    of siglona, TorchRL and tensordict.nn (modules included). TensorDicts are data, not state,
    and are not walked into."""
    seen: set[int] = set()
    stack = [(r, name) for name, r in roots]
    while stack:
        obj, path = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        for key, value in _children(obj):
            sub = f"{path}.{key}" if not isinstance(obj, (dict, list, tuple)) else f"{path}[{key!r}]"
            visit(obj, key, value, sub)
            if isinstance(value, (torch.Tensor, TensorDictBase, torch.Generator)):
                continue
            if isinstance(value, (dict, list, tuple)) or _walkable(value):
                stack.append((value, sub))


def _objects(roots, cls) -> list[tuple[object, object, object, str]]:
    """``(owner, key, obj, path)`` for every instance of ``cls`` reachable from ``roots``."""
    found = []

    def visit(owner, key, value, path):
        if isinstance(value, cls):
            found.append((owner, key, value, path))

    _walk(roots, visit)
    return found


def tensor_state(roots) -> list[tuple[object, object, torch.Tensor, str]]:
    """Every tensor held by an attribute, dict entry or list item reachable from ``roots``
    (``[(name, object), ...]``): ``(owner, key, tensor, path)`` (tuples cannot be rebound)."""
    return [e for e in _objects(roots, torch.Tensor) if not isinstance(e[0], tuple)]


class Identity:
    """Equal only to the token of the same object, which it holds alive: a bare ``id`` can be
    taken by a new object once the old one is freed, and a replaced TensorDict would then look
    unchanged."""

    __slots__ = ("obj",)

    def __init__(self, obj):
        self.obj = obj

    def __eq__(self, other):
        return isinstance(other, Identity) and other.obj is self.obj

    def __hash__(self):
        return id(self.obj)

    def __repr__(self):
        return f"Identity({type(self.obj).__name__} at {id(self.obj):#x})"


def python_state(roots) -> dict[str, object]:
    """What a graph cannot carry from one replay to the next, by path: every Python number (bool,
    int, float) reachable from ``roots``, the identity of every TensorDict held there (the
    hand-over does not walk into them, so one rebound by the step would be read stale), and the
    identity of every dict and list that holds tensors (the hand-over rebinds the tensors of the
    containers it found at capture)."""
    found = {}
    for _, _, v, p in _objects(roots, (numbers.Number, TensorDictBase, dict, list)):
        if isinstance(v, TensorDictBase):
            found[p] = Identity(v)
        elif isinstance(v, (dict, list)):  # replaced by the step: the hand-over follows the old one
            if any(isinstance(x, torch.Tensor) for x in (v.values() if isinstance(v, dict) else v)):
                found[p] = Identity(v)
        elif not isinstance(v, torch.Tensor):
            found[p] = v
    return found


def generators(roots, device_type: str = "cuda") -> list[torch.Generator]:
    """The distinct ``torch.Generator`` objects of ``device_type`` reachable from ``roots``."""
    gens = {id(g): g for _, _, g, _ in _objects(roots, torch.Generator) if g.device.type == device_type}
    return list(gens.values())


def check_graphable(env, graph: bool = True) -> None:
    """The errors of a graphed rollout for ``env``: partial resets that read nothing on the host
    (``sync_free_reset``), and with ``graph`` a CUDA device."""
    sync_free = getattr(env, "_sync_free", None)
    if not (callable(sync_free) and sync_free()):
        raise ValueError("the graphed rollout (cudagraph_rollout) needs partial resets without host reads: "
                         "an env with sync_free_reset set (a flat done group of a siglona env)")
    if graph and torch.device(env.device).type != "cuda":
        raise ValueError(f"the graphed rollout (cudagraph_rollout) needs a CUDA device, the env is on {env.device}")


def _get(owner, key):
    return owner[key] if isinstance(owner, (dict, list)) else getattr(owner, key)


def _set(owner, key, value):
    if isinstance(owner, (dict, list)):
        owner[key] = value
    else:
        setattr(owner, key, value)


class _StateHandOver:
    """The tensors that the roots hold now; after a rollout, :meth:`restore` copies every tensor
    that a rollout put in their place into the one held before and puts that one back."""

    def __init__(self, roots):
        self.entries = [(o, k, t, p) for o, k, t, p in tensor_state(roots) if not isinstance(t, nn.Parameter)]

    def restore(self):
        """Every attribute that holds another tensor than at construction (a rollout's new state,
        or an eager step's between batches): its value copied into the tensor held before, and the
        attribute set back to that tensor."""
        moved = []
        for owner, key, before, path in self.entries:
            now = _get(owner, key)
            if now is before:
                continue
            if not isinstance(now, torch.Tensor) or now.shape != before.shape or now.dtype != before.dtype:
                got = f"{tuple(now.shape)} {now.dtype}" if isinstance(now, torch.Tensor) else type(now).__name__
                raise RuntimeError(f"graphed collection: the state {path} changed from {tuple(before.shape)} "
                                   f"{before.dtype} to {got} (in a rollout, or an eager use of the env between "
                                   "batches); a graph cannot carry it")
            moved.append((owner, key, before, now))
        # a new value that lives in the memory of another entry's old one (``prev = cur``) is read
        # before that memory is written
        olds = {b.untyped_storage().data_ptr() for _, _, b, _ in moved}
        moved = [(o, k, b, n.clone() if n.untyped_storage().data_ptr() in olds else n) for o, k, b, n in moved]
        for owner, key, before, now in moved:
            before.copy_(now)
            _set(owner, key, before)

    def rebind(self):
        """Every attribute back to the tensor it held, values untouched (after a failed capture,
        whose tensors were never computed)."""
        for owner, key, before, _ in self.entries:
            if _get(owner, key) is not before:
                _set(owner, key, before)


class GraphedCollector(CapturedGraph):
    """Batches of ``steps`` steps of every world of ``env`` under ``policy``, replayed as one CUDA
    graph (module docstring).

    Args:
        env: a batched TorchRL env (batch size ``[num_envs]``) on a CUDA device whose partial
            resets read nothing on the host (``sync_free_reset = True``).
        policy: a TensorDictModule-like callable that writes the action into the tensordict.
        steps: steps per world and batch (``algo.steps_per_env``).
        exploration_type: the exploration type of collection (sampled actions by default).
        graph: False runs every batch eagerly (same rollout, same state hand-over): what the CPU
            runs, and what the collector falls back to if capture fails.
        warmup: eager batches before the capture (lazy allocations and torch.compile happen in the
            first; the later ones check that a rollout changes no Python number).

    Iterating yields the batches (``TensorDict [num_envs, steps]``) without end; each replaces the
    previous one in place when graphed.
    """

    def __init__(self, env, policy, steps: int, exploration_type=None, graph: bool = True, warmup: int = 2):
        from torchrl.envs.utils import ExplorationType

        super().__init__(env.device, graph, warmup, "speed=auto: the rollout", "collecting eagerly")
        self.env, self.policy, self.steps = env, policy, int(steps)
        if self.steps <= 0:
            raise ValueError(f"steps must be a positive integer, got {steps}")
        check_graphable(env, graph)
        self.exploration_type = ExplorationType.RANDOM if exploration_type is None else exploration_type
        self._roots = [("env", env), ("policy", policy)]
        self._carrier: TensorDictBase | None = None
        self._state: _StateHandOver | None = None  # the tensors the graph reads and writes as state
        self._batch: TensorDictBase | None = None
        self.batches = 0

    # -- the rollout ------------------------------------------------------------------------------
    def _contexts(self):
        from torchrl.envs.utils import set_exploration_type

        stack = contextlib.ExitStack()
        stack.enter_context(torch.no_grad())
        stack.enter_context(set_exploration_type(self.exploration_type))
        return stack

    def _rollout(self, carrier: TensorDictBase):
        """``steps`` x (policy, ``step_and_maybe_reset``), as TorchRL's Collector does; returns the
        stacked batch and the carrier of the next batch."""
        outs = []
        td = carrier.copy()  # the policy and the step add keys to their input: not to the carrier
        for _ in range(self.steps):
            td = self.policy(td)
            out, td = self.env.step_and_maybe_reset(td)
            outs.append(out)
        return torch.stack(outs, dim=-1), td

    def _hand_over(self, nxt: TensorDictBase):
        """The next batch's carrier into the static carrier (its keys must not change)."""
        if set(nxt.keys(True, True)) != set(self._carrier.keys(True, True)):
            a, b = set(nxt.keys(True, True)), set(self._carrier.keys(True, True))
            raise RuntimeError(f"graphed collection: the carrier's keys changed over a batch "
                               f"(new {sorted(map(str, a - b))}, gone {sorted(map(str, b - a))})")
        self._carrier.update_(nxt)

    def rollout_eager(self) -> TensorDictBase:
        """One batch without a graph, with the same hand-over of the state and the carrier."""
        if self._carrier is None:
            self._carrier = self.env.reset()
        with self._contexts():
            hand = _StateHandOver(self._roots)
            batch, nxt = self._rollout(self._carrier)
            if self.batches == 0:
                # the first batch: the policy's outputs join the carrier (its keys from here on)
                self._carrier = nxt.clone()
            else:
                self._hand_over(nxt)
            hand.restore()
        self.batches += 1
        return batch

    # -- the graph --------------------------------------------------------------------------------
    def _check_numbers(self, before: dict):
        after = python_state(self._roots)
        changed = sorted(p for p, v in after.items() if p in before and before[p] != v)
        if changed:
            raise RuntimeError("graphed collection: a rollout changed the Python numbers or replaced the "
                               f"TensorDicts, dicts or lists of tensors {', '.join(changed[:6])}; a graph "
                               "would freeze them (keep state in tensor attributes, update containers in place)")

    def sims(self) -> list:
        """The distinct ``WarpSim`` objects reachable from the env and the policy."""
        from siglona.envs.sim import WarpSim

        return list({id(o): o for _, _, o, _ in _objects(self._roots, WarpSim)}.values())

    def _capture(self):
        from siglona.envs.sim import WarpSim

        sims = self.sims()
        hand = _StateHandOver(self._roots)

        def body():
            with self._contexts(), WarpSim.external_capture(sims):
                batch, nxt = self._rollout(self._carrier)
                self._hand_over(nxt)
                hand.restore()
            return batch

        # what a failed capture leaves in the state attributes: tensors that were never computed
        self._graph, self._batch = self._capture_graph(body, generators(self._roots, "cuda"), "thread_local",
                                                       undo=hand.rebind)
        self._state = hand

    def _last_warm_up(self) -> tuple[TensorDictBase, list[str]]:
        """The last eager batch as the capture will run it: on the capture's stream, the physics
        as kernel launches (:meth:`WarpSim.kernel_launches`, not the sims' own Warp graphs), and
        with torch's sync debug mode on. What a stream sets up on first use (cuBLAS workspaces,
        Warp's record of the stream) and any kernel that only the plain solver loop launches is
        set up here, not inside the capture; an op that waits for the GPU (which would break the
        capture) is found here: returns the batch and where such ops were."""
        from siglona.envs.sim import WarpSim

        return self._on_side_stream(self.rollout_eager, WarpSim.kernel_launches(self.sims()))

    def next_batch(self) -> TensorDictBase:
        """The next batch: eager for the warm-up, then captured once and replayed."""
        if self._graph is not None:
            self._state.restore()  # what an eager step since the last batch rebound: into the graph's tensors
            self._graph.replay()
            self.batches += 1
            return self._batch
        if not self.graph_enabled:
            return self.rollout_eager()
        if self.batches < self.warmup:
            before = python_state(self._roots)
            last = self.batches == self.warmup - 1 and self.device.type == "cuda"
            batch, syncs = self._last_warm_up() if last else (self.rollout_eager(), [])
            try:
                if self.batches > 1:
                    self._check_numbers(before)
                err = self._sync_error(syncs, "rollout")
                if err is not None:
                    raise err
            except RuntimeError as err:
                self._give_up(err)
            return batch
        try:
            self._capture()
        except Exception as err:  # noqa: BLE001 - any capture failure: say it, then run eagerly
            self._give_up(err)
            return self.rollout_eager()
        return self.next_batch()

    def _drop(self) -> None:
        self._graph = self._batch = self._state = None

    def __iter__(self):
        while True:
            yield self.next_batch()

    def shutdown(self):
        self._drop()

"""The PPO update replayed as one CUDA graph: ``UpdateGraph`` (``algo.cudagraph_update``).

With the collection graphed (:mod:`siglona.graphed`), the update became most of a SigLoMa
iteration on a GPU, and it waits on the host: in the thirty-eighth session's profile (H200,
8192 worlds) one update of 5 epochs x 4 minibatches took 206.7 ms of wall-clock time for 80.6 ms
of kernels (39 % busy). Every minibatch is a sample from the replay buffer, the compiled loss and
its backward, the gradient clip, Adam's step and a few reductions for the logs, each dispatched
from Python. ``UpdateGraph`` records all epochs and minibatches of one update as one CUDA graph
once and from then on runs each update as one replay:

* **Minibatch order.** A graph cannot run TorchRL's Python sampler, so each epoch draws its own
  permutation on the GPU inside the graph (:func:`permutations`: a sort of float64 uniform draws,
  which ties with a negligible chance) and the minibatches are its consecutive slices, the rest
  of the batch dropped as the replay buffer's ``drop_last`` does. The steps themselves are PPO's
  own (:meth:`siglona.ppo.PPO._sgd_step`); :meth:`UpdateGraph.steps` run with the minibatch
  indices of the replay buffer gives its update exactly (``tests/test_update_graph.py``).
* **Learning rate on the GPU.** Adam's learning rate is a one-element CUDA tensor (fused Adam
  reads it on the device), and the KL-adaptive rule (``algo.kl_adaptive``) changes it there with
  ``torch.where``: the eager update reads the KL on the host once per minibatch instead.
* **What runs outside.** GAE (:meth:`siglona.ppo.PPO._advantages`, free of host reads since the
  thirty-eighth session, so it could join the graph) and the observation statistics' update stay
  eager, before and after the replay; the batch's minibatch keys are copied into the graph's
  static input first.
* **Warm-up and fallback.** The first ``warmup`` updates run eagerly (torch.compile compiles the
  loss in the first; Adam creates its state); the last runs on the capture's stream under torch's
  sync debug mode, so an op that waits for the GPU is named before a capture would fail on it.
  Any failure gives one warning that names the first error, and the updates go on eagerly with
  the same steps.

On an H100 at 8192 worlds, with the graphed collection and the opt-in compile options, it made
the update 93 % GPU busy and the PPO iteration 2.06x faster (4.69e5 env-steps/s; thirty-eighth
session, README).

It needs the compiled loss (``algo.compile`` true or null, in torch.compile's ``default`` mode:
the loss's CUDA graph is this one): eagerly, TorchRL's loss checks the entropy for ``inf`` on
the host. ``algo.amp=bf16`` runs the loss under autocast without its cache of cast weights.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from .graphed import _release_generators, sync_debug, warn_fallback

__all__ = ["UpdateGraph", "permutations"]


def permutations(epochs: int, n: int, device) -> torch.Tensor:
    """``[epochs, n]`` int64: one uniformly random permutation of ``range(n)`` per row, drawn on
    ``device`` without a host read (so also inside a CUDA graph capture)."""
    return torch.rand(epochs, n, dtype=torch.float64, device=device).argsort(dim=1)


class UpdateGraph:
    """The epochs x minibatches of one PPO update (after GAE) as one CUDA graph (module docstring).

    Args:
        ppo: the :class:`siglona.ppo.PPO` whose steps it runs; its optimiser must hold its learning
            rate as a tensor (``PPO`` does so with ``algo.cudagraph_update``).
        graph: False runs every update eagerly with the same steps (the CPU, and the fallback).
        warmup: eager updates before the capture (>= 2: the first compiles the loss and creates
            Adam's state, the last checks for host reads on the capture's stream).
    """

    def __init__(self, ppo, graph: bool = True, warmup: int = 2):
        if int(warmup) < 2:
            raise ValueError(f"warmup must be >= 2 (the first eager update compiles and creates Adam's state, "
                             f"the second checks for host reads), got {warmup}")
        self.ppo = ppo
        self.device = torch.device(ppo.device)
        self.graph_enabled = bool(graph) and self.device.type == "cuda"
        self.warmup = int(warmup)
        self.updates = 0
        self._graph = None
        self._static: TensorDictBase | None = None
        self._sums: dict[str, torch.Tensor] | None = None
        self._side = None
        self.last_permutations: torch.Tensor | None = None  # the minibatch order of the last update

    # -- the steps ----------------------------------------------------------------------------
    def minibatches(self, n: int) -> int:
        return n // self.ppo.minibatch

    def steps(self, data: TensorDictBase, perms: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every epoch's minibatches of ``data`` (``[n]``) in the order of ``perms``
        (``[epochs, n]``), each one :meth:`PPO._sgd_step`; returns the sums of the logged values
        over the minibatches."""
        m, sums = self.ppo.minibatch, {}
        for e in range(perms.shape[0]):
            for i in range(self.minibatches(data.shape[0])):
                self.ppo._sgd_step(data[perms[e, i * m:(i + 1) * m]], sums)
        return sums

    def _eager(self, data: TensorDictBase) -> dict[str, torch.Tensor]:
        perms = permutations(self.ppo.cfg.epochs, data.shape[0], self.device)
        self.last_permutations = perms
        return self.steps(data, perms)

    # -- the graph ----------------------------------------------------------------------------
    def _side_stream(self):
        if self._side is None:
            self._side = torch.cuda.Stream(self.device)
        return self._side

    def _last_warm_up(self, data: TensorDictBase):
        side, current = self._side_stream(), torch.cuda.current_stream(self.device)
        side.wait_stream(current)
        with sync_debug(self.device) as syncs, torch.cuda.stream(side):
            sums = self._eager(data)
        current.wait_stream(side)
        return sums, list(dict.fromkeys(syncs))

    def _capturable(self, on: bool):
        for group in self.ppo.optim.param_groups:
            group["capturable"] = on

    def _capture(self, data: TensorDictBase):
        self._static = data.clone()
        g = torch.cuda.CUDAGraph()
        side, current = self._side_stream(), torch.cuda.current_stream(self.device)
        side.wait_stream(current)
        self._capturable(True)  # Adam refuses a capture otherwise; its fused step is the same
        try:
            with torch.cuda.graph(g, stream=side):
                perms = permutations(self.ppo.cfg.epochs, data.shape[0], self.device)
                sums = self.steps(self._static, perms)
        except BaseException:
            torch.cuda.set_stream(current)  # torch.cuda.graph does not leave it when capture_end raises
            self._capturable(False)
            index = self.device.index if self.device.index is not None else torch.cuda.current_device()
            _release_generators([torch.cuda.default_generators[index]])
            self.ppo.optim.zero_grad(set_to_none=True)  # gradients of a capture were never computed
            raise
        current.wait_stream(side)
        self._graph, self._sums, self.last_permutations = g, sums, perms

    def _copy_in(self, data: TensorDictBase):
        a, b = set(data.keys(True, True)), set(self._static.keys(True, True))
        if a != b or data.shape != self._static.shape:
            raise RuntimeError(f"algo.cudagraph_update: the minibatch keys or the batch size changed since "
                               f"the capture (new {sorted(map(str, a - b))}, gone {sorted(map(str, b - a))}, "
                               f"size {tuple(data.shape)} against {tuple(self._static.shape)})")
        self._static.update_(data)

    def run(self, data: TensorDictBase) -> tuple[dict[str, torch.Tensor], int]:
        """One update on ``data`` (the flat minibatch keys of a batch after GAE): eager for the
        warm-up, then captured once and replayed. Returns the sums of the logged values and the
        number of minibatch steps; the sums of a replay live in the graph's memory (the next
        replay overwrites them)."""
        count = self.ppo.cfg.epochs * self.minibatches(data.shape[0])
        if self._graph is not None:
            self._copy_in(data)
            self._graph.replay()
            self.updates += 1
            return self._sums, count
        if not self.graph_enabled:
            self.updates += 1
            return self._eager(data), count
        if self.updates < self.warmup:
            self.updates += 1
            if self.updates < self.warmup:
                return self._eager(data), count
            sums, syncs = self._last_warm_up(data)
            if syncs:
                more = f"; {len(syncs) - 1} more: {'; '.join(syncs[1:])}" if len(syncs) > 1 else ""
                self._give_up(RuntimeError(f"ops of the update wait for the GPU (torch's sync debug mode), "
                                           f"at {syncs[0]}{more}"[:900]))
            return sums, count
        try:
            self._capture(data)
        except Exception as err:  # noqa: BLE001 - any capture failure: say it, then update eagerly
            self._give_up(err)
            self.updates += 1
            return self._eager(data), count
        self._graph.replay()
        self.updates += 1
        return self._sums, count

    def _give_up(self, err: Exception):
        warn_fallback("algo.cudagraph_update: the update", "updating eagerly", err)
        self.graph_enabled = False
        self._graph = self._static = self._sums = None

    @property
    def captured(self) -> bool:
        """Whether the updates are graph replays (False during the warm-up and after a fallback)."""
        return self._graph is not None

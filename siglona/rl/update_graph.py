"""The PPO update replayed as one CUDA graph: ``UpdateGraph`` (the speed plan's ``cudagraph_update``).

With the collection graphed (:mod:`siglona.rl.graphed`), the update is most of a SigLoMa
iteration on a GPU, and dispatched eagerly it waits on the host: the GPU idles most of an update
of 5 epochs x 16 minibatches (16384 worlds) while Python dispatches it. Every minibatch is a sample from the replay buffer, the compiled loss and
its backward, the gradient clip, Adam's step and a few reductions for the logs, each dispatched
from Python. ``UpdateGraph`` records all epochs and minibatches of one update as one CUDA graph
once (GAE included) and from then on runs each update as one replay:

* **Minibatch order.** A graph cannot run TorchRL's Python sampler, so each epoch draws its own
  permutation on the GPU inside the graph (:func:`permutations`: a sort of float64 uniform draws,
  which ties with a negligible chance) and the minibatches are its consecutive slices, the rest
  of the batch dropped as the replay buffer's ``drop_last`` does. The steps themselves are PPO's
  own (:meth:`siglona.rl.ppo.PPO._sgd_step`); given the minibatch indices that the replay buffer
  drew, the graph's update gives the buffer's to the round-off of the rate tensor
  (``tests/test_update_graph.py``).
* **Learning rate on the GPU.** Adam's learning rate is a one-element CUDA tensor (fused Adam
  reads it on the device), and the KL-adaptive rule (``algo.kl_adaptive``) changes it there with
  ``torch.where``: the eager update reads the KL on the host once per minibatch instead.
* **GAE inside.** The graph starts from the batch: GAE (:meth:`siglona.rl.ppo.PPO._advantages`,
  free of host reads) runs in it too, on a static copy of the keys that GAE and the minibatches
  read (:meth:`UpdateGraph.input_keys`), into which each batch is copied first. The observation
  statistics' update stays eager, after the replay.
* **Warm-up and fallback.** The first ``warmup`` updates run eagerly (torch.compile compiles the
  loss in the first; Adam creates its state); the last runs on the capture's stream under torch's
  sync debug mode, so an op that waits for the GPU is named before a capture would fail on it.
  Any failure gives one warning that names the first error, and the updates go on eagerly with
  the same steps.

It needs the compiled loss (the plan's ``compile_loss``, in torch.compile's ``default`` mode:
the loss's CUDA graph is this one): eagerly, TorchRL's loss checks the entropy for ``inf`` on
the host. With the plan's ``bf16`` the loss runs under autocast without its cache of cast weights.
docs/performance.md gives its measured effect.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from siglona.rl.capture import CapturedGraph

__all__ = ["UpdateGraph", "permutations"]


def permutations(epochs: int, n: int, device) -> torch.Tensor:
    """``[epochs, n]`` int64: one uniformly random permutation of ``range(n)`` per row, drawn on
    ``device`` without a host read (so also inside a CUDA graph capture)."""
    return torch.rand(epochs, n, dtype=torch.float64, device=device).argsort(dim=1)


class UpdateGraph(CapturedGraph):
    """One PPO update (GAE, then epochs x minibatches) as one CUDA graph (module docstring).

    Args:
        ppo: the :class:`siglona.rl.ppo.PPO` whose steps it runs; its optimiser must hold its learning
            rate as a tensor (``PPO`` does so under the plan's ``cudagraph_update``).
        graph: False runs every update eagerly with the same steps (the CPU, and the fallback).
        warmup: eager updates before the capture (>= 2: the first compiles the loss and creates
            Adam's state, the last checks for host reads on the capture's stream).
    """

    def __init__(self, ppo, graph: bool = True, warmup: int = 2):
        super().__init__(ppo.device, bool(graph) and torch.device(ppo.device).type == "cuda", warmup,
                         "speed=auto: the update", "updating eagerly")
        self.ppo = ppo
        self.updates = 0
        self._static: TensorDictBase | None = None
        self._sums: dict[str, torch.Tensor] | None = None
        self._keys: list | None = None  # input_keys(), once
        self.last_permutations: torch.Tensor | None = None  # the minibatch order of the last update

    # -- the steps ----------------------------------------------------------------------------
    def minibatches(self, n: int) -> int:
        return n // self.ppo.minibatch

    def input_keys(self) -> list:
        """What the update reads of a batch: the critic's inputs at the steps and the next steps,
        the reward and episode ends, and the minibatch keys that GAE does not write."""
        ppo = self.ppo
        tk = ppo.gae.tensor_keys
        written = {tk.advantage, tk.value_target, tk.value}
        def after(key):  # the key in the batch's "next" sub-tensordict
            return ("next", *(key if isinstance(key, tuple) else (key,)))

        critic = list(ppo.critic.in_keys)
        nxt = [after(k) for k in critic]
        ends = [after(tk.reward), after(tk.done), after(tk.terminated)]
        rest = [k for k in ppo._minibatch_keys() if k not in written]
        return list(dict.fromkeys(critic + nxt + ends + rest))

    def sgd_steps(self, data: TensorDictBase, perms: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every epoch's minibatches of ``data`` (``[n]``, after GAE) in the order of ``perms``
        (``[epochs, n]``), each one :meth:`PPO._sgd_step`; returns the sums of the logged values
        over the minibatches."""
        m, sums = self.ppo.minibatch, {}
        for e in range(perms.shape[0]):
            for i in range(self.minibatches(data.shape[0])):
                self.ppo._sgd_step(data[perms[e, i * m:(i + 1) * m]], sums)
        return sums

    def steps(self, batch: TensorDictBase) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """One update of ``batch`` ([num_envs, T]): GAE into it (networks in eval mode), then the
        minibatch steps (train mode) in the order of one :func:`permutations` draw per epoch;
        returns the sums and the permutations."""
        ppo = self.ppo
        ppo._train_mode(False)
        with torch.no_grad():
            ppo._advantages(batch)
        ppo._train_mode(True)
        data = batch.reshape(-1).select(*ppo._minibatch_keys(), strict=False)
        perms = permutations(ppo.cfg.epochs, data.shape[0], self.device)
        return self.sgd_steps(data, perms), perms

    def _eager(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        sums, self.last_permutations = self.steps(batch)
        return sums

    # -- the graph ----------------------------------------------------------------------------
    def _capturable(self, on: bool):
        for group in self.ppo.optim.param_groups:
            group["capturable"] = on

    def _capture(self, batch: TensorDictBase):
        self._static = self._inputs(batch).clone()
        self._capturable(True)  # Adam refuses a capture otherwise; its fused step is the same

        def undo():
            self._capturable(False)
            self.ppo.optim.zero_grad(set_to_none=True)  # gradients of a capture were never computed

        self._graph, (self._sums, self.last_permutations) = self._capture_graph(lambda: self.steps(self._static),
                                                                                undo=undo)

    def _inputs(self, batch: TensorDictBase) -> TensorDictBase:
        if self._keys is None:  # fixed by the networks and the loss
            self._keys = self.input_keys()
        have = set(batch.keys(True, True))
        missing = [k for k in self._keys if k not in have]
        if missing:
            raise KeyError(f"the update graph: the batch lacks {sorted(map(str, missing))}, which the update reads")
        return batch.select(*self._keys)

    def _copy_in(self, batch: TensorDictBase):
        if batch.shape != self._static.shape:
            raise RuntimeError(f"the update graph: the batch size changed since the capture "
                               f"({tuple(batch.shape)} against {tuple(self._static.shape)})")
        self._static.update_(self._inputs(batch))

    def run(self, batch: TensorDictBase) -> tuple[dict[str, torch.Tensor], int, TensorDictBase]:
        """One update of ``batch`` ([num_envs, T], as collected): GAE and the minibatch steps,
        eager for the warm-up, then captured once and replayed. Returns the sums of the logged
        values, the number of minibatch steps and the batch with GAE's outputs (``batch`` itself
        when eager; the graph's static copy of its inputs when replayed: the next replay
        overwrites it, and the sums, which live in the graph's memory too)."""
        count = self.ppo.cfg.epochs * self.minibatches(batch.numel())
        if self._graph is not None:
            self._copy_in(batch)
            self._graph.replay()
            self.updates += 1
            return self._sums, count, self._static
        if not self.graph_enabled:
            self.updates += 1
            return self._eager(batch), count, batch
        if self.updates < self.warmup:
            self.updates += 1
            if self.updates < self.warmup:
                return self._eager(batch), count, batch
            sums, syncs = self._on_side_stream(lambda: self._eager(batch))
            err = self._sync_error(syncs, "update")
            if err is not None:
                self._give_up(err)
            return sums, count, batch
        try:
            self._capture(batch)
        except Exception as err:  # noqa: BLE001 - any capture failure: say it, then update eagerly
            self._give_up(err)
            self.updates += 1
            return self._eager(batch), count, batch
        self._graph.replay()
        self.updates += 1
        return self._sums, count, self._static

    def _drop(self) -> None:
        self._graph = self._static = self._sums = None

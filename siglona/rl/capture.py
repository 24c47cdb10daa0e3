"""What the rollout graph and the update graph share: warm up eagerly, capture once, replay, and
fall back to eager calls with one warning if anything on the way fails.

:class:`CapturedGraph` is the mechanism: ``warmup`` eager calls, the last of them on the capture's
side stream under torch's sync debug mode (so that an op waiting for the GPU is named before a
capture would fail on it, and what a stream sets up on first use happens outside the capture),
then one capture of the call's body into a ``torch.cuda.CUDAGraph`` on that stream, and a replay
per call from then on. A capture that raises leaves torch's stream and the generators as they
were; the owner then calls :meth:`CapturedGraph._give_up`, which warns once, names the first
error of the chain and turns the graph off. :class:`siglona.rl.graphed.GraphedCollector` and
:class:`siglona.rl.update_graph.UpdateGraph` say what a call is.
"""

from __future__ import annotations

import contextlib
import traceback
import warnings

import torch

from siglona.hostsync import where


@contextlib.contextmanager
def sync_debug(device):
    """Torch's sync debug mode (``"warn"``) on a CUDA ``device`` inside: yields a list that gets,
    for every op that waits for the GPU, the innermost Python frames that ran it (outside torch's
    own package: tensordict's and torchrl's frames are shown, wherever they are installed);
    other warnings are passed on at the end. On other devices only the listing (nothing warns)."""
    syncs, others = [], []

    def shown(message, category, filename, lineno, file=None, line=None):
        if "called a synchronizing CUDA operation" in str(message):  # not the mode's own notice
            # the rollout's own lines in this module stay: they say which call of it waited
            syncs.append(where(traceback.extract_stack()[:-1], 5, drop=("/warnings.py", "/contextlib.py")))
        else:
            others.append((message, category, filename, lineno))

    cuda = torch.device(device).type == "cuda"
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = shown
        mode = torch.cuda.get_sync_debug_mode() if cuda else None
        if cuda:
            torch.cuda.set_sync_debug_mode("warn")
        try:
            yield syncs
        finally:
            if cuda:
                torch.cuda.set_sync_debug_mode(mode)
    for message, category, filename, lineno in others:
        warnings.warn_explicit(message, category, filename, lineno)


def warn_fallback(what: str, then: str, err: Exception) -> None:
    """One warning that ``what`` cannot be replayed as a CUDA graph, naming the error that started
    ``err``'s chain (a failed capture raises several) and what happens instead (``then``)."""
    first, seen = err, {id(err)}
    while (nxt := first.__cause__ or first.__context__) is not None and id(nxt) not in seen:
        first = nxt
        seen.add(id(nxt))
    last = "" if first is err else f"; then {type(err).__name__}: {str(err)[:200]}"
    warnings.warn(f"{what} cannot be replayed as a CUDA graph ({type(first).__name__}: {str(first)[:900]}{last}); "
                  f"{then}", stacklevel=3)


def _release_generators(gens):
    """Generators out of a capture that ended in an error: torch's ``capture_end`` raises before it
    tells them the capture is over, and a generator that still counts as capturing refuses every
    eager draw. Each gets a fresh state of the same seed and offset."""
    for gen in gens:
        try:
            gen.graphsafe_set_state(gen.clone_state())
        except Exception:  # noqa: BLE001 - a torch without graph-safe states: nothing to do here
            pass


class CapturedGraph:
    """Warm-up, capture, replay and fallback of one CUDA graph (module docstring).

    Args:
        device: the device of the work; a graph needs CUDA (elsewhere every call runs eagerly).
        graph: False runs every call eagerly.
        warmup: eager calls before the capture (>= 2: the first compiles and allocates, the last
            runs as the capture will and checks for ops that wait for the GPU).
        what / then: the warning's words on a fallback: what cannot be replayed and what happens
            instead.
    """

    def __init__(self, device, graph: bool, warmup: int, what: str, then: str):
        if int(warmup) < 2:
            raise ValueError(f"warmup must be >= 2 (the first eager call compiles and allocates, the last "
                             f"checks for host reads on the capture's stream), got {warmup}")
        self.device = torch.device(device)
        self.graph_enabled = bool(graph)
        self.warmup = int(warmup)
        self._what, self._then = what, then
        self._graph = None
        self._side = None

    def _side_stream(self):
        if self._side is None:
            self._side = torch.cuda.Stream(self.device)
        return self._side

    def _on_side_stream(self, fn, *contexts):
        """``fn()`` as the capture will run it: on the capture's stream, with torch's sync debug mode
        on (and ``contexts`` entered); returns its result and where ops waited for the GPU."""
        side, current = self._side_stream(), torch.cuda.current_stream(self.device)
        side.wait_stream(current)
        with contextlib.ExitStack() as stack:
            syncs = stack.enter_context(sync_debug(self.device))
            stack.enter_context(torch.cuda.stream(side))
            for c in contexts:
                stack.enter_context(c)
            out = fn()
        current.wait_stream(side)
        return out, list(dict.fromkeys(syncs))

    @staticmethod
    def _sync_error(syncs: list[str], what: str) -> RuntimeError | None:
        """The error of a warm-up in which ops waited for the GPU, or None."""
        if not syncs:
            return None
        more = f"; {len(syncs) - 1} more: {'; '.join(syncs[1:])}" if len(syncs) > 1 else ""
        return RuntimeError(f"ops of the {what} wait for the GPU (torch's sync debug mode), at {syncs[0]}{more}"[:900])

    def _capture_graph(self, body, generators=(), capture_error_mode: str = "global", undo=None):
        """``body()`` recorded into a new CUDA graph on the side stream (``generators`` registered
        with it); returns (graph, what ``body`` returned). If the capture raises, torch's current
        stream is set back, ``undo()`` runs and every generator (the default one of the device
        included) is released before the error goes on."""
        g = torch.cuda.CUDAGraph()
        if generators:
            register = getattr(g, "register_generator_state", None)
            if register is None:
                raise RuntimeError(f"this torch ({torch.__version__}) cannot register generators with a CUDA graph")
            for gen in generators:
                register(gen)
        side, current = self._side_stream(), torch.cuda.current_stream(self.device)
        side.wait_stream(current)
        try:
            with torch.cuda.graph(g, stream=side, capture_error_mode=capture_error_mode):
                out = body()
        except BaseException:
            torch.cuda.set_stream(current)  # torch.cuda.graph does not leave it when capture_end raises
            if undo is not None:
                undo()
            index = self.device.index if self.device.index is not None else torch.cuda.current_device()
            _release_generators([*generators, torch.cuda.default_generators[index]])
            raise
        current.wait_stream(side)
        return g, out

    def _drop(self) -> None:
        """Let go of the graph and what it holds (the owner's outputs too)."""
        self._graph = None

    def _give_up(self, err: Exception) -> None:
        warn_fallback(self._what, self._then, err)
        self.graph_enabled = False
        self._drop()

    @property
    def captured(self) -> bool:
        """Whether the calls are graph replays (False during the warm-up and after a fallback)."""
        return self._graph is not None

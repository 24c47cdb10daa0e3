"""Find the host reads of a step path on any device, the CPU included.

On CUDA, a step path that reads a device value on the host (``if mask.any():``, ``x.item()``,
``x[bool_mask]``, ``x.tolist()``) waits for the GPU there, so the host can no longer queue work ahead
of it and the step's Python time adds to its GPU time. ``torch.cuda.set_sync_debug_mode`` finds
those reads only on a GPU; :class:`HostReads` finds them at the dispatcher, so a CPU test can hold
a step path free of them::

    >>> import torch
    >>> from siglona.hostsync import HostReads
    >>> x = torch.arange(4.0)
    >>> with HostReads() as reads:
    ...     y = torch.where(x > 1, x, 0.0)  # stays on the device
    ...     n = int((x > 1).sum())          # a host read
    >>> [r.op for r in reads.found]
    ['aten._local_scalar_dense']

Each entry of ``found`` names the op and the innermost frames of the Python code that ran it.
On the CPU every tensor is on the host, so reads of tensors that stay on the host in a CUDA run
too (``torch.optim.Adam``'s step counts, say) are listed as well; read the frames.
"""

from __future__ import annotations

import os
import traceback
from dataclasses import dataclass

import torch
from torch._ops import HigherOrderOperator
from torch.utils._python_dispatch import TorchDispatchMode

aten = torch.ops.aten

# ops whose result the host must wait for: a scalar read, or an output whose size depends on the data
_READ_OPS = {
    aten._local_scalar_dense.default: "aten._local_scalar_dense",  # .item(), bool(), int(), float()
    aten.nonzero.default: "aten.nonzero",
    aten.masked_select.default: "aten.masked_select",
    aten._unique2.default: "aten._unique2",
    aten.unique_consecutive.default: "aten.unique_consecutive",
    aten.unique_dim.default: "aten.unique_dim",
}
_INDEX_OPS = {aten.index.Tensor, aten.index_put.default, aten.index_put_.default}


@dataclass
class HostRead:
    op: str
    where: str  # the innermost frames, outermost first

    def __str__(self):
        return f"{self.op} at {self.where}"


# torch's own package: its dispatch, mode and warning plumbing is left out of the frames shown
_TORCH_DIR = os.path.join(os.path.dirname(os.path.abspath(torch.__file__)), "")


def in_torch(filename: str) -> bool:
    """Whether ``filename`` lies inside torch's own package. Only that folder counts: tensordict,
    torchrl and siglona installed in an environment whose path has a folder named ``torch`` in it
    (``/opt/torch/.venv/lib/.../site-packages/tensordict``) are outside."""
    return os.path.abspath(filename).startswith(_TORCH_DIR)


def where(stack: list[traceback.FrameSummary], depth: int = 4, drop=()) -> str:
    """The innermost ``depth`` frames of ``stack`` (outermost first, as ``traceback.extract_stack``
    gives it) outside torch's package and outside files ending with one of ``drop``, innermost
    first, as ``path:line (function)`` joined by `` <- ``."""
    keep = [f for f in stack if not in_torch(f.filename) and not f.filename.replace("\\", "/").endswith(tuple(drop))]
    return " <- ".join(f"{f.filename.replace(os.sep, '/').rsplit('site-packages/', 1)[-1]}:{f.lineno} ({f.name})"
                       for f in reversed(keep[-depth:]))


def _frames(skip: int = 3, depth: int = 4) -> str:
    return where(traceback.extract_stack()[:-skip], depth)


class HostReads(TorchDispatchMode):
    """Context manager that records every host read of a device value inside it: scalar reads,
    data-dependent shapes (``nonzero``, boolean-mask indexing, ``masked_select``, ``unique``) and
    ``Tensor.tolist`` / ``Tensor.numpy``. ``raise_on_read=True`` raises at the first one instead."""

    # Higher-order operators (``torch._higher_order_ops.scan``, as in torchrl's GRU scan backend)
    # pass through; their bodies are traced graphs of fixed shapes.
    supports_higher_order_operators = True

    @classmethod
    def ignore_compile_internals(cls) -> bool:
        # torch.compile'd code runs compiled under this mode (without this, a user mode makes a
        # higher-order op's eager call skip its compile and fail); a read at a graph break runs
        # eagerly and is still found.
        return True

    def __init__(self, raise_on_read: bool = False):
        super().__init__()
        self.raise_on_read = raise_on_read
        self.found: list[HostRead] = []
        self._saved = {}

    def _record(self, op: str):
        read = HostRead(op, _frames())
        self.found.append(read)
        if self.raise_on_read:
            raise RuntimeError(f"host read inside HostReads: {read}")

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if isinstance(func, HigherOrderOperator):
            return func(*args, **kwargs)  # runs without this mode: its body is not checked
        name = _READ_OPS.get(func)
        if name is not None:
            self._record(name)
        elif func in _INDEX_OPS:
            indices = args[1] if len(args) > 1 else kwargs.get("indices", ())
            if any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in indices or ()):
                self._record(f"{func} with a boolean mask")
        return func(*args, **kwargs)

    def __enter__(self):
        # tolist / numpy read the data without an aten op on the CPU
        for meth in ("tolist", "numpy"):
            orig = getattr(torch.Tensor, meth)
            self._saved[meth] = orig

            def wrapped(t, *a, _orig=orig, _meth=meth, **k):
                self._record(f"Tensor.{_meth}")
                return _orig(t, *a, **k)

            setattr(torch.Tensor, meth, wrapped)
        return super().__enter__()

    def __exit__(self, *exc):
        for meth, orig in self._saved.items():
            setattr(torch.Tensor, meth, orig)
        self._saved.clear()
        return super().__exit__(*exc)

    def report(self) -> str:
        """One line per host read (the same read at the same place once, with its count)."""
        counts: dict[str, int] = {}
        for r in self.found:
            counts[str(r)] = counts.get(str(r), 0) + 1
        return "\n".join(f"{n} x {k}" for k, n in counts.items())

"""Where a graphed collector's batches part from the eager ones (CUDA): the test's env and seeds
(``tests/_graph_env.py``),
five batches each of

* ``eager``, ``eager again``: eager collection on torch's current stream (the GPU's own spread);
* ``side``: eager, batches 2-5 on a side stream (as the last warm-up batch runs);
* ``side+debug``: the same under ``siglona.graphed.sync_debug``;
* ``side-kernels`` (``streams``): the side stream with the physics as kernel launches
  (``WarpSim.kernel_launches``, what the capture records) instead of the sims' own Warp graphs;
* ``graph``: ``GraphedCollector(graph=True)`` (batch 2 the warm-up on the side stream, 3-5 replays);
* ``graph-current`` (``streams``): the same with the last warm-up batch on torch's current stream.

For each run against ``eager``, per batch: the largest difference of every key, the worst key's
difference at each step of the batch and how many worlds differ by more than 1e-4. A difference
that starts at round-off and grows is chaos; one that jumps is a missing ordering or a stale input.
python tools/device/graph_diag.py [num_envs] [streams]   (streams: eager, side, side-kernels, graph,
graph-current, 4 batches, and each run's count of WarpSim entry points by how they ran and on which
stream)
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from _graph_env import graph_test_env  # noqa: E402
from siglona.envs.sim import WarpSim  # noqa: E402
from siglona.graphed import GraphedCollector, sync_debug  # noqa: E402


DEV = "cuda" if torch.cuda.is_available() else "cpu"  # cpu: a smoke run of the two eager runs only


STREAMS: dict = {}


def watch_sim_streams():
    """Every ``WarpSim._run`` from here on is counted by entry point, by how it runs (the sim's own
    Warp graph or kernel launches) and by whether Warp's current stream inside is torch's."""
    import warp as wp

    run_ = WarpSim._run

    def _run(self, name):
        with self._stream():
            ws, ts = wp.get_stream(self.wp_device).cuda_stream, torch.cuda.current_stream(self.device).cuda_stream
            bs = self._wp_stream.cuda_stream  # the stream a graph of the sim is launched on
        ws, ts, bs = (int(getattr(h, "value", h) or 0) for h in (ws, ts, bs))  # a ctypes handle as an int
        how = "graph" if self._graphs.get(name) is not None and not self._external else "kernels"
        # the handles themselves too (Warp's as an int): a comparison of mismatched types would say "off"
        key = (name, how, "on torch's stream" if ws == ts else "OFF torch's stream",
               f"(warp current {ws:#x}, sim's {bs:#x}, torch {ts:#x})")
        STREAMS[key] = STREAMS.get(key, 0) + 1
        return run_(self, name)

    WarpSim._run = _run


def run(name: str, num_envs: int, n: int = 5):
    env, actor = graph_test_env(DEV, num_envs)
    torch.manual_seed(1)
    col = GraphedCollector(env, actor, 8, graph=name.startswith("graph"))
    if name == "graph-current":  # the last warm-up on torch's current stream, not the capture's

        def last_warm_up():
            with sync_debug(col.device) as syncs:
                batch = col.rollout_eager()
            return batch, list(dict.fromkeys(syncs))
        col._last_warm_up = last_warm_up
    side = torch.cuda.Stream() if DEV == "cuda" else None
    def kernels():  # a new context each batch: one made by contextlib.contextmanager runs once
        return WarpSim.kernel_launches(col.sims()) if name == "side-kernels" else contextlib.nullcontext()
    out = []
    for i in range(n):
        if name in ("side", "side+debug", "side-kernels") and i >= 1:
            cur = torch.cuda.current_stream()
            side.wait_stream(cur)
            ctx = sync_debug("cuda") if name == "side+debug" else contextlib.nullcontext([])
            with ctx as syncs, torch.cuda.stream(side), kernels():
                b = col.next_batch().clone()
            cur.wait_stream(side)
            if syncs:
                print(f"  {name} batch {i + 1}: {len(syncs)} syncs, first: {syncs[0]}")
        else:
            b = col.next_batch().clone()
        out.append(b)
    if DEV == "cuda":
        torch.cuda.synchronize()
    if name.startswith("graph"):
        print(f"  {name} captured: {col.captured}")
    del col, env, actor
    return out


def compare(ref, other, name):
    print(f"== {name} against eager")
    for i, (a, c) in enumerate(zip(ref, other)):
        rows = []
        for key in a.keys(True, True):
            x, z = a[key], c[key]
            if not x.numel():
                continue
            d = (x.double() - z.double()).abs()
            rows.append((float(d.max()), key, d))
        rows.sort(key=lambda r: -r[0])
        err, key, d = rows[0]
        # [N, T, ...]: per step, the worst world; worlds over 1e-4 at any step
        per_step = d.flatten(2).amax(-1).amax(0) if d.dim() > 2 else d.amax(0)
        worlds = int((d.flatten(1).amax(-1) > 1e-4).sum())
        print(f"  batch {i + 1}: worst {key} {err:.3g}; {worlds} worlds > 1e-4; per step "
              + " ".join(f"{v:.1e}" for v in per_step.tolist()))
        print("    next keys: " + "; ".join(f"{k} {e:.2g}" for e, k, _ in rows[1:6]))


def main():
    num_envs = int(sys.argv[1]) if len(sys.argv) > 1 else 64
    runs = {}
    names = ("eager", "eager again", "side", "side+debug", "graph") if DEV == "cuda" else ("eager", "eager again")
    n = 5
    if len(sys.argv) > 2 and sys.argv[2] == "streams" and DEV == "cuda":  # side stream with and without the sims' graphs
        names, n = ("eager", "side", "side-kernels", "graph", "graph-current"), 4
        watch_sim_streams()
    for name in names:
        print(f"-- {name}", flush=True)
        STREAMS.clear()
        runs[name] = run(name, num_envs, n)
        for key, count in sorted(STREAMS.items()):
            print(f"  WarpSim._run {' '.join(key)}: x{count}")
    for name in names[1:]:
        compare(runs["eager"], runs[name], name)
        sys.stdout.flush()


if __name__ == "__main__":
    main()

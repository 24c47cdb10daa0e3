"""Time the computations of the SigLoMa TCN (``TCN(impl=...)``) and TF32 on one device.

``python benchmarks/tcn_impl.py [--device cuda] [--batch 32768] [--json out.json]``

Rows: the long-window TCN (10 steps, channels [32, 32, 32], kernel 5) as ``Conv1d`` (cuDNN /
oneDNN), as stacked-tap matrix products, and as those products at only the steps the last output
reads (``last``), each with ``matmul_precision`` highest and high
(TF32), eager and under ``torch.compile``; and the actor MLP [512, 256, 128] for scale. Each
row: forward without gradients (collection) and forward + backward in train mode (one PPO
minibatch), ms per call and the ratio to the first row measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from siglona.modules import TCN
from siglona.modules.encoders import make_mlp


def _time(fn, device, reps):
    for _ in range(3):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - t) / reps * 1e3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, default=None, help="default: 32768 on CUDA, 2048 on CPU")
    ap.add_argument("--features", type=int, default=22, help="features per long-window step")
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--reps", type=int, default=None)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    dev = torch.device(args.device)
    cuda = dev.type == "cuda"
    n = args.batch or (32768 if cuda else 2048)
    reps = args.reps or (50 if cuda else 5)
    x = torch.randn(n, args.window, args.features, device=dev)
    feat = torch.randn(n, 160, device=dev)
    rows = []
    base = {}

    def add(name, module, inp, compiled):
        fwd_mod = torch.compile(module) if compiled else module

        def fwd():
            module.eval()
            with torch.no_grad():
                fwd_mod(inp)

        def fwd_bwd():
            module.train()
            module.zero_grad(set_to_none=True)
            fwd_mod(inp).square().mean().backward()

        r = {"row": name, "fwd_ms": _time(fwd, dev, reps), "fwd_bwd_ms": _time(fwd_bwd, dev, reps)}
        key = name.split(",")[0]
        base.setdefault(key, r)
        r["fwd_x"] = base[key]["fwd_ms"] / r["fwd_ms"]
        r["fwd_bwd_x"] = base[key]["fwd_bwd_ms"] / r["fwd_bwd_ms"]
        rows.append(r)
        print(json.dumps(r), flush=True)

    for compiled in (False,) if args.no_compile else (False, True):
        for impl in ("conv", "gemm", "last"):
            for prec in ("highest", "high"):
                torch.set_float32_matmul_precision(prec)
                torch.manual_seed(0)
                tcn = TCN(args.features, [32, 32, 32], 5, dropout=0.1, impl=impl).to(dev)
                add(f"tcn, {impl}, {prec}{', compiled' if compiled else ''}", tcn, x, compiled)
    for prec in ("highest", "high"):
        torch.set_float32_matmul_precision(prec)
        mlp = make_mlp(160, [512, 256, 128], "elu", out_features=12).to(dev)
        add(f"actor mlp, {prec}", mlp, feat, False)
    torch.set_float32_matmul_precision("highest")
    name = torch.cuda.get_device_name(dev) if cuda else "cpu"
    print(f"\nTCN computations on {name}, batch {n} x {args.window} steps x {args.features} features "
          f"(ms per call; x: speed-up over the first row of its kind in this run)")
    print("| row | forward ms | x | forward + backward ms | x |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['row']} | {r['fwd_ms']:.3f} | {r['fwd_x']:.2f} | {r['fwd_bwd_ms']:.3f} | {r['fwd_bwd_x']:.2f} |")
    # at the default matmul_precision (high), eager: what the TCN's impl="auto" should pick here
    eager = [r for r in rows if r["row"].startswith("tcn") and r["row"].endswith(", high")]
    best = min(eager, key=lambda r: r["fwd_bwd_ms"] + r["fwd_ms"])
    print(f"fastest eager TCN at matmul_precision=high (forward + training step): {best['row']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": name, "batch": n, "rows": rows, "fastest_eager": best["row"]}, f, indent=2)


if __name__ == "__main__":
    main()

"""Ship a SigLoMa training checkpoint as ``siglona/assets/siglona_policy.pt`` (what
``python evaluate.py`` evaluates by default): actor, critic, counters and metadata; the optimiser
state and the curriculum's replay store are left out (not needed to evaluate or export).

    python tools/ship_policy.py outputs/<run>/checkpoint.pt [--note "trained on ..."]
"""

import argparse
from pathlib import Path

import torch

from siglona.evaluation import shipped_policy_path
from siglona.ppo import load_checkpoint, save_checkpoint


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--out", default=str(shipped_policy_path()))
    ap.add_argument("--note", default="", help="stored as meta.note (device, budget, command)")
    args = ap.parse_args()
    state = load_checkpoint(args.checkpoint, map_location="cpu")
    if "config" not in state.get("meta", {}):
        raise ValueError(f"{args.checkpoint} holds no training config (meta.config)")
    keep = {k: state[k] for k in ("actor", "critic", "iteration", "frames", "lr", "meta")}
    keep["meta"] = dict(keep["meta"], shipped_from=str(Path(args.checkpoint).name), note=args.note)
    save_checkpoint(Path(args.out), keep)
    back = torch.load(args.out, weights_only=True)
    print(f"{args.out}: iteration {back['iteration']}, {back['frames']:.3e} frames, "
          f"{Path(args.out).stat().st_size / 2**20:.2f} MiB")


if __name__ == "__main__":
    main()

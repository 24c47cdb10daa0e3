"""Ship a SigLoMa training checkpoint as ``siglona/assets/siglona_policy.pt`` (what
``python evaluate.py`` evaluates by default): actor, critic, counters and metadata; the optimiser
state and the curriculum's replay store are left out (not needed to evaluate or export).

    python -m siglona.deploy.ship outputs/<run>/checkpoint.pt [--note "trained on ..."]
    python -m siglona.deploy.ship <ckpt> <ckpt> ... --out-dir <dir> [--prefix <name>]

With ``--out-dir``, each checkpoint is stripped into ``<dir>/<prefix>_it<iteration>.pt``.
"""

import argparse
from pathlib import Path

import torch

from siglona.eval.table1 import shipped_policy_path
from siglona.checkpoint import load_checkpoint, save_checkpoint


def ship(src: Path, state: dict, out: Path, note: str) -> None:
    """Write the actor, critic, counters and metadata (with ``note``) of ``state``, the
    checkpoint loaded from ``src``, to ``out``."""
    if "config" not in state.get("meta", {}):
        raise ValueError(f"{src} holds no training config (meta.config)")
    keep = {k: state[k] for k in ("actor", "critic", "iteration", "frames", "lr", "meta")}
    keep["meta"] = dict(keep["meta"], shipped_from=str(Path(src).name), note=note)
    save_checkpoint(Path(out), keep)
    back = torch.load(out, weights_only=True)
    print(f"{out}: iteration {back['iteration']}, {back['frames']:.3e} frames, "
          f"{Path(out).stat().st_size / 2**20:.2f} MiB")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", nargs="+")
    ap.add_argument("--out", default=None, help="the output file (one checkpoint; default: the shipped policy)")
    ap.add_argument("--out-dir", default=None, help="strip every checkpoint into this folder")
    ap.add_argument("--prefix", default="policy", help="with --out-dir: file names <prefix>_it<N>.pt")
    ap.add_argument("--note", default="", help="stored as meta.note (device, budget, command)")
    args = ap.parse_args()
    if args.out_dir is None:
        if len(args.checkpoint) != 1:
            ap.error("several checkpoints need --out-dir")
        src = Path(args.checkpoint[0])
        ship(src, load_checkpoint(src, map_location="cpu"), Path(args.out or shipped_policy_path()), args.note)
        return
    if args.out is not None:
        ap.error("--out and --out-dir exclude each other")
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for c in map(Path, args.checkpoint):
        state = load_checkpoint(c, map_location="cpu")
        ship(c, state, out_dir / f"{args.prefix}_it{state['iteration']}.pt", args.note)


if __name__ == "__main__":
    main()

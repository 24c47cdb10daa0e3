"""Export a trained actor (normaliser + encoders + MLP, deterministic action) to TorchScript and
ONNX, with the observation layout and normalisation written into the files' metadata.

``python -m siglona.deploy.export outputs/<run>/checkpoint.pt --out exported/``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from siglona.modules import export_actor
from siglona.checkpoint import load_checkpoint

OBS_LAYOUT = {
    "proprio": "[16]: projected gravity (3), base linear velocity in the base frame (3, m/s), base "
               "angular velocity in the base frame (3, rad/s), previous action (4, unclipped), task "
               "one-hot (short, long, release)",
    "sigma_short": "[5, 21]: the last 5 frames at 50 Hz, oldest first; each frame the 7 Sigma Points "
                   "[mu, mu+-a1, mu+-a2, mu+-a3] x (x, y, z) in the current camera frame (OpenCV: x right, "
                   "y down, z forward), metres",
    "sigma_long": "[10, 21]: frames t, t-10, ..., t-90 (5 Hz), oldest first, same layout",
    "policy_obs": "[230]: 5 frames x [angular velocity x 0.25, projected gravity, commands x (2, 2, 0.25, 1), "
                  "joint positions - default, joint velocities x 0.05, last action], oldest first",
}


def input_shapes(exported, train_cfg: dict) -> list[tuple[int, ...]]:
    """Per-sample shapes of the exported actor's inputs, in its input order."""
    from siglona.eval.table1 import policy_specs

    obs, _ = policy_specs(train_cfg)
    return [tuple(obs[k].shape[1:]) for k in exported.input_keys]


def example_inputs(shapes, batch: int = 1, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random inputs of the given per-sample shapes (for tracing and checks)."""
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn((batch, *shape), generator=g) for shape in shapes)


def metadata(exported, state: dict, shapes) -> dict:
    meta = state.get("meta", {})
    cfg = json.loads(meta["config"]) if "config" in meta else {}
    return {
        "format": "siglona-actor/1",
        "inputs": [{"key": str(k), "shape": list(s), "layout": OBS_LAYOUT.get(str(k), "")}
                   for k, s in zip(exported.input_keys, shapes)],
        "output": "action [4]: v_x, v_y (m/s), w_z (rad/s), pitch (rad) before the clip of table 6"
                  if cfg.get("task", {}).get("name") == "siglona" else "action",
        "normalization": "included: (x - mean) / sqrt(var + eps) per feature with the running statistics "
                         "saved in the module",
        "commit": meta.get("commit", "unknown"),
        "iteration": int(state.get("iteration", 0)),
        "config": cfg,
    }


def export(checkpoint: str | Path, out_dir: str | Path, onnx: bool = True) -> dict[str, Path]:
    """Write ``actor.pt`` (TorchScript, metadata in its extra file ``siglona.json``) and, if the
    ``onnx`` package is present, ``actor.onnx`` (metadata in ``metadata_props``)."""
    from siglona.eval.table1 import actor_from_state

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state = load_checkpoint(checkpoint, map_location="cpu")
    actor = actor_from_state(state)
    exported = export_actor(actor).eval()
    if exported.recurrent:
        raise ValueError("exporting recurrent (gru) actors is not supported yet")
    shapes = input_shapes(exported, json.loads(state["meta"]["config"]))
    meta = metadata(exported, state, shapes)
    inputs = example_inputs(shapes)
    paths = {}
    traced = torch.jit.trace(exported, inputs)
    paths["torchscript"] = out_dir / "actor.pt"
    torch.jit.save(traced, str(paths["torchscript"]), _extra_files={"siglona.json": json.dumps(meta)})
    if onnx:
        try:
            import onnx as _onnx
        except ImportError:
            _onnx = None
        if _onnx is not None:
            paths["onnx"] = out_dir / "actor.onnx"
            names = [str(k).replace("'", "").replace("(", "").replace(")", "").replace(", ", "_") for k in exported.input_keys]
            torch.onnx.export(exported, inputs, str(paths["onnx"]), input_names=names, output_names=["action"],
                              dynamic_axes={n: {0: "batch"} for n in names + ["action"]}, dynamo=False)
            model = _onnx.load(str(paths["onnx"]))
            entry = model.metadata_props.add()
            entry.key, entry.value = "siglona", json.dumps(meta)
            _onnx.save(model, str(paths["onnx"]))
    (out_dir / "actor.json").write_text(json.dumps(meta, indent=2))
    return paths


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--out", default="exported")
    ap.add_argument("--no-onnx", action="store_true")
    args = ap.parse_args(argv)
    for kind, path in export(args.checkpoint, args.out, onnx=not args.no_onnx).items():
        print(f"{kind}: {path}")


if __name__ == "__main__":
    main()

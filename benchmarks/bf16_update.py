"""How far the bf16 PPO update of ``speed=auto`` is from a float32 one, against minibatch noise.

``speed=auto`` runs the update's loss forward under bf16 autocast (parameters, Adam, GAE and the
collection stay float32). This script takes one real batch from a policy, then for each of a few
minibatches computes the loss gradients twice, in float32 and under bf16 autocast, with the
same parameters and the same dropout masks. It prints, per minibatch:

* the cosine and the relative error ``|g_bf16 - g_f32| / |g_f32|`` of the actor's and the
  critic's gradients;
* for scale, the cosine of the float32 actor gradient with the previous minibatch's: what one
  draw of 8192 samples moves the update by anyway;
* the gradient of the actor's state-independent log-std (one number per action), whose
  systematic shift would change how fast exploration shrinks;

and the same cosine and error for the gradients summed over all the minibatches, where the
sampling noise of each averages down and a bias of bf16 (a rounding that pushes one way) stays.

    python benchmarks/bf16_update.py [--checkpoint <checkpoint.pt>] [--envs 512] [--minibatches 6]
        [--device cpu|cuda] [--float32 none|encoder|actor_head] [--set key=value ...]

``--float32`` runs one part of the networks in float32 inside the bf16 pass, to find which part
the error comes from. ``--json`` keeps every row, with the loss terms of both passes. The
checkpoint defaults to the shipped SigLoMa policy; ``--set`` takes config overrides for the env
and policy it is rebuilt with (``+experiment=siglona`` first). A CPU runs bf16 autocast with
its own kernels; both devices round the products' inputs to bf16 and accumulate in float32.
"""

from __future__ import annotations

import argparse
import json
import statistics
import warnings
from pathlib import Path

import torch

def _cos_err(ref: torch.Tensor, other: torch.Tensor) -> tuple[float, float]:
    cos = torch.nn.functional.cosine_similarity(ref, other, dim=0)
    return float(cos), float((other - ref).norm() / ref.norm())


def _float32_inside(module: torch.nn.Module) -> None:
    """Run ``module`` in float32 inside an autocast region (its tensor inputs cast to float32)."""
    forward = module.forward

    def run(*args):
        with torch.autocast(args[0].device.type, enabled=False):
            return forward(*[a.float() if torch.is_tensor(a) and a.is_floating_point() else a for a in args])

    module.forward = run


PARTS = ("none", "encoder", "actor_head")


def measure(checkpoint: str | None, envs: int, minibatches: int, device: str, overrides=(), steps: int = 200,
            seed: int = 0, float32: str = "none") -> list[dict]:
    """One row a minibatch (see the module's docstring); ``float32`` names a part of the networks
    that the bf16 pass runs in float32 anyway (``encoder``: the Sigma Point encoders of the actor
    and the critic, their TCNs; ``actor_head``: the actor's MLP), to find where the error arises."""
    if float32 not in PARTS:
        raise ValueError(f"float32 must be one of {PARTS}, got {float32!r}")
    from siglona.bench import _compose
    from siglona.checkpoint import load_checkpoint
    from siglona.config import from_dict, to_container
    from siglona.envs.pipeline import make_env
    from siglona.eval.table1 import resolve_checkpoint
    from siglona.modules import build_policy
    from siglona.modules.encoders import SigmaEncoder
    from siglona.modules.policy import ActorHead
    from siglona.rl.ppo import PPO, PPOConfig
    from siglona.speed import EAGER

    cfg = _compose(["+experiment=siglona", f"device={device}", f"env.num_envs={envs}", *overrides])
    torch.manual_seed(seed)
    env = make_env(cfg, device, speed=EAGER)
    parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
    for t in parts.primers:
        env.append_transform(t)
    kind = {"encoder": SigmaEncoder, "actor_head": ActorHead}.get(float32)
    if kind is not None:
        for module in [*parts.actor.modules(), *parts.critic.modules()]:
            if isinstance(module, kind):
                _float32_inside(module)
    algo_cfg = from_dict(PPOConfig, cfg.algo, "algo")
    algo = PPO(parts, algo_cfg, envs, device, speed=EAGER)
    state = load_checkpoint(resolve_checkpoint(checkpoint or "default"), map_location=device)
    with warnings.catch_warnings():  # a shipped policy has no optimiser state, which this does not need
        warnings.simplefilter("ignore")
        algo.load_state_dict(state)
    env.set_seed(seed)
    algo._train_mode(False)
    with torch.no_grad():
        td = env.rollout(steps, parts.actor, break_when_any_done=False)
        batch = td[:, -algo_cfg.steps_per_env * 4:]  # the last steps: mid-episode, past the resets
        algo._advantages(batch)
    algo._train_mode(True)
    data = batch.reshape(-1).select(*algo._minibatch_keys(), strict=False)
    names = [n for n, p in algo.loss.named_parameters() if p.requires_grad]
    params = [p for p in algo.loss.parameters() if p.requires_grad]
    actor = torch.cat([torch.full((p.numel(),), n.startswith("actor"), device=device) for n, p in zip(names, params)])
    log_std = next(i for i, n in enumerate(names) if n.endswith("state_independent_scale"))
    size = min(int(cfg.algo.minibatch_size), data.shape[0])  # the training minibatch where the batch allows
    gen = torch.Generator(device="cpu").manual_seed(seed + 1)
    rows, previous = [], None
    for k in range(minibatches):
        mb = data[torch.randperm(data.shape[0], generator=gen)[:size].to(device)]
        grads, losses = {}, {}
        for bf16 in (False, True):
            torch.manual_seed(seed + 100 + k)  # the same dropout masks in both passes
            algo._amp = bf16
            out = algo._backward(algo.loss, mb)
            grads[bf16] = [p.grad.detach().clone() if p.grad is not None else torch.zeros_like(p) for p in params]
            losses[bf16] = {key: float(out[key].detach().float().mean())
                            for key in ("loss_objective", "loss_critic", "loss_entropy") if key in out.keys()}
        f32 = torch.cat([g.flatten() for g in grads[False]]).double()
        b16 = torch.cat([g.flatten() for g in grads[True]]).double()
        rows.append({
            "minibatch": k, "samples": size,
            "actor": _cos_err(f32[actor], b16[actor]), "critic": _cos_err(f32[~actor], b16[~actor]),
            "actor_vs_previous_f32": None if previous is None else _cos_err(previous, f32[actor])[0],
            "log_std_grad_f32": grads[False][log_std].flatten().tolist(),
            "log_std_grad_bf16": grads[True][log_std].flatten().tolist(),
            "loss_f32": losses[False], "loss_bf16": losses[True],
        })
        previous = f32[actor]
        sums = (f32, b16) if k == 0 else (sums[0] + f32, sums[1] + b16)
    # over all minibatches together: sampling noise averages down by sqrt(minibatches), a bias of
    # bf16 (a rounding that always pushes one way) does not
    rows.append({"minibatch": "all", "samples": size, "actor": _cos_err(sums[0][actor], sums[1][actor]),
                 "critic": _cos_err(sums[0][~actor], sums[1][~actor]), "actor_vs_previous_f32": None})
    return rows


def _table(rows: list[dict], device: str) -> str:
    lines = [f"bf16 against float32 PPO gradients, {device}, {rows[0]['samples']} samples a minibatch",
             "| minibatch | actor cos | actor rel. err | critic cos | critic rel. err | actor cos to previous f32 |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        if r["minibatch"] == "all":
            lines.append(f"| all, summed | {r['actor'][0]:.4f} | {r['actor'][1]:.3f} | {r['critic'][0]:.4f} | "
                         f"{r['critic'][1]:.3f} | |")
            continue
        prev = "-" if r["actor_vs_previous_f32"] is None else f"{r['actor_vs_previous_f32']:.3f}"
        lines.append(f"| {r['minibatch']} | {r['actor'][0]:.4f} | {r['actor'][1]:.3f} | {r['critic'][0]:.4f} | "
                     f"{r['critic'][1]:.3f} | {prev} |")
    per = [r for r in rows if r["minibatch"] != "all"]
    shift = [[b - f for f, b in zip(r["log_std_grad_f32"], r["log_std_grad_bf16"])] for r in per]
    scale = [[abs(f) for f in r["log_std_grad_f32"]] for r in per]
    dims = len(shift[0])
    lines += ["", "| log-std gradient, action | mean bf16 - f32 | mean abs(f32) |", "|---|---|---|"]
    for d in range(dims):
        mean_shift, mean_abs = statistics.mean(s[d] for s in shift), statistics.mean(s[d] for s in scale)
        lines.append(f"| {d} | {mean_shift:+.2e} | {mean_abs:.2e} |")
    across = [r["actor_vs_previous_f32"] for r in rows if r["actor_vs_previous_f32"] is not None]
    lines.append("")
    lines.append(f"median actor cosine, bf16 to f32: {statistics.median(r['actor'][0] for r in per):.4f}; "
                 f"float32 minibatch to the previous: {statistics.median(across):.3f}" if across else "")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None,
                    help="a training checkpoint or shipped policy (default: the shipped one)")
    ap.add_argument("--envs", type=int, default=512, help="worlds of the rollout that gives the batch")
    ap.add_argument("--minibatches", type=int, default=6)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--float32", choices=PARTS, default="none",
                    help="a part that the bf16 pass runs in float32 all the same (where does the error arise?)")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides, e.g. policy.encoder=mlp")
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args(argv)
    if args.minibatches < 2:
        ap.error("--minibatches must be at least 2 (the scale column compares consecutive minibatches)")
    rows = measure(args.checkpoint, args.envs, args.minibatches, args.device, args.set, float32=args.float32)
    print(_table(rows, args.device + ("" if args.float32 == "none" else f", {args.float32} in float32")))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()

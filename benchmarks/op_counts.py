"""Torch ops (≈ kernel launches on CUDA) per env step and per PPO minibatch, by source function.

On a GPU the batched step is bound by launches and Python, not by arithmetic, so the op count is a
device-independent measure of that overhead (one caveat: on the CPU ``clip_grad_norm_`` and Adam
loop over the parameters, on CUDA they use foreach / fused kernels). Runs on the CPU:

    python benchmarks/op_counts.py [--top 12] [--speed eager|auto]

``--speed eager`` (the default) counts every op of the eager run. ``--speed auto`` runs the parts
of what ``speed=auto`` runs on a GPU that also run on a CPU (the env's steps, the reset, the
perception transforms, the policy call and the loss through ``torch.compile``; sync-free partial
resets; the Warp perception kernels): the compiled functions run compiled and only the ops
dispatched outside them count, i.e. what stays eager on a GPU outside its CUDA graphs. ``--set``
passes other config overrides to the SigLoMa task.

``--bytes`` also sums the bytes that the ops write (their outputs; views and empty allocations
write nothing), by source. Once the step runs as a CUDA graph its launches cost little and the
elementwise kernels of the perception are bound by memory, so this is a measure of their work that
needs no GPU. Warp kernels (the physics, the masked reset's and the Warp perception's kernels) are
not torch ops and are not counted, and a compiled GPU step fuses much of what the eager ops write.
"""

from __future__ import annotations

import argparse
import collections
import traceback
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

ROOT = Path(__file__).resolve().parents[1]


def _package_dir() -> str:
    """The installed ``siglona`` package's folder: frames are siglona's when their file lies in it,
    whatever the folder of the checkout is called (a clone named ``siglona`` holds ``tests/`` and
    ``benchmarks/`` under a ``/siglona/`` path too)."""
    import siglona

    return str(Path(siglona.__file__).resolve().parent) + "/"


class OpCounter(TorchDispatchMode):
    """Counts aten ops, attributed to the innermost siglona function on the stack."""

    def __init__(self):
        super().__init__()
        self.total = 0
        self.where = collections.Counter()
        self.bytes = 0  # bytes of the ops' outputs (not of views or empty allocations): what they write
        self.bytes_where = collections.Counter()
        self.package = _package_dir()

    @classmethod
    def ignore_compile_internals(cls) -> bool:
        return True  # torch.compile'd functions run compiled: their fused kernels are not counted

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.total += 1
        frames = [f for f in traceback.extract_stack(limit=40) if f.filename.startswith(self.package)]
        where = f"{frames[-1].filename[len(self.package):]}:{frames[-1].name}" if frames else "torchrl / tensordict"
        self.where[where] += 1
        out = func(*args, **(kwargs or {}))
        writes_nothing = func.is_view or func.name().startswith("aten::empty")  # a view, an allocation
        written = 0 if writes_nothing else sum(
            t.numel() * t.element_size() for t in torch.utils._pytree.tree_leaves(out) if isinstance(t, torch.Tensor))
        self.bytes += written
        self.bytes_where[where] += written
        return out


def count(fn):
    with OpCounter() as c:
        fn()
    return c


def speed_plan(speed: str, cfg):
    """The plan of ``--speed`` for a run config on this CPU: ``eager``, or ``auto``'s plan on a GPU
    without the parts that need one (the CUDA graphs of the physics, the collection and the update,
    and bf16 products)."""
    from siglona.speed import EAGER, plan_for

    if speed == "eager":
        return EAGER
    return plan_for(cfg, "cuda", quiet=True).replace(physics_graph=False, cudagraph_rollout=False,
                                                     cudagraph_update=False, bf16=False)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--bytes", action="store_true",
                    help="also the bytes that the eager ops write (their outputs), by source")
    ap.add_argument("--speed", choices=("eager", "auto"), default="eager",
                    help="eager: every op; auto: what speed=auto leaves eager on a GPU outside its CUDA graphs")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="config overrides of the SigLoMa task")
    args = ap.parse_args(argv)
    from hydra import compose, initialize_config_dir

    from siglona.config import from_dict, to_container
    from siglona.modules import build_policy
    from siglona.envs.pipeline import make_env
    from siglona.rl.ppo import PPO, PPOConfig

    rows = []
    for task, ov in [("locomotion", ["task=locomotion"]), ("siglona", ["+experiment=siglona", *args.set])]:
        with initialize_config_dir(str(ROOT / "conf"), version_base=None):
            cfg = compose("config", ["device=cpu", f"env.num_envs={args.num_envs}", *ov])
        plan = speed_plan(args.speed, cfg)
        env = make_env(cfg, "cpu", speed=plan)
        parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
        pc = from_dict(PPOConfig, to_container(cfg.algo), "algo")
        ppo = PPO(parts, pc, args.num_envs, "cpu", speed=plan)
        # the collector's policy call, compiled as the trainer compiles it
        actor = torch.compile(ppo.rollout_policy) if plan.compile_policy else ppo.rollout_policy
        td = env.reset()
        with torch.no_grad():
            td = actor(td)
            env.step(td.clone())
            step = count(lambda: env.step(td.clone()))
            actor(td.clone())  # compiles, where the policy call is compiled
            act = count(lambda: actor(td.clone()))
            half = (torch.arange(args.num_envs) % 2 == 0).view(-1, 1)

            def partial_reset():  # every other world, as the collector's reset after a done
                env.reset(td.clone().set("_reset", half))

            partial_reset()  # compiles, where anything is compiled
            reset = count(partial_reset)
            batch = env.rollout(pc.steps_per_env, parts.actor, break_when_any_done=False, auto_reset=True)
            ppo._advantages(batch)  # GAE, as the update runs it
        mb = batch.reshape(-1)[: ppo.minibatch]  # one minibatch of the configured size

        def minibatch():
            out = ppo._loss_fn(mb)  # the loss, compiled where the plan compiles it
            total = out["loss_objective"] + out["loss_critic"] + out.get("loss_entropy", 0.0)
            ppo.optim.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(ppo.loss.parameters(), pc.max_grad_norm)

        minibatch()  # compiles, where the loss is compiled
        upd = count(minibatch)
        rows.append((task, step, reset, act, upd))
        env.close()

    print(f"speed={args.speed}: {plan.summary()}\n")
    print("| task | env step (with transforms) | partial reset (half the worlds) | policy forward "
          "| PPO minibatch (loss + backward + clip) |")
    print("|---|---|---|---|---|")
    for task, step, reset, act, upd in rows:
        print(f"| {task} | {step.total} | {reset.total} | {act.total} | {upd.total} |")
    if args.bytes:
        print(f"\nMB written by the ops ({args.num_envs} worlds)")
        print("| task | env step (with transforms) | partial reset (half the worlds) | policy forward "
              "| PPO minibatch |")
        print("|---|---|---|---|---|")
        for task, *cs in rows:
            print(f"| {task} | " + " | ".join(f"{c.bytes / 1e6:.2f}" for c in cs) + " |")
    for task, step, reset, _, _ in rows:
        for name, c in (("env step", step), ("partial reset", reset)):
            print(f"\n{task} {name}, top sources:")
            top = c.bytes_where.most_common(args.top) if args.bytes else c.where.most_common(args.top)
            for where, _ in top:
                mb = f"  {c.bytes_where[where] / 1e6:8.2f} MB" if args.bytes else ""
                print(f"  {c.where[where]:5d}{mb}  {where}")


if __name__ == "__main__":
    main()

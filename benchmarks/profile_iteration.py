"""Where a SigLoMa training iteration spends its time, on the device that runs it.

For each region (an env step with the transforms, the policy forward, one collector step with
its partial reset, collection of one batch without resets, GAE of one batch, the PPO update of
one batch, GAE included) it prints wall-clock per call, the GPU kernel time inside it, the
GPU's busy share (kernel time / wall: far below 100 % means the region waits on launches and
Python, not on arithmetic), kernel launches per call, and the top ops by time. Run on a GPU:

    python benchmarks/profile_iteration.py --num-envs 16384 [--compile] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

ROOT = Path(__file__).resolve().parents[1]


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def measure(fn, calls: int, device, top: int = 8):
    """Profile ``calls`` calls of ``fn`` (after one warm-up call); returns a dict of the numbers."""
    fn()
    _sync(device)
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.device(device).type == "cuda" else [])
    with profile(activities=acts) as prof:
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        _sync(device)
        wall = (time.perf_counter() - t) / calls
    events = prof.key_averages()
    gpu = [e for e in events if e.device_type.name == "CUDA"]
    kernel_s = sum(e.self_device_time_total for e in gpu) / 1e6 / calls
    launches = sum(e.count for e in gpu) / calls
    by_time = sorted(gpu or events, key=lambda e: -(e.self_device_time_total if gpu else e.self_cpu_time_total))
    tops = [(e.key[:100], (e.self_device_time_total if gpu else e.self_cpu_time_total) / 1e3 / calls, e.count / calls)
            for e in by_time[:top]]
    return {"wall_ms": wall * 1e3, "kernel_ms": kernel_s * 1e3, "busy": kernel_s / wall if wall else 0.0,
            "launches": launches, "top": tops}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--num-envs", type=int, default=None)
    ap.add_argument("--compile", action="store_true", help="algo.compile=true for the update")
    ap.add_argument("--controller", default="default")
    ap.add_argument("--json", default=None)
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="config overrides, e.g. task.compile=false matmul_precision=highest")
    args = ap.parse_args(argv)
    from hydra import compose, initialize_config_dir

    from siglona.config import from_dict, to_container
    from siglona.modules import build_policy
    from siglona.ppo import PPO, PPOConfig
    from siglona.runner import apply_matmul_precision, make_env

    dev = args.device
    n = args.num_envs or (16384 if torch.device(dev).type == "cuda" else 32)
    with initialize_config_dir(str(ROOT / "conf"), version_base=None):
        cfg = compose("config", [f"device={dev}", f"env.num_envs={n}", "+experiment=siglona",
                                 f"task.controller={args.controller}", "logger.backends=[csv]", *args.set])
    apply_matmul_precision(cfg, dev)  # as training does (TF32 on CUDA by default)
    env = make_env(cfg, dev)
    parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
    for t in parts.primers:
        env.append_transform(t)
    parts.actor.to(dev), parts.critic.to(dev)
    algo = from_dict(PPOConfig, cfg.algo, "algo")
    algo.compile = args.compile
    ppo = PPO(env, parts, algo, run_dir=tempfile.mkdtemp(), progress=False)
    ppo._train_mode(False)  # collection runs without dropout (PPO._update switches to train and back)
    state = {"td": env.reset()}
    actor = ppo.rollout_policy

    def env_step():
        with torch.no_grad():
            td = env.rand_step(state["td"])
            state["td"] = td["next"].exclude("reward", "done", "terminated", "truncated", "success")

    def policy_forward():
        with torch.no_grad():
            actor(state["td"].clone(False))

    loop = {"td": env.reset()}

    def collector_step():  # what the collector does each step: policy, step, partial reset
        with torch.no_grad():
            td = actor(loop["td"])
            _, loop["td"] = env.step_and_maybe_reset(td)

    rollout = {}

    def collect():
        with torch.no_grad():
            rollout["batch"] = env.rollout(algo.steps_per_env, actor, auto_reset=False,
                                           break_when_any_done=False, tensordict=env.reset())

    def update():
        ppo._update(rollout["batch"].clone())

    def gae():  # the part of the update before its minibatches (eager, also with the update graph)
        with torch.no_grad():
            ppo._advantages(rollout["batch"].clone())

    def warm_update():  # algo.cudagraph_update: the eager warm-up, then the capture and its first replay
        for _ in range(ppo.update_graph.warmup + 1):
            update()
        return "captured" if ppo.update_graph.captured else "capture failed: eager"

    graphed = {}

    def collect_graphed():  # algo.cudagraph_rollout: one replay of the captured batch
        graphed["col"].next_batch()

    for _ in range(5):  # first episodes end staggered: from here on worlds reset every step
        collector_step()
    regions = [("env step + transforms", env_step, 10), ("policy forward", policy_forward, 10),
               ("collector step, resets", collector_step, 10),
               (f"rollout of {algo.steps_per_env} steps", collect, 2), ("GAE (one batch)", gae, 3),
               ("PPO update (one batch)", update, 2)]
    if algo.cudagraph_update:  # the label says whether the graph was captured (known after the rollout)
        regions[-1] = (None, update, 2)
    if algo.cudagraph_rollout:
        from siglona.graphed import GraphedCollector

        col = graphed["col"] = GraphedCollector(env, actor, algo.steps_per_env)
        for _ in range(col.warmup + 1):  # the eager warm-up, then the capture and its first replay
            col.next_batch()
        state_graph = "captured" if col.captured else "capture failed: eager"
        regions.append((f"graphed rollout ({state_graph})", collect_graphed, 5))
    name = torch.cuda.get_device_name(dev) if torch.device(dev).type == "cuda" else "cpu"
    out = {"device": name, "num_envs": n, "compile": args.compile, "overrides": args.set, "regions": {}}
    extra = f", {' '.join(args.set)}" if args.set else ""
    print(f"siglona profile on {name}, {n} worlds, compile={args.compile}{extra}")
    print(f"{'region':<26}{'wall ms':>10}{'GPU kernel ms':>15}{'GPU busy':>10}{'launches':>10}")
    for label, fn, calls in regions:
        if label is None:
            label = f"PPO update (one batch, {warm_update()})"
        r = measure(fn, calls, dev, args.top)
        out["regions"][label] = r
        print(f"{label:<26}{r['wall_ms']:>10.2f}{r['kernel_ms']:>15.2f}{r['busy']:>9.0%}{r['launches']:>10.0f}", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=2))
    for label, r in out["regions"].items():
        print(f"\n{label}: top ops (ms per call, calls per call)")
        for key, ms, cnt in r["top"]:
            print(f"  {ms:9.3f}  {cnt:7.1f}  {key}")


if __name__ == "__main__":
    main()

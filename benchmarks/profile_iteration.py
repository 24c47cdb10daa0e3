"""Where a SigLoMa training iteration spends its time, on the device that runs it.

For each region (an env step with the transforms, the policy forward, one collector step with
its partial reset, collection of one batch without resets, GAE of one batch, the PPO update of
one batch, GAE included) it prints wall-clock per call, the GPU kernel time inside it, the
GPU's busy share (kernel time / wall: far below 100 % means the region waits on launches and
Python, not on arithmetic), kernel launches per call, and the top ops by time. Run on a GPU:

    python benchmarks/profile_iteration.py --num-envs 16384 [--speed auto|eager] [--json out.json]

``--speed`` is the run's speed plan (``auto``, the default: what training runs on this device;
``eager``: every part eagerly, in float32).

Each region's kernels are also summed by kind: the physics (the Warp kernels of the region
``physics``, ``decimation`` x ``mjw.step`` of the bench's own model, which the ratio of
``siglona.bench`` divides by), other Warp kernels (the partial reset's, the masked reset's and the
Warp perception's), Triton (``torch.compile``'d code) and the rest (ATen, cuBLAS, copies): the
kernels that are not physics are what a collection at 0.6x of the physics may add. ``--json`` keeps
every kernel of every region (name, launches and ms per call). Under the plan's
``cudagraph_rollout`` the graphed rollout is the collector that training makes
(``Trainer.make_collector``, its policy call compiled under the plan's ``compile_policy``); under
its ``cudagraph_update`` the update's row says whether its graph was captured.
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
    rows = [(e.key, (e.self_device_time_total if gpu else e.self_cpu_time_total) / 1e3 / calls, e.count / calls)
            for e in by_time]
    return {"wall_ms": wall * 1e3, "kernel_ms": kernel_s * 1e3, "busy": kernel_s / wall if wall else 0.0,
            "launches": launches, "top": [(k[:100], ms, n) for k, ms, n in rows[:top]],
            "kernels": rows if gpu else []}


KINDS = ("physics", "other Warp", "Triton", "ATen, cuBLAS, copies")


def kind(name: str, physics: set) -> str:
    """Which of :data:`KINDS` a kernel of this name is (``physics``: the names of the physics region)."""
    if name in physics:
        return KINDS[0]
    if name.endswith("_cuda_kernel_forward") or name.startswith("memset32"):  # Warp's kernels and its memset
        return KINDS[1]
    return KINDS[2] if name.startswith("triton_") else KINDS[3]


def by_kind(kernels, physics: set) -> dict:
    """``{kind: (ms, launches)}`` per call of a region's ``kernels`` rows."""
    out = {k: [0.0, 0.0] for k in KINDS}
    for name, ms, n in kernels:
        out[kind(name, physics)][0] += ms
        out[kind(name, physics)][1] += n
    return {k: tuple(v) for k, v in out.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--num-envs", type=int, default=None)
    ap.add_argument("--speed", choices=("auto", "eager"), default="auto",
                    help="the speed plan (auto: what training runs on this device)")
    ap.add_argument("--controller", default="default")
    ap.add_argument("--json", default=None)
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="config overrides, e.g. perception=kf5hz matmul_precision=highest")
    args = ap.parse_args(argv)
    from hydra import compose, initialize_config_dir

    from siglona.config import from_dict, to_container
    from siglona.envs.pipeline import make_env
    from siglona.modules import build_policy
    from siglona.rl.ppo import PPOConfig
    from siglona.rl.trainer import Trainer
    from siglona.runtime import apply_matmul_precision
    from siglona.speed import plan_for

    dev = args.device
    n = args.num_envs or (16384 if torch.device(dev).type == "cuda" else 32)
    with initialize_config_dir(str(ROOT / "conf"), version_base=None):
        cfg = compose("config", [f"device={dev}", f"env.num_envs={n}", "+experiment=siglona", f"speed={args.speed}",
                                 f"task.controller={args.controller}", "logger.writers=[csv]", *args.set])
    apply_matmul_precision(cfg, dev)  # as training does (TF32 on CUDA by default)
    plan = plan_for(cfg, dev)
    env = make_env(cfg, dev, speed=plan)
    parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
    for t in parts.primers:
        env.append_transform(t)
    parts.actor.to(dev), parts.critic.to(dev)
    algo = from_dict(PPOConfig, cfg.algo, "algo")
    trainer = Trainer(env, parts, algo, speed=plan, run_dir=tempfile.mkdtemp(), progress=False)
    ppo = trainer.algo
    ppo._train_mode(False)  # collection runs without dropout (PPO.update switches to train and back)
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

    def partial_reset():  # the collector step's partial reset alone (every step under the plan's sync_free_reset)
        with torch.no_grad():
            env.maybe_reset(loop["td"].clone(False))

    rollout = {}

    def collect():
        with torch.no_grad():
            rollout["batch"] = env.rollout(algo.steps_per_env, actor, auto_reset=False,
                                           break_when_any_done=False, tensordict=env.reset())

    def update():
        ppo.update(rollout["batch"].clone())

    def gae():  # the part of the update before its minibatches (eager, also with the update graph)
        with torch.no_grad():
            ppo._advantages(rollout["batch"].clone())

    def warm_update():  # the plan's cudagraph_update: the eager warm-up, then the capture and its first replay
        for _ in range(ppo.update_graph.warmup + 1):
            update()
        return "captured" if ppo.update_graph.captured else "capture failed: eager"

    graphed = {}

    def collect_graphed():  # the plan's cudagraph_rollout: one replay of the captured batch
        graphed["col"].next_batch()

    from siglona.envs.robot import RobotConfig, build_go2_model
    from siglona.envs.sim import SimConfig, WarpSim

    # the bench's physics row: its own model and sim (graph-captured mjw.step x decimation)
    sim = WarpSim(build_go2_model(RobotConfig()), SimConfig(nworld=n, device=dev))

    def physics():  # the physics of one batch
        for _ in range(algo.steps_per_env):
            sim.step()

    for _ in range(5):  # first episodes end staggered: from here on worlds reset every step
        collector_step()
    regions = [(f"physics of {algo.steps_per_env} steps", physics, 5),
               ("env step + transforms", env_step, 10), ("policy forward", policy_forward, 10),
               ("collector step, resets", collector_step, 10), ("partial reset", partial_reset, 10),
               (f"rollout of {algo.steps_per_env} steps", collect, 2), ("GAE (one batch)", gae, 3),
               ("PPO update (one batch)", update, 2)]
    if plan.cudagraph_update:  # the label says whether the graph was captured (known after the rollout)
        regions[-1] = (None, update, 2)
    if plan.cudagraph_rollout:
        from siglona.rl.graphed import GraphedCollector

        col = graphed["col"] = trainer.make_collector()  # as training collects (its policy call compiled too)
        assert isinstance(col, GraphedCollector)
        for _ in range(col.warmup + 1):  # the eager warm-up, then the capture and its first replay
            col.next_batch()
        state_graph = "captured" if col.captured else "capture failed: eager"
        regions.append((f"graphed rollout ({state_graph})", collect_graphed, 5))
    name = torch.cuda.get_device_name(dev) if torch.device(dev).type == "cuda" else "cpu"
    out = {"device": name, "num_envs": n, "speed": args.speed, "plan": plan.summary(), "overrides": args.set,
           "regions": {}}
    extra = f", {' '.join(args.set)}" if args.set else ""
    print(f"siglona profile on {name}, {n} worlds, speed={args.speed} ({plan.summary()}){extra}")
    print(f"{'region':<26}{'wall ms':>10}{'GPU kernel ms':>15}{'GPU busy':>10}{'launches':>10}")
    for label, fn, calls in regions:
        if label is None:
            label = f"PPO update (one batch, {warm_update()})"
        r = measure(fn, calls, dev, args.top)
        out["regions"][label] = r
        print(f"{label:<26}{r['wall_ms']:>10.2f}{r['kernel_ms']:>15.2f}{r['busy']:>9.0%}{r['launches']:>10.0f}", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=2))
    phys = {k for k, _, _ in out["regions"][regions[0][0]]["kernels"]}
    if phys:
        print("\nGPU kernel ms (launches) per call by kind: physics (the kernels of the physics region), "
              "other Warp, Triton, the rest")
        print(f"{'region':<34}" + "".join(f"{k:>24}" for k in KINDS))
        for label, r in out["regions"].items():
            r["by_kind"] = by_kind(r["kernels"], phys)
            print(f"{label:<34}" + "".join(f"{ms:>14.2f} ({cnt:>6.0f})" for ms, cnt in r["by_kind"].values()))
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=2))
    for label, r in out["regions"].items():
        print(f"\n{label}: top ops (ms per call, calls per call)")
        for key, ms, cnt in r["top"]:
            print(f"  {ms:9.3f}  {cnt:7.1f}  {key}")


if __name__ == "__main__":
    main()

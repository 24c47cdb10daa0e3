"""Throughput benchmark: ``python -m siglona.bench [--device cuda] [--nworld 1024 4096 ...]``.

Prints one table per device. Rows, each as env-steps/s and as a ratio to the raw physics rate
measured in the same run (policy steps, i.e. ``decimation`` physics steps each):

* ``physics``          graph-captured ``mjw.step`` x decimation on the Go2 model
* ``loco_env``         LocomotionEnv step (random actions)
* ``loco_collect``     the collection of a PPO iteration of the locomotion task
* ``loco_ppo``         one full PPO iteration of the locomotion task (collection + update)
* ``siglona_env``      LocoManipEnv step with the low-level controller (random actions)
* ``siglona_tf``       the same plus the perception transforms
* ``siglona_collect``  the collection of a SigLoMa PPO iteration (its policy included)
* ``siglona_ppo``      one full SigLoMa PPO iteration

Every row runs the config's speed plan (``speed=auto`` by default; ``--set speed=eager`` for the
eager baseline). The PPO rows report the last of ``--iterations`` iterations (the first ones
compile and capture). Every task and size compiles its functions anew
(``torch._dynamo.reset()``), with static shapes as one training run.
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def _rate(fn, steps: int, nworld: int, device, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    _sync(device)
    t = time.perf_counter()
    for _ in range(steps):
        fn()
    _sync(device)
    return steps * nworld / (time.perf_counter() - t)


def _compose(overrides):
    from hydra import compose, initialize_config_dir
    from pathlib import Path

    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        return compose("config", overrides=overrides)


def bench_physics(nworld, device, steps):
    from .envs.robot import RobotConfig, build_go2_model
    from .envs.sim import SimConfig, WarpSim

    sim = WarpSim(build_go2_model(RobotConfig()), SimConfig(nworld=nworld, device=device))
    return _rate(sim.step, steps, nworld, device)


def bench_task(task: str, nworld, device, steps, iterations, rows: set, controller=None, overrides=()):
    from .config import to_container
    from .modules import build_policy
    from siglona.rl.ppo import PPOConfig
    from siglona.rl.trainer import Trainer
    from siglona.speed import plan_for
    from .config import from_dict
    from siglona.envs.pipeline import make_env
    from siglona.runtime import apply_matmul_precision

    over = [f"device={device}", f"env.num_envs={nworld}", "logger.writers=[csv]"]
    over += ["task=locomotion"] if task == "loco" else []
    if task == "siglona" and controller:
        over += [f"task.controller={controller}"]
    cfg = _compose(over + list(overrides))
    apply_matmul_precision(cfg, device)
    # each task and size compiles anew and static, as a training run of one size does: after a first
    # size, torch.compile's automatic dynamic shapes would compile the loss and the policy call of
    # every later size (and task) for a symbolic batch
    torch._dynamo.reset()
    if torch.device(device).type == "cuda":  # the peak below is this task's, not the process's
        import gc

        gc.collect()  # the previous task's env and buffers
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    speed = plan_for(cfg, device)
    env = make_env(cfg, device, speed=speed)
    out = {}
    base = getattr(env, "base_env", env)
    td = env.reset()
    if f"{task}_env" in rows:
        def step_base():
            a = base.action_spec.rand()
            base._step(td.set("action", a))
        out[f"{task}_env"] = _rate(step_base, steps, nworld, device)
    parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
    for t in parts.primers:
        env.append_transform(t)
    parts.actor.to(device), parts.critic.to(device)
    if task == "siglona" and "siglona_tf" in rows:
        state = {"td": env.reset()}

        def step_tf():
            with torch.no_grad():
                state["td"] = env.rand_step(state["td"])
                state["td"] = state["td"]["next"].exclude("reward", "done", "terminated", "truncated", "success")
        out["siglona_tf"] = _rate(step_tf, steps, nworld, device)
    algo = from_dict(PPOConfig, cfg.algo, "algo")
    algo.max_iterations = iterations
    algo.save_every = 10**9
    algo.print_every = 1
    import tempfile

    if rows & {f"{task}_collect", f"{task}_ppo"}:
        with tempfile.TemporaryDirectory() as tmp:
            # the trainer's one line per iteration (fps, collect_fps) on stdout as it comes, so that a
            # run cut short keeps what it measured (a progress bar instead where stderr is a terminal)
            print(f"{nworld} worlds, {task}: {iterations} PPO iterations", flush=True)
            trainer = Trainer(env, parts, algo, speed=speed, run_dir=tmp, progress=True)
            logs = {}
            trainer.train(on_iteration=lambda t, l: logs.update(l))  # the last iteration's rates
        out[f"{task}_collect"] = logs.get("fps_collect", float("nan"))
        out[f"{task}_ppo"] = logs.get("fps", float("nan"))
    if torch.device(device).type == "cuda":
        # torch's allocations only (Warp keeps the physics state in its own memory pool)
        out[f"{task}_gpu_mem_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
    return out


ALL_ROWS = ("physics", "loco_env", "loco_collect", "loco_ppo", "siglona_env", "siglona_tf", "siglona_collect",
            "siglona_ppo")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--nworld", type=int, nargs="+", default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--rows", nargs="+", default=list(ALL_ROWS), choices=ALL_ROWS)
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--controller", default=None, help="low-level controller file for the SigLoMa rows "
                    "(default: the shipped one; throughput does not depend on its weights)")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="config overrides for every task, e.g. speed=eager matmul_precision=highest")
    args = ap.parse_args(argv)
    cuda = torch.device(args.device).type == "cuda"
    nworlds = args.nworld or ([1024, 4096, 8192, 16384] if cuda else [16, 64])
    steps = args.steps or (200 if cuda else 20)
    rows = set(args.rows)
    name = torch.cuda.get_device_name(args.device) if cuda else "cpu"
    results = {}
    for n in nworlds:
        r = {}
        here = rows
        if "physics" in here:
            r["physics"] = bench_physics(n, args.device, steps)
            print(f"{n} worlds, physics: {r['physics']:.4g} steps/s", flush=True)
        for task in ("loco", "siglona"):
            if here & {f"{task}_env", f"{task}_collect", f"{task}_ppo", f"{task}_tf"}:
                try:
                    r.update(bench_task(task, n, args.device, steps, args.iterations, here, args.controller,
                                        args.set))
                except Exception as err:  # keep the table going; say what failed
                    r[f"{task}_error"] = f"{type(err).__name__}: {err}"
        results[n] = r
        print(json.dumps({"nworld": n, **r}), flush=True)
        if args.json:  # after every size, so that a run cut short keeps what it measured
            with open(args.json, "w") as f:
                json.dump({"device": name, "overrides": args.set, "results": results}, f, indent=2)
    extra = f"; {' '.join(args.set)}" if args.set else ""
    print(f"\nsiglona throughput on {name} (env-steps/s; ratio to raw physics in the same run{extra})")
    w = max(len(r) for r in ALL_ROWS) + 1
    head = f"{'row':<{w}}" + "".join(f"{n:>22}" for n in nworlds)
    print(head)
    for row in ALL_ROWS:
        if row not in rows:
            continue
        line = f"{row:<{w}}"
        for n in nworlds:
            v = results[n].get(row)
            p = results[n].get("physics")
            line += f"{'-':>22}" if v is None else f"{v:>12.3g} ({v / p if p else float('nan'):>5.2f}x)".rjust(22)
        print(line)
    for n in nworlds:
        for k, v in results[n].items():
            if k.endswith("error") or k.endswith("mem_gb"):
                print(f"nworld={n} {k}: {v}")


if __name__ == "__main__":
    main()

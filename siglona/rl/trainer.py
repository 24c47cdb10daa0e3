"""The trainer: collect a batch, let PPO update, log, checkpoint, stop at the budget.

:func:`train` is what ``python train.py`` runs: it resolves the device and the speed plan once,
builds the env, the policy and :class:`Trainer`, resumes if asked, and trains. :class:`Trainer`
is the loop (as rsl_rl's runner beside its algorithm): the collector (TorchRL's ``Collector``, or
one CUDA graph a batch under the speed plan), :class:`siglona.rl.ppo.PPO`'s update, one line of
metrics a row in ``metrics.jsonl`` and the loggers, checkpoints every ``save_every`` iterations
and at the end, the iteration / minute / deadline budget, and SIGINT / SIGTERM, which end the
iteration in flight, save a checkpoint and exit with the signal.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
import warnings
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from siglona.checkpoint import check_policy_checkpoint, load_checkpoint, save_checkpoint, stored_config
from siglona.config import ConfigError, flatten, from_dict, to_container
from siglona.envs.pipeline import make_env
from siglona.rl.ppo import PPO, PPOConfig, minibatch_rows
from siglona.runtime import apply_matmul_precision, git_commit, resolve_device
from siglona.speed import EAGER, SpeedPlan, plan_for, recurrent_policy, without_speed_keys


class Trainer:
    """PPO's training loop on a batched TorchRL env.

    Args:
        env: a batched env (batch size [num_envs]) on the training device.
        parts: the policy parts of :func:`siglona.modules.build_policy`.
        cfg: :class:`siglona.rl.ppo.PPOConfig` (the algorithm's and the loop's keys).
        speed: the speed plan (:func:`siglona.speed.resolve_speed`).
        logger: a :class:`siglona.rl.loggers.MultiLogger` (or None).
        run_dir: where ``metrics.jsonl`` and the checkpoints go.
        get_extra_state / set_extra_state: ``() -> dict`` and ``(dict) -> None`` for env state that
            a resume needs besides the networks (the curriculum of the loco-manipulation env).
        progress: show progress (a bar on a terminal, else a line every ``print_every`` iterations).
    """

    def __init__(self, env, parts, cfg: PPOConfig, speed: SpeedPlan = EAGER, logger=None,
                 run_dir: str | Path = ".", get_extra_state=None, set_extra_state=None, progress: bool = True):
        self.env, self.parts, self.cfg, self.speed = env, parts, cfg, speed
        self.logger = logger
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.get_extra_state, self.set_extra_state = get_extra_state, set_extra_state
        self.progress = progress
        self.device = env.device
        if speed.cudagraph_rollout:
            if getattr(parts, "recurrent", False):
                raise ValueError("the speed plan's cudagraph_rollout is for feed-forward policies; resolve_speed "
                                 "leaves it off for a recurrent one")
            from siglona.rl.graphed import check_graphable

            check_graphable(env)
        self.algo = PPO(parts, cfg, num_envs=int(env.batch_size[0]), device=env.device, speed=speed)
        self.iteration = 0
        self.frames = 0
        self.meta: dict = {}  # strings saved with every checkpoint (resolved config, commit)
        self.stop_signal: int | None = None  # the signal that ended training, if one did
        self.elapsed = 0.0  # training seconds up to the last finished iteration, resumed runs included
        dist = torch.distributed
        self.rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else 0
        base = getattr(env, "base_env", env)
        self.summary_keys = tuple(getattr(base, "summary_keys", ()))

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        state = {**self.algo.state_dict(), "iteration": self.iteration, "frames": self.frames,
                 "elapsed_s": self.elapsed, "meta": dict(self.meta)}
        if self.get_extra_state is not None:
            state["extra"] = self.get_extra_state()
        return state

    def load_state_dict(self, state: dict, lr: float | None = None) -> None:
        """Continue from ``state``; ``lr``: the learning rate to go on with (None: the checkpoint's)."""
        self.algo.load_state_dict(state, lr=lr)
        self.iteration = int(state["iteration"])
        self.frames = int(state["frames"])
        self.elapsed = float(state.get("elapsed_s", 0.0))
        if self.set_extra_state is not None and "extra" in state:
            self.set_extra_state(state["extra"])
        elif self.set_extra_state is not None:
            warnings.warn("the checkpoint holds no env state (curriculum statistics, replay store): "
                          "the env's starts afresh", stacklevel=2)

    def save(self, name: str = "checkpoint.pt") -> Path:
        """Write a checkpoint (rank 0 only when distributed)."""
        path = self.run_dir / name
        if self.rank == 0:
            save_checkpoint(path, self.state_dict())
        return path

    # -- the loop ------------------------------------------------------------------------------
    def make_collector(self):
        """One batch of ``steps_per_env`` steps of every env per iteration, actions sampled: a
        :class:`siglona.rl.graphed.GraphedCollector` under the plan's ``cudagraph_rollout``,
        else TorchRL's ``Collector`` (its policy call compiled under ``compile_policy``)."""
        cfg, speed, policy = self.cfg, self.speed, self.algo.rollout_policy
        if speed.cudagraph_rollout:
            from siglona.rl.graphed import GraphedCollector

            if speed.compile_policy:
                policy = torch.compile(policy)
            return GraphedCollector(self.env, policy, cfg.steps_per_env, ExplorationType.RANDOM)
        return Collector(
            self.env, policy, frames_per_batch=self.algo.frames_per_batch, total_frames=-1,
            device=self.device, exploration_type=ExplorationType.RANDOM, trust_policy=True,
            auto_register_policy_transforms=False,  # siglona appends the policy's primers itself
            track_traj_ids=False,  # unused here, and counting new trajectories reads done.any() on the host each step
            compile_policy=speed.compile_policy or None,
        )

    def _out_of_time(self, start: float) -> bool:
        cfg = self.cfg
        late = cfg.max_minutes is not None and (time.perf_counter() - start) / 60.0 >= cfg.max_minutes
        return late or (cfg.deadline is not None and time.time() >= cfg.deadline)

    def _metrics(self, batch, train_logs: dict, t_last: float, t_collect: float, now: float) -> dict:
        """The iteration's logged values (one host sync for all of them)."""
        world = self.algo.world_size
        logs = {k: float(v) for k, v in train_logs.items()}
        logs["reward_step_mean"] = float(batch["next", "reward"].mean())
        if hasattr(self.env, "pop_stats"):
            logs.update({f"env/{k}": v for k, v in self.env.pop_stats().items()})
        n = batch.numel() * world  # env steps of all ranks
        logs.update(lr=self.algo.lr, frames=self.frames, fps=n / max(now - t_last, 1e-9),
                    fps_collect=n / max(t_collect - t_last, 1e-9), time_s=self.elapsed)
        return logs

    def _summary(self, logs: dict) -> str:
        extra = " ".join(f"{k}={logs[f'env/{k}']:.3f}" for k in self.summary_keys if f"env/{k}" in logs)
        return (f"[it {self.iteration}/{self.cfg.max_iterations} | {self.frames:.3e} frames | "
                f"{logs['time_s']:.0f}s] r={logs['reward_step_mean']:.4f} fps={logs['fps']:.0f} "
                f"collect_fps={logs['fps_collect']:.0f} lr={logs['lr']:.1e} {extra}").rstrip()

    def _on_signal(self, signum, frame):
        if self.stop_signal is not None:  # a second signal: stop now
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        self.stop_signal = signum
        print(f"siglona: {signal.Signals(signum).name}: finishing the iteration in flight, then saving a "
              "checkpoint (send it again to stop at once)", file=sys.stderr, flush=True)

    def _catch_signals(self):
        """SIGINT and SIGTERM set ``stop_signal`` while the loop runs (main thread only)."""
        import threading

        if threading.current_thread() is not threading.main_thread():
            return {}
        return {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def train(self, on_iteration=None) -> dict:
        """Collect and update until ``max_iterations``, ``max_minutes``, ``deadline`` or a signal;
        returns the last logs. ``on_iteration(trainer, logs)`` is called after each iteration."""
        cfg = self.cfg
        logs: dict = {}
        if self.iteration >= cfg.max_iterations:  # a resume at the budget: nothing to train
            self.save()
            return logs
        self.algo._train_mode(False)  # collection without dropout (the collector's spec probe included)
        collector = self.make_collector()
        if self.iteration == 0 and self.algo.normalizer is not None:
            self.algo.normalizer.update(self.env.reset())  # the observation statistics' first states
        bar = None
        if self.progress and sys.stderr.isatty():
            from tqdm.auto import tqdm

            bar = tqdm(total=cfg.max_iterations, initial=self.iteration, unit="it", dynamic_ncols=True)
        metrics = open(self.run_dir / "metrics.jsonl", "a")
        if self.progress and self.speed.warms_up:
            print("siglona: the first iteration compiles and captures the CUDA graphs (minutes on a fresh "
                  "machine; torch's and Warp's caches make later runs start sooner)", flush=True)
        first = self.iteration + 1  # this process's first iteration: its line tells the start-up time
        previous = self._catch_signals()
        start = t_last = time.perf_counter()
        sync = torch.device(self.device).type == "cuda" and (self.speed.cudagraph_rollout or self.speed.cudagraph_update)
        try:
            for batch in collector:
                if sync and self.speed.cudagraph_rollout:  # a replay returns at once: time the GPU's work
                    torch.cuda.synchronize(self.device)
                t_collect = time.perf_counter()
                train_logs = self.algo.update(batch)
                if sync and self.algo.update_graph is not None and self.algo.update_graph.captured:
                    torch.cuda.synchronize(self.device)
                base = getattr(self.env, "base_env", self.env)
                if self.algo.world_size > 1 and hasattr(base, "sync_distributed"):
                    base.sync_distributed()
                self.iteration += 1
                self.frames += batch.numel() * self.algo.world_size
                now = time.perf_counter()
                self.elapsed += now - t_last
                last = self.iteration >= cfg.max_iterations or self._out_of_time(start) or self.stop_signal
                if self.iteration % cfg.log_every == 0 or last:
                    logs = self._metrics(batch, train_logs, t_last, t_collect, now)
                    if self.logger is not None:
                        self.logger.log_metrics(logs, step=self.frames)
                    metrics.write(json.dumps({"iteration": self.iteration, **logs}) + "\n")
                    metrics.flush()
                    if bar is not None:
                        bar.set_postfix(r=f"{logs['reward_step_mean']:.3f}", fps=f"{logs['fps']:.0f}")
                    elif self.progress and (self.iteration % cfg.print_every == 0 or last or self.iteration == first):
                        print(self._summary(logs), flush=True)
                t_last = now
                if bar is not None:
                    bar.update(1)
                if self.iteration % cfg.save_every == 0:
                    self.save()
                if cfg.keep_every is not None and self.iteration % cfg.keep_every == 0:
                    self.save(f"checkpoint_it{self.iteration:06d}.pt")
                if on_iteration is not None:
                    on_iteration(self, logs)
                if last or self.stop_signal:
                    break
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
            self.save()
            collector.shutdown()
            metrics.close()
            if bar is not None:
                bar.close()
        return logs


def continue_metrics(run_dir: Path, source: Path, iteration: int) -> None:
    """Start ``run_dir/metrics.jsonl`` with the rows of ``source`` (a resumed run's metrics) up to
    ``iteration``, so that the resumed run's file has each iteration once."""
    rows = []
    if source.is_file():
        for line in source.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a line cut short by a killed run
                continue
            if int(row.get("iteration", 0)) <= iteration:
                rows.append(line)
    target = run_dir / "metrics.jsonl"
    tmp = target.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(r + "\n" for r in rows))
    os.replace(tmp, target)


def _architecture(config: dict) -> dict:
    """The policy keys that shape its parameters (not how its forward is computed)."""
    policy = {k: dict(v) if isinstance(v, dict) else v for k, v in config.get("policy", {}).items()}
    policy.get("tcn", {}).pop("impl", None)
    policy.get("gru", {}).pop("backend", None)
    return policy


RUN_KEYS = ("resume", "run_name", "commit", "world_size")  # differ between runs, not in what they train


def check_resume(state: dict, config: dict, path) -> dict:
    """The checkpoint ``state`` of ``path`` against this run's resolved ``config``: a policy of the
    same task, encoder and architecture, or one error that names both; returns the other config
    values this run changes, as {key: (checkpoint's, this run's)}."""
    check_policy_checkpoint(state, path, task=config["task"]["name"], encoder=config["policy"].get("encoder"),
                            run_name=config.get("run_name"))
    old = stored_config(state)
    if _architecture(old) != _architecture(config):
        a, b = flatten(_architecture(old)), flatten(_architecture(config))
        diff = ", ".join(f"policy.{k}: {a.get(k)!r} there, {b.get(k)!r} here" for k in sorted(set(a) | set(b))
                         if a.get(k) != b.get(k))
        raise ConfigError(f"resume={path}: its policy has another architecture ({diff})")
    a, b = flatten(without_speed_keys(old)), flatten(without_speed_keys(config))
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k) and k.split(".")[0] not in RUN_KEYS}


def _video_callback(cfg, lcfg, logger, parts, device, speed):
    """Every ``logger.video_every`` iterations, roll the current actor in a one-world copy of the
    SigLoMa env and log the ego view (Sigma Points drawn) and a third-person view."""
    if lcfg.video_every <= 0 or str(cfg.task.name) != "siglona":
        return None
    state = {}

    def callback(trainer, logs):
        if trainer.iteration % lcfg.video_every or state.get("off"):
            return
        from omegaconf import OmegaConf

        from siglona.envs.pipeline import make_siglona_env
        from siglona.eval.render import gl_available, record_rollout

        ok, why = gl_available()
        if not ok:
            warnings.warn(f"rollout videos off for this run: {why}")
            state["off"] = True
            return
        if "env" not in state:
            vcfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
            vcfg.env.num_envs = 1
            vcfg.task.stagger_start = False
            state["env"] = make_siglona_env(vcfg, device, speed=EAGER)
            for t in parts.make_primers() if parts.recurrent else []:
                state["env"].append_transform(t)
        policy = parts.rollout_policy if parts.recurrent else parts.actor
        video = record_rollout(state["env"], policy)
        if video is None:
            return
        for name, frames in video.items():
            logger.log_video(f"video/{name}", torch.from_numpy(frames).unsqueeze(0), step=trainer.frames)

    return callback


def init_distributed(device: str) -> tuple[int, int, str]:
    """(rank, world size, device of this rank). Under ``torchrun`` (WORLD_SIZE > 1) this joins the
    process group (NCCL on CUDA, gloo on CPU) and gives each rank its own GPU."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    rank, local = dist.get_rank(), int(os.environ.get("LOCAL_RANK", "0"))
    if device.startswith("cuda"):
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    return rank, world, device


def close_distributed() -> None:
    """Leave the process group, if one was joined: a barrier first, so that no rank tears its
    connections down while a peer still has a collective in flight (gloo aborts on that)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def _plot_curves(run_dir: Path) -> None:
    """``curves.png`` beside the run's ``metrics.jsonl`` (success by task, reward terms, the
    curriculum, against env steps and wall clock); a figure that fails is a warning, not an error."""
    try:
        from siglona.eval.curves import plot_run

        if (run_dir / "metrics.jsonl").is_file():
            plot_run(run_dir)
    except Exception as err:  # noqa: BLE001 - the run's results are saved already
        warnings.warn(f"{run_dir / 'curves.png'} not drawn: {type(err).__name__}: {err}")


def _exit_on(signum: int | None) -> None:
    """Leave with the signal that stopped training, as if it had not been caught."""
    if signum is not None:
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)


def train(cfg, run_dir: str | Path):
    """Train with PPO as configured; returns the final logs. Under ``torchrun`` every rank
    simulates ``env.num_envs`` worlds on its own GPU; rank 0 logs and checkpoints."""
    from omegaconf import OmegaConf

    from siglona.modules import build_policy
    from siglona.rl.loggers import LoggerConfig, MultiLogger

    run_dir = Path(run_dir)
    rank, world, device = init_distributed(resolve_device(str(cfg.device)))
    apply_matmul_precision(cfg, device)
    speed = plan_for(cfg, device, world_size=world, quiet=rank != 0)
    seed = int(cfg.seed) + 1000 * rank  # ranks explore differently
    torch.manual_seed(seed)
    algo = from_dict(PPOConfig, cfg.algo, "algo")
    # the minibatches against the batch, before the env is built (minutes on a GPU)
    minibatch_rows(algo, int(cfg.env.num_envs), world, recurrent=recurrent_policy(cfg))
    lcfg = from_dict(LoggerConfig, cfg.logger, "logger")
    resolved = OmegaConf.to_container(cfg, resolve=True)
    resolved["commit"] = git_commit()
    state, lr = None, None
    if cfg.resume:  # checked before anything is built or written
        state = load_checkpoint(cfg.resume, map_location="cpu")
        changes = check_resume(state, resolved, cfg.resume)
        if rank == 0:
            for k, (before, now) in changes.items():
                print(f"resume: {k}: {before!r} -> {now!r} (this run's value)", flush=True)
        # this run's rate where it sets another than the checkpoint's run did, else the checkpoint's
        # (which the KL-adaptive rule may have moved)
        lr = float(algo.lr) if "algo.lr" in changes else None
    if world > 1:
        cfg = OmegaConf.merge(cfg, {"seed": seed})
    if rank == 0:
        print(f"siglona: device {device}, speed={cfg.get('speed', 'auto')}: {speed.summary()}", flush=True)
    built = time.perf_counter()
    env = make_env(cfg, device, speed=speed)
    if rank == 0:
        print(f"siglona: env of {int(cfg.env.num_envs)} worlds built in {time.perf_counter() - built:.0f} s",
              flush=True)
    parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
    for t in getattr(parts, "primers", []) or []:
        env.append_transform(t)
    parts.actor.to(device)
    parts.critic.to(device)
    base = getattr(env, "base_env", env)
    resolved["world_size"] = world
    logger = None
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        logger = MultiLogger(lcfg, exp_name=str(cfg.run_name), run_dir=run_dir, config=resolved)
    trainer = Trainer(env, parts, algo, speed=speed, logger=logger, run_dir=run_dir, progress=rank == 0,
                      get_extra_state=getattr(base, "extra_state", None),
                      set_extra_state=getattr(base, "load_extra_state", None))
    trainer.meta = {"config": json.dumps({k: v for k, v in resolved.items() if k != "world_size"}),
                    "commit": resolved["commit"]}
    if state is not None:
        trainer.load_state_dict(state, lr=lr)  # load_state_dict copies each tensor onto its parameter's device
        if rank == 0:
            continue_metrics(run_dir, Path(cfg.resume).parent / "metrics.jsonl", trainer.iteration)
    if rank == 0:
        (run_dir / "config.json").write_text(json.dumps(resolved, indent=2))
    env.set_seed(seed)
    try:
        video = _video_callback(cfg, lcfg, logger, parts, device, speed) if rank == 0 else None
        logs = trainer.train(on_iteration=video)
    finally:
        if logger is not None:
            logger.close()
        if rank == 0:
            _plot_curves(run_dir)
    if str(cfg.task.name) == "locomotion" and rank == 0:
        from siglona.envs.controller import save_controller

        save_controller(run_dir / "controller.pt", parts, cfg, commit=resolved["commit"],
                        iteration=trainer.iteration, frames=trainer.frames)
        print(f"controller: {run_dir / 'controller.pt'} (use it with task.controller=<that path>, or "
              f"python -m siglona.envs.controller promote {run_dir / 'controller.pt'})", flush=True)
    if world > 1:
        close_distributed()
    _exit_on(trainer.stop_signal)
    return logs

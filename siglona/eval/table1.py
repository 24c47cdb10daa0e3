"""Paper table 1 for siglona checkpoints: runs x trials per object, success per the paper.

One batched env holds every trial of a run (``trials`` worlds per object, each world's object fixed
by the caller); a trial ends at its first episode end and succeeds if that end is a held success.
Runs differ in their seed (robot and object poses, physics randomisation, perception noise).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

TABLE1_OBJECTS = ("cuboid", "apple", "sugar", "sphere", "conditioner", "shampoo", "basket", "box")
PAPER_TABLE1 = {
    "SigLoMa": (96.3, 97.0, 96.0, 87.7, 83.3, 85.0, 95.3, 92.7),
    "Enc-MLP": (96.7, 96.0, 95.3, 83.3, 79.3, 82.3, 91.0, 87.3),
    "Enc-GRU": (82.7, 81.3, 83.3, 72.0, 67.7, 69.3, 82.3, 78.3),
    "No TCN": (89.3, 88.0, 90.0, 82.0, 86.3, 83.3, 88.3, 84.3),
    "No ASC": (78.0, 76.3, 77.7, 44.0, 39.3, 43.3, 77.0, 73.0),
    "No Hint": (72.7, 71.3, 73.0, 16.0, 12.0, 14.3, 72.3, 68.3),
}


SHIPPED_POLICY = "siglona_policy.pt"


def shipped_policy_path() -> Path:
    """The SigLoMa checkpoint shipped in the package (``siglona/assets/siglona_policy.pt``), what
    ``eval.checkpoints=[default]`` evaluates."""
    from importlib import resources

    return Path(str(resources.files("siglona").joinpath("assets", SHIPPED_POLICY)))


def resolve_checkpoint(name) -> Path:
    """``default`` -> the shipped checkpoint; anything else is a path. One error naming the file
    and the option if it is missing."""
    path = shipped_policy_path() if str(name) == "default" else Path(str(name))
    if not path.is_file():
        if str(name) == "default":
            raise FileNotFoundError(
                f"eval.checkpoints: the shipped SigLoMa checkpoint {path} does not exist (this copy "
                "ships none): pass eval.checkpoints=[outputs/<run>/checkpoint.pt,...]")
        raise FileNotFoundError(f"eval.checkpoints: checkpoint {path} does not exist")
    return path


def check_checkpoint(path: str | Path, controller: str | None = None) -> dict:
    """The training config (a dict) of the SigLoMa policy checkpoint at ``path``, loaded with
    ``torch.load(weights_only=True)`` on the CPU; a :class:`siglona.checkpoint.CheckpointError` naming the file and
    what was expected where the file is anything else (a locomotion checkpoint, a controller file,
    a file torch cannot load). With ``controller`` None, the controller the checkpoint was trained
    with must be on this machine (else a FileNotFoundError naming ``eval.controller``)."""
    from siglona.checkpoint import check_policy_checkpoint, load_checkpoint, stored_config

    path = Path(path)
    state = load_checkpoint(path, map_location="cpu")
    check_policy_checkpoint(state, path, task="siglona")
    train_cfg = stored_config(state)
    ctrl = train_cfg["task"].get("controller", "default")
    if controller is None and ctrl != "default" and not Path(str(ctrl)).is_file():
        raise FileNotFoundError(
            f"{path} was trained with the controller {ctrl}, which is not on this machine: pass "
            "eval.controller=<file> (or eval.controller=default for the shipped one)")
    return train_cfg


@dataclass
class EvalConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"runs": ">= 1", "trials": ">= 1", "progress_every": ">= 1"}

    checkpoints: list = field(default_factory=list)
    objects: list = field(default_factory=lambda: list(TABLE1_OBJECTS))
    runs: int = 3
    trials: int = 100
    seed: int = 0
    deterministic: bool = True
    wandb_table: bool = True
    # Low-level controller of the evaluation; None: the file each checkpoint was trained with.
    controller: str | None = None
    # How that controller may load (task.controller_format): from this config only, never from
    # the checkpoint's stored config, so that a checkpoint cannot opt in to running TorchScript.
    controller_format: str = "checkpoint"
    # all runs side by side in one env of runs x objects x trials worlds (one rollout: on a GPU the
    # step is bound by launches, so about runs x faster), or one run after the other (False; each
    # run then reseeds with seed + run). The trials differ between the two, not their distribution.
    parallel_runs: bool = True
    # Rows of one training run (run name and seed) evaluated at several checkpoints also get a
    # row of their mean: per object, the mean of the checkpoints' means and the std across them.
    # One checkpoint's success can swing by tens of points between kept iterations at small
    # budgets, so that row is the one to compare between runs.
    average_checkpoints: bool = True
    # Rows of one method (run name) trained with two or more seeds also get a row across the seeds:
    # per object, the mean of the seeds' values (each seed's checkpoint mean where it has several)
    # and the population std across the seeds: a method's mean ± std over its seeds.
    average_seeds: bool = True
    # Steps between progress lines (step / total, trials ended, elapsed seconds), printed and
    # flushed so that they show in a log file too; each reads the count of ended trials (one
    # host sync), which is also when a rollout whose trials all ended stops.
    progress_every: int = 50

    def __post_init__(self):
        if self.runs <= 0 or self.trials <= 0:
            raise ValueError(f"eval.runs and eval.trials must be positive, got {self.runs}, {self.trials}")
        if self.progress_every <= 0:
            raise ValueError(f"eval.progress_every must be positive, got {self.progress_every}")
        if not self.objects:
            raise ValueError("eval.objects is empty")


@torch.no_grad()
def run_trials(env, policy, objects_per_world: torch.Tensor, max_steps: int, deterministic: bool = True,
               check_every: int = 50, progress=None) -> torch.Tensor:
    """Run one trial per world; returns success (bool [num_worlds]) of each world's first episode.

    ``env`` writes ``"done"`` and ``"success"``; if its base env has ``fixed_objects``, the
    worlds' objects are set from ``objects_per_world`` before the reset. Every ``check_every``
    steps (and after the last) the number of ended trials is read (one host sync): the rollout
    stops once all ended, and ``progress(step, total_steps, ended, worlds)`` is called if given.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    base = getattr(env, "base_env", env)
    if hasattr(base, "fixed_objects"):
        base.fixed_objects = objects_per_world.to(base.device)
    td = env.reset()
    n = objects_per_world.shape[0]
    finished = torch.zeros(n, dtype=torch.bool, device=env.device)
    success = torch.zeros(n, dtype=torch.bool, device=env.device)
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    total = max_steps + 1
    for t in range(total):
        with set_exploration_type(mode):
            td = policy(td)
        step, td = env.step_and_maybe_reset(td)
        done = step["next", "done"].reshape(n)
        succ = step["next", "success"].reshape(n)
        success |= done & succ & ~finished
        finished |= done
        if (t + 1) % check_every == 0 or t + 1 == total:
            ended = int(finished.sum())  # a sync every check_every steps
            if progress is not None:
                progress(t + 1, total, ended, n)
            if ended == n:
                break
    return success


def trial_layout(n_objects: int, trials: int, runs: int = 1) -> torch.Tensor:
    """Object index of every world for ``runs`` x ``n_objects`` x ``trials`` worlds, run-major:
    world ``(r * n_objects + o) * trials + t`` is trial ``t`` of object ``o`` in run ``r``."""
    return torch.arange(n_objects).repeat_interleave(trials).repeat(runs)


def summarize(successes: dict[str, np.ndarray]) -> dict[str, dict]:
    """Per object: success % of each run, mean and std over runs (population std, ddof 0)."""
    out = {}
    for name, s in successes.items():
        rates = 100.0 * np.asarray(s, dtype=float).mean(axis=1)  # [runs]
        out[name] = {"runs": rates.tolist(), "mean": float(rates.mean()), "std": float(rates.std())}
    return out


def average_checkpoints(rows: dict[str, dict[str, dict]], groups: dict[str, list[str]]) -> dict[str, dict]:
    """One row per group of two or more rows (``{group name: [row names]}``): per object, the mean
    of the rows' means, the population std across those means, and the rows' run values pooled."""
    out = {}
    for group, names in groups.items():
        if len(names) < 2:
            continue
        objects = [o for o in rows[names[0]] if all(o in rows[n] for n in names)]
        means = {o: np.array([rows[n][o]["mean"] for n in names], dtype=float) for o in objects}
        out[group] = {o: {"mean": float(m.mean()), "std": float(m.std()),
                          "runs": [r for n in names for r in rows[n][o]["runs"]], "checkpoints": len(names)}
                      for o, m in means.items()}
    return out


# Stored config keys that differ between the checkpoints of one training run or between its seeds
# without making it another method: bookkeeping, where it ran, and the seed itself.
RUN_KEYS = ("seed", "resume", "commit", "world_size", "device", "algo.max_iterations", "algo.max_minutes",
            "algo.deadline", "algo.save_every", "algo.keep_every", "algo.log_every", "algo.print_every")
RUN_PREFIXES = ("logger.", "hydra.", "eval.")


def method_labels(configs: list[dict], fallback: list[str]) -> list[str]:
    """The method of each checkpoint, from its stored training config: its ``run_name`` (else
    ``fallback``), and where checkpoints of one run name were trained with other settings, those
    settings, ``"siglona [speed=eager]"``: rows of checkpoints that trained differently are never
    averaged together. Keys of :data:`RUN_KEYS` and :data:`RUN_PREFIXES` do not count."""
    from siglona.config import flatten

    names = [str(c.get("run_name") or f) for c, f in zip(configs, fallback)]
    flat = [{k: v for k, v in flatten(c).items() if k not in RUN_KEYS and not k.startswith(RUN_PREFIXES)}
            for c in configs]
    labels = list(names)
    for name in set(names):
        idx = [i for i, n in enumerate(names) if n == name]
        keys = sorted({k for i in idx for k in flat[i]})
        differ = [k for k in keys if len({json.dumps(flat[i].get(k), sort_keys=True) for i in idx}) > 1]
        if differ:
            for i in idx:
                labels[i] = f"{name} [" + ", ".join(f"{k}={flat[i].get(k)}" for k in differ) + "]"
    return labels


def average_seeds(rows: dict[str, dict[str, dict]], groups: dict[str, list[str]],
                  methods: dict[str, str]) -> dict[str, dict]:
    """One row per method of two or more seeds. ``groups`` maps a seed's group (``"<run name>
    (seed <s>)"``) to its rows, ``methods`` maps that group to its run name. Each seed's value is
    its checkpoints' mean (:func:`average_checkpoints`, or its one row), and the seeds' values are
    averaged the same way; ``seeds`` counts them."""
    per_seed = average_checkpoints(rows, groups)
    seed_rows = {g: per_seed.get(g, rows[names[0]]) for g, names in groups.items()}
    by_method: dict[str, list[str]] = {}
    for group in groups:
        by_method.setdefault(methods[group], []).append(group)
    out = average_checkpoints(seed_rows, by_method)
    for row in out.values():
        for cell in row.values():
            cell["seeds"] = cell.pop("checkpoints")
    return out


def format_table(rows: dict[str, dict[str, dict]], objects, paper: dict | None = None) -> str:
    """Markdown table: one row per checkpoint (``mean ± std``), then the paper's rows if given."""
    head = "| method | " + " | ".join(o.capitalize() for o in objects) + " | mean |"
    sep = "|---|" + "---|" * (len(objects) + 1)
    lines = [head, sep]
    for name, res in rows.items():
        cells = [f"{res[o]['mean']:.1f} ± {res[o]['std']:.1f}" if o in res else "–" for o in objects]
        mean = np.mean([res[o]["mean"] for o in objects if o in res])
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {mean:.1f} |")
    for name, vals in (paper or {}).items():
        lines.append(f"| paper: {name} | " + " | ".join(f"{v:.1f}" for v in vals) + f" | {np.mean(vals):.1f} |")
    return "\n".join(lines)


def bar_chart(rows: dict[str, dict[str, dict]], objects, path: Path) -> bool:
    """PNG bar chart of success per object and checkpoint; False (and nothing written) without
    matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(1.2 * len(objects) + 2, 3.5))
    width = 0.8 / max(len(rows), 1)
    x = np.arange(len(objects))
    for i, (name, res) in enumerate(rows.items()):
        means = [res[o]["mean"] for o in objects]
        stds = [res[o]["std"] for o in objects]
        ax.bar(x + i * width, means, width, yerr=stds, label=name, capsize=2)
    ax.set_xticks(x + 0.4 - width / 2, [o.capitalize() for o in objects])
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def load_policy_from_checkpoint(path: str | Path, env, device):
    """The actor of a training checkpoint, rebuilt from the config saved in it."""
    from siglona.checkpoint import load_policy_checkpoint, stored_config
    from siglona.modules import build_policy

    state = load_policy_checkpoint(path, map_location=device, task="siglona")
    train_cfg = stored_config(state)
    parts = build_policy(train_cfg["policy"], env.action_spec, observation_spec=env.observation_spec)
    parts.actor.load_state_dict(state["actor"])
    parts.critic.load_state_dict(state["critic"])  # the GRU rollout policy runs the critic's encoder
    parts.actor.to(device).eval()
    parts.critic.to(device).eval()
    policy = parts.rollout_policy if parts.recurrent else parts.actor
    return policy, parts, train_cfg, state


def trial_env_config(train_cfg: dict, device: str, num_worlds: int, seed: int, perception=None,
                     objects=None, objects_dir=None, controller: str | None = None,
                     controller_format: str = "checkpoint"):
    """The config of an evaluation env from a checkpoint's training config: ``num_worlds`` worlds,
    ``seed``, the given perception section (None: the training one), objects (one variant each;
    None: the training objects) and controller (None: the training one); no curriculum, no
    staggered starts (every trial a whole episode)."""
    from omegaconf import OmegaConf

    from siglona.config import to_container

    from siglona.envs.object_bank import single_object_entries
    from siglona.speed import without_speed_keys

    tcfg = OmegaConf.create(without_speed_keys(train_cfg))
    tcfg.device = device
    tcfg.seed = int(seed)
    tcfg.env.num_envs = int(num_worlds)
    if perception is not None:
        tcfg.perception = OmegaConf.create(to_container(perception))
    if objects is not None:
        tcfg.task.objects.mix = "none"  # only the evaluated objects: column i is the bank's object i
        tcfg.task.objects.names = single_object_entries(list(objects))[1]
    tcfg.task.objects.variants = 1
    if objects_dir:
        tcfg.task.objects.objects_dir = str(objects_dir)
    tcfg.task.asc.enabled = False
    tcfg.task.stagger_start = False
    tcfg.task.controller_format = controller_format  # this evaluation's, never the stored config's
    if controller is not None:
        tcfg.task.controller = controller
    return tcfg


def trial_env(ckpt: Path, cfg, ecfg: EvalConfig, device: str, num_worlds: int):
    """The evaluation env of table 1 for ``ckpt`` (its training config, with the evaluation's
    perception, objects, seed and controller; no curriculum, no staggered starts) and its actor:
    ``(env, policy, state, train_cfg)`` (``state``: the checkpoint as loaded)."""
    from siglona.envs.pipeline import make_siglona_env
    from siglona.speed import plan_for

    train_cfg = check_checkpoint(ckpt, ecfg.controller)
    tcfg = trial_env_config(train_cfg, device, num_worlds, ecfg.seed, perception=cfg.perception,
                            objects=ecfg.objects, objects_dir=cfg.task.objects.get("objects_dir"),
                            controller=ecfg.controller, controller_format=ecfg.controller_format)
    # the env side of this evaluation's speed plan (collection and update are training's)
    speed = plan_for(cfg, device, quiet=True).replace(cudagraph_rollout=False, cudagraph_update=False,
                                                      compile_policy=False, compile_loss=False, bf16=False)
    env = make_siglona_env(tcfg, device, speed=speed)
    policy, parts, train_cfg, state = load_policy_from_checkpoint(ckpt, env, device)
    for t in parts.make_primers() if parts.recurrent else []:
        env.append_transform(t)
    return env, policy, state, train_cfg


def _write_atomic(path: Path, text: str):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_results(run_dir: Path, rows: dict, groups: dict, objects: list, ecfg: EvalConfig, perception: str,
                  device: str, done: list, complete: bool, average: bool = True,
                  methods: dict | None = None) -> tuple[str, dict]:
    """Write ``table.md``, ``results.json`` and ``table.png`` of the rows evaluated so far (the
    checkpoints of ``done``; ``complete`` once all are), with the rows of their means where
    ``average`` (checkpoints of one seed) and ``ecfg.average_seeds`` (seeds of one method, named
    by ``methods``: seed group -> run name); returns ``(table, rows with those means)``. Each
    file is replaced whole (written beside, then renamed), so a crash leaves the last complete one."""
    averaged = average_checkpoints(rows, groups) if average else {}
    across = average_seeds(rows, groups, methods) if methods and ecfg.average_seeds else {}
    rows = dict(rows)
    for run, row in averaged.items():
        rows[f"{run}, mean of {len(groups[run])} checkpoints"] = row
    for method, row in across.items():
        rows[f"{method}, mean of {next(iter(row.values()))['seeds']} seeds"] = row
    paper = dict(PAPER_TABLE1) if objects == list(TABLE1_OBJECTS) else None
    table = format_table(rows, objects, paper)
    if averaged:
        table += ("\n\nRows \"mean of N checkpoints\": per object the mean of those checkpoints' means, "
                  "± the std across them (not across runs).")
    if across:
        table += ("\n\nRows \"mean of N seeds\": per object the mean over the seeds of each seed's value "
                  "(its checkpoints' mean where it has several), ± the std across the seeds.")
    if not complete:
        table += f"\n\nPartial: {len(done)} of {len(ecfg.checkpoints)} checkpoints evaluated."
    _write_atomic(run_dir / "table.md", table + "\n")
    _write_atomic(run_dir / "results.json", json.dumps(
        {"objects": objects, "runs": ecfg.runs, "trials": ecfg.trials, "perception": perception,
         "seed": ecfg.seed, "device": device, "checkpoints": list(map(str, ecfg.checkpoints)),
         "evaluated": list(map(str, done)), "complete": complete, "rows": rows}, indent=2))
    if not bar_chart(rows, objects, run_dir / "table.png"):
        import warnings

        warnings.warn("matplotlib is not installed: no table.png")
    return table, rows


def evaluate(cfg, run_dir: str | Path) -> dict:
    """Evaluate every checkpoint of ``cfg.eval.checkpoints``; write JSON, Markdown and PNG into
    ``run_dir`` and return ``{row name: {object: {runs, mean, std}}}``.

    Every checkpoint is checked (:func:`check_checkpoint`) before the first rollout. The files
    are rewritten after each checkpoint, so the rows of those done stay on disk whatever a later
    one does. A progress line goes to stdout every ``eval.progress_every`` steps.
    """
    import sys
    import time

    from siglona.config import from_dict, to_container
    from siglona.envs.object_bank import single_object_entries
    from siglona.runtime import apply_matmul_precision, resolve_device

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ecfg = from_dict(EvalConfig, cfg.eval, "eval")
    if not ecfg.checkpoints:
        raise ValueError("eval.checkpoints is empty: pass eval.checkpoints=[path/to/checkpoint.pt,...]")
    checkpoints = [resolve_checkpoint(c) for c in ecfg.checkpoints]  # every missing file before any work
    # and every file that is no SigLoMa checkpoint; the stored configs name each checkpoint's method
    labels = method_labels([check_checkpoint(ckpt, ecfg.controller) for ckpt in checkpoints],
                           [Path(ckpt).parent.name for ckpt in checkpoints])
    if ecfg.wandb_table and "wandb" in cfg.logger.writers:
        from siglona.rl.loggers import wandb_mode

        wandb_mode(cfg.logger.get("wandb_mode"))  # a bad WANDB_MODE / logger.wandb_mode: its error now
    device = resolve_device(str(cfg.device))
    apply_matmul_precision(cfg, device)
    objects = single_object_entries(ecfg.objects)[0]  # a folder or `scanned` gives one column per mesh
    n_obj = len(objects)
    side = ecfg.runs if ecfg.parallel_runs else 1  # runs in one rollout
    per_world = trial_layout(n_obj, ecfg.trials, side)
    rows: dict[str, dict] = {}
    groups: dict[str, list[str]] = {}  # run name and seed -> its rows
    methods: dict[str, str] = {}  # run name and seed -> run name
    done: list = []
    start = time.perf_counter()
    n_ckpt = len(checkpoints)
    for k, ckpt in enumerate(checkpoints, 1):
        tag = f"[eval {k}/{n_ckpt} {ckpt}]"
        print(f"{tag} building the env of {side * n_obj * ecfg.trials} worlds ({side} run(s) x {n_obj} "
              f"objects x {ecfg.trials} trials), {time.perf_counter() - start:.0f} s", flush=True)
        try:
            env, policy, state, train_cfg = trial_env(ckpt, cfg, ecfg, device, side * n_obj * ecfg.trials)
            max_steps = env.base_env.max_steps
            succ = {o: [] for o in objects}
            for r in range(0, ecfg.runs, side):
                env.set_seed(ecfg.seed + r)
                runs = f"run {r + 1}" if side == 1 else f"runs {r + 1}-{r + side}"

                def progress(t, total, ended, n, runs=runs, tag=tag):
                    print(f"{tag} {runs}/{ecfg.runs}: step {t}/{total}, {ended}/{n} trials ended, "
                          f"{time.perf_counter() - start:.0f} s", flush=True)

                s = run_trials(env, policy, per_world, max_steps, ecfg.deterministic, check_every=ecfg.progress_every,
                               progress=progress).view(side, n_obj, ecfg.trials).cpu()
                for j in range(side):
                    for i, o in enumerate(objects):
                        succ[o].append(s[j, i].numpy())
        except Exception:
            print(f"{tag} failed; the rows of the {len(done)} checkpoint(s) before it are in {run_dir}",
                  file=sys.stderr, flush=True)
            raise
        method = labels[k - 1]
        run = f"{method} (seed {train_cfg.get('seed', '?')})"
        methods[run] = method
        name = f"{run} it{state['iteration']}" if "iteration" in state else run
        if name in rows:
            name = f"{name} [{ckpt}]"
        rows[name] = summarize({o: np.stack(v) for o, v in succ.items()})
        groups.setdefault(run, []).append(name)
        done.append(ckpt)
        del env, state
        table, out = write_results(run_dir, rows, groups, objects, ecfg, cfg.perception.mode, device, done,
                                   complete=k == n_ckpt, average=ecfg.average_checkpoints, methods=methods)
        mean = np.mean([rows[name][o]["mean"] for o in objects])
        print(f"{tag} done: {name}, mean success {mean:.1f} %, {time.perf_counter() - start:.0f} s; "
              f"rows in {run_dir / 'results.json'}", flush=True)
    rows = out
    print(f"\nsuccess % over {ecfg.runs} x {ecfg.trials} trials per object, perception={cfg.perception.mode}\n")
    print(table)
    if ecfg.wandb_table and "wandb" in cfg.logger.writers:
        try:
            from siglona.rl.loggers import init_wandb_run

            run = init_wandb_run(cfg.logger.get("wandb_mode"), project=cfg.logger.project, dir=str(run_dir),
                                 job_type="eval", config={"eval": to_container(cfg.eval)})
            if run is not None:
                import wandb

                tbl = wandb.Table(columns=["method"] + objects)
                for name, res in rows.items():
                    tbl.add_data(name, *[res[o]["mean"] for o in objects])
                run.log({"table1": tbl})
                run.finish()
        except Exception as err:  # pragma: no cover - wandb optional
            import warnings

            warnings.warn(f"wandb table not logged: {err}")
    return rows


def policy_specs(train_cfg: dict):
    """Observation and action specs of a training config's env, without building the env
    (for rebuilding a policy from a checkpoint)."""
    from torchrl.data import Bounded, Composite, Unbounded

    task = train_cfg["task"]
    if task["name"] == "locomotion":
        n_obs = int(task["proprio"]["history"]) * 46
        return (Composite(policy_obs=Unbounded((1, n_obs)), critic_obs=Unbounded((1, 60)), shape=(1,)),
                Unbounded((1, 12)))
    from siglona.envs.loco_manip import CRITIC_SIZE, PROPRIO_SIZE

    hist = train_cfg["perception"]["history"]
    bound = torch.tensor(task["action_clip"], dtype=torch.float32) * float(task["action_bound_scale"])
    obs = Composite(proprio=Unbounded((1, PROPRIO_SIZE)), critic_obs=Unbounded((1, CRITIC_SIZE)),
                    sigma_short=Unbounded((1, int(hist["short_len"]), 21)),
                    sigma_long=Unbounded((1, int(hist["long_len"]), 21)), shape=(1,))
    return obs, Bounded(-bound.expand(1, 4), bound.expand(1, 4), (1, 4))


def actor_from_state(state: dict):
    """The trained actor of a checkpoint (with its normaliser), on the CPU."""
    from siglona.modules import build_policy

    meta = state.get("meta", {})
    if "config" not in meta:
        raise ValueError("the checkpoint holds no training config (meta.config)")
    cfg = json.loads(meta["config"])
    obs, act = policy_specs(cfg)
    parts = build_policy(cfg["policy"], act, observation_spec=obs)
    parts.actor.load_state_dict(state["actor"])
    return parts.actor.eval()

"""Learning curves of training runs from their ``metrics.jsonl``, drawn into a PNG.

``metrics.jsonl`` holds one JSON object per logged iteration (``frames``: env steps so far,
``time_s``: seconds since the process started, and the env's statistics under ``env/``). Three
panels, against env steps (top row) and wall clock (bottom row):

- success rate by task type (``env/success_rate``, ``env/success_rate/<task>``; dashed: the same
  over uniformly initialised episodes, ``env/uniform/success_rate...``),
- the reward terms per episode (``env/reward/<term>``),
- the adaptive start curriculum (``env/asc/p_near``, ``p_fail``, ``rho``, ``running_success``).

Several runs go on one figure grouped by a key of their ``config.json`` (``run_name`` by
default): per group, the mean over its runs (the seeds) and the min-max band.

``python -m siglona.eval.curves RUN_DIR [RUN_DIR ...] [--out fig.png] [--label-by run_name]``
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

METRICS_FILE = "metrics.jsonl"


@dataclass
class Panel:
    title: str
    ylabel: str
    match: object  # callable: metric key -> curve label (None: not in this panel)
    ylim: tuple | None = None


def _success_label(key: str):
    m = re.fullmatch(r"env/(uniform/)?success_rate(?:/(\w+))?", key)
    if m is None:
        m2 = re.fullmatch(r"env/(\w+)/success_rate", key)  # a per-task key written task-first
        return None if m2 is None or m2.group(1) == "uniform" else m2.group(1)
    return ("uniform " if m.group(1) else "") + (m.group(2) or "all")


PANELS = (
    Panel("success rate by task", "success rate", _success_label, ylim=(-0.02, 1.02)),
    Panel("reward terms per episode", "return of the term",
          lambda k: k[len("env/reward/"):] if k.startswith("env/reward/") else None),
    Panel("adaptive start curriculum", "probability / progress",
          lambda k: k[len("env/asc/"):] if k.startswith("env/asc/") else None, ylim=(-0.02, 1.02)),
)


@dataclass
class Run:
    """One run's metrics: ``frames`` and ``wall_s`` [N] and each metric's values [N] (NaN where an
    iteration did not log it)."""

    path: Path
    frames: np.ndarray
    wall_s: np.ndarray
    metrics: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)


def read_metrics(path: str | Path) -> list[dict]:
    """The records of a ``metrics.jsonl`` (or of ``<dir>/metrics.jsonl``). An unfinished last line
    (the trainer writing it as this reads) is left out; any other bad line is an error naming the
    file and the line."""
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist (a training run writes it into its run directory)")
    text = path.read_text()
    lines = text.split("\n")
    records = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as err:
            if i == len(lines):  # no newline after it yet: still being written
                break
            raise ValueError(f"{path}:{i}: not a JSON object ({err})") from None
        if not isinstance(rec, dict) or "frames" not in rec:
            raise ValueError(f"{path}:{i}: expected a JSON object with 'frames', got {line[:80]!r}")
        records.append(rec)
    return records


def load_run(run_dir: str | Path) -> Run:
    """A run's metrics as arrays. Where ``frames`` goes back (a run resumed from an earlier
    checkpoint appends to the same file), the iterations it repeats keep their later values;
    ``wall_s`` adds up the processes' ``time_s``, each restarting at 0."""
    run_dir = Path(run_dir)
    records = read_metrics(run_dir)
    kept: list[dict] = []
    wall: list[float] = []
    offset, last_t = 0.0, None
    for rec in records:
        t = float(rec.get("time_s", np.nan))
        if last_t is not None and t < last_t:  # a new process: its clock starts again
            offset += last_t
        last_t = t
        while kept and kept[-1]["frames"] >= rec["frames"]:
            kept.pop()
            wall.pop()
        kept.append(rec)
        wall.append(t + offset)
    keys = sorted({k for r in kept for k, v in r.items() if isinstance(v, (int, float)) and not isinstance(v, bool)})
    metrics = {k: np.array([float(r.get(k, np.nan)) for r in kept]) for k in keys if k not in ("frames",)}
    cfg_file = run_dir / "config.json"
    config = json.loads(cfg_file.read_text()) if cfg_file.is_file() else {}
    return Run(run_dir, np.array([float(r["frames"]) for r in kept]), np.array(wall), metrics, config)


def config_value(config: dict, key: str):
    """``key`` (dotted: ``algo.lr``) of a config dict; KeyError naming it where absent."""
    node = config
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise KeyError(key)
        node = node[part]
    return node


def group_runs(runs: list[Run], label_by: str = "run_name") -> dict[str, list[Run]]:
    """Runs by their config's ``label_by`` (a run without a config.json: its directory's name)."""
    groups: dict[str, list[Run]] = {}
    for run in runs:
        if run.config:
            try:
                label = str(config_value(run.config, label_by))
            except KeyError:
                raise KeyError(f"--label-by {label_by}: {run.path / 'config.json'} has no key {label_by}") from None
        else:
            label = run.path.name
        groups.setdefault(label, []).append(run)
    return groups


def group_curve(runs: list[Run], key: str, x: str = "frames"):
    """The curve of ``key`` over a group's runs against ``x`` (``frames`` or ``wall_s``):
    ``(grid, mean, low, high)``, each run linearly interpolated onto the union of the runs'
    x values inside the range they all cover (NaN-free points only); None where a run lacks
    the key entirely or the runs share no range."""
    pieces = []
    for run in runs:
        v = run.metrics.get(key)
        if v is None:
            return None
        xs = getattr(run, x)
        ok = np.isfinite(v) & np.isfinite(xs)
        if not ok.any():
            return None
        pieces.append((xs[ok], v[ok]))
    lo = max(p[0].min() for p in pieces)
    hi = min(p[0].max() for p in pieces)
    if lo > hi:
        return None
    grid = np.unique(np.concatenate([p[0] for p in pieces]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    values = np.stack([np.interp(grid, xs, v) for xs, v in pieces])
    return grid, values.mean(axis=0), values.min(axis=0), values.max(axis=0)


TASK_ORDER = ("all", "short", "long", "release")  # siglona.envs.task.TASK_NAMES after the overall rate


def _order(label: str):
    uniform = label.startswith("uniform ")
    name = label[len("uniform "):] if uniform else label
    return (uniform, TASK_ORDER.index(name) if name in TASK_ORDER else len(TASK_ORDER), name)


def _panel_keys(runs: list[Run], panel: Panel) -> dict[str, str]:
    """``{metric key: curve label}`` of a panel over the runs: the overall rate, the task types in
    their order, the uniform-start rates after them, anything else by name."""
    keys = {k: lab for k in {k for r in runs for k in r.metrics} if (lab := panel.match(k)) is not None}
    return dict(sorted(keys.items(), key=lambda kv: _order(kv[1])))


def _draw(ax, runs: list[Run], key: str, x: str, x_scale: float, color, label: str, style: str = "-",
          width: float = 1.4) -> bool:
    """One group's mean curve of ``key`` (and its min-max band over several runs); False where
    the group has none."""
    curve = group_curve(runs, key, x)
    if curve is None:
        return False
    grid, mean, low, high = curve
    if len(runs) > 1:
        ax.fill_between(grid / x_scale, low, high, color=color, alpha=0.2, linewidth=0)
    ax.plot(grid / x_scale, mean, style, color=color, label=label, linewidth=width)
    return True


def _time_axis(runs: list[Run]) -> tuple[float, str]:
    longest = max((np.nanmax(r.wall_s) for r in runs if np.isfinite(r.wall_s).any()), default=0.0)
    return (3600.0, "h") if longest > 2 * 3600 else (60.0, "min")


def _finish(ax, panel: Panel | None, xlabel: str, sci: bool, drawn: bool):
    if not drawn:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes, color="0.5")
    if panel is not None and panel.ylim is not None:
        ax.set_ylim(*panel.ylim)
    ax.set_xlabel(xlabel)
    ax.grid(alpha=0.3)
    if sci:
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))


def plot_runs(groups: dict[str, list[Run]], out: str | Path, title: str | None = None) -> Path:
    """Draw the groups of runs into ``out`` (PNG); returns its path.

    One group: three panels (success by task, reward terms, curriculum), every metric of a panel
    a line, against env steps (top) and wall clock (bottom). Several groups: a small plot per
    metric (a row per panel, then the success metrics against wall clock), a colour per group
    with its mean over runs and min-max band.
    """
    from matplotlib.figure import Figure

    out = Path(out)
    all_runs = [r for rs in groups.values() for r in rs]
    t_scale, t_unit = _time_axis(all_runs)
    axes_x = (("frames", "env steps", 1.0), ("wall_s", f"wall clock ({t_unit})", t_scale))
    panel_keys = [_panel_keys(all_runs, panel) for panel in PANELS]
    if len(groups) == 1:
        (label, runs), = groups.items()
        fig = Figure(figsize=(16, 8.5), layout="constrained")
        axes = fig.subplots(2, len(PANELS), squeeze=False)
        for j, (panel, keys) in enumerate(zip(PANELS, panel_keys)):
            for row, (x, xlabel, xs) in enumerate(axes_x):
                ax = axes[row, j]
                drawn, ci = False, 0
                for key, name in keys.items():
                    overall = name == "all"
                    color = "k" if overall else f"C{ci % 10}"
                    ci += 0 if overall else 1
                    drawn |= _draw(ax, runs, key, x, xs, color, name, "--" if name.startswith("uniform") else "-",
                                   2.2 if overall else 1.4)
                _finish(ax, panel, xlabel, sci=row == 0, drawn=drawn)
                ax.set_ylabel(panel.ylabel)
                if row == 0:
                    ax.set_title(panel.title)
                    if drawn:
                        ax.legend(fontsize=7, loc="best", ncol=2 if len(keys) > 6 else 1)
    else:
        rows = [(panel, keys, axes_x[0]) for panel, keys in zip(PANELS, panel_keys)]
        rows.append((PANELS[0], panel_keys[0], axes_x[1]))  # success against wall clock
        ncols = max(1, max(len(k) for _, k, _ in rows))
        fig = Figure(figsize=(3.1 * ncols, 2.6 * len(rows) + 0.8), layout="constrained")
        axes = fig.subplots(len(rows), ncols, squeeze=False)
        for i, (panel, keys, (x, xlabel, xs)) in enumerate(rows):
            for j in range(ncols):
                ax = axes[i, j]
                if j >= len(keys):
                    ax.set_visible(False)
                    continue
                key, name = list(keys.items())[j]
                drawn = False
                for gi, (label, runs) in enumerate(groups.items()):
                    drawn |= _draw(ax, runs, key, x, xs, f"C{gi % 10}", f"{label} ({len(runs)} run{'s' * (len(runs) > 1)})")
                _finish(ax, panel, xlabel, sci=x == "frames", drawn=drawn)
                ax.set_title(f"{panel.title.split(' ')[0]}: {name}" if panel is PANELS[0] else name, fontsize=9)
                if j == 0:
                    ax.set_ylabel(panel.title, fontsize=8)
        handles, labels = [], []
        for ax in axes.flat:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        if handles:
            fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 6), fontsize=10)
    if title:
        fig.suptitle(title)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    return out


def plot_run(run_dir: str | Path) -> Path:
    """Draw ``<run_dir>/metrics.jsonl`` into ``<run_dir>/curves.png``; returns that path."""
    run = load_run(run_dir)
    name = run.config.get("run_name", run.path.name) if run.config else run.path.name
    return plot_runs({str(name): [run]}, Path(run_dir) / "curves.png",
                     title=f"{name} ({run.path}): {len(run.frames)} iterations, {run.frames[-1]:.3g} env steps"
                     if len(run.frames) else str(name))


def find_runs(paths) -> list[Path]:
    """Run directories: each path that holds a metrics.jsonl, else those below it (a sweep's
    directory); an error naming a path that holds none."""
    found = []
    for p in map(Path, paths):
        if (p / METRICS_FILE).is_file():
            found.append(p)
            continue
        below = sorted(f.parent for f in p.rglob(METRICS_FILE)) if p.is_dir() else []
        if not below:
            raise FileNotFoundError(f"{p}: no {METRICS_FILE} in it or below it")
        found.extend(below)
    return found


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m siglona.eval.curves", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="run directories (or directories above several, e.g. a sweep's)")
    ap.add_argument("--out", type=Path, default=None,
                    help="the PNG (default: <run_dir>/curves.png for one run, curves.png here for several)")
    ap.add_argument("--label-by", default="run_name",
                    help="the config.json key that groups runs (dotted, e.g. algo.lr; default run_name)")
    args = ap.parse_args(argv)
    dirs = find_runs(args.runs)
    if len(dirs) == 1 and args.out is None:
        print(plot_run(dirs[0]))
        return 0
    groups = group_runs([load_run(d) for d in dirs], args.label_by)
    out = plot_runs(groups, args.out or Path("curves.png"),
                    title=f"{len(dirs)} runs by {args.label_by}: " + ", ".join(f"{k} ({len(v)})" for k, v in groups.items()))
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

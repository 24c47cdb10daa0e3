"""Why table 1's trials fail: each world's first episode, split by how it ended.

    python -m siglona.eval.failure_modes [--checkpoint PATH] [--trials 100] [--json out.json] [OVERRIDE ...]

One run of ``--trials`` trials per object in the evaluation env of ``evaluate.py`` (same config,
same overrides, e.g. ``device=cpu perception=kf5hz eval.objects=[apple,sugar]``). Outcomes:

* ``success``: the success bounds held for 1 s;
* ``fell``: the Go2 fell (a terminal state);
* ``reached``: timed out after being inside the success bounds at some step, without holding them;
* ``near``: timed out, never inside the success bounds, but inside the failure bounds at the end
  (neither success nor failure by the paper's definitions);
* ``far``: timed out beyond the failure bounds (a failure).

For the timed-out trials it also counts which error was beyond its success bound at the end
(|dx| >= 0.05, |dy| >= 0.03 m, |dyaw| >= 0.10, |dpitch| >= 0.15 rad by default; several may be)
and gives the percentiles of the signed errors (a bias to one side shows there), and for all
trials the share of steps with the object in view and the closest weighted position error
reached. A third table splits all trials by the end effector's start distance to its target
(planar, after the first step): success, "reached", how many of those first entered the bounds
too late to hold them before the timeout ("late": after step ``max_steps - hold_steps + 1``),
and the median step of the first entry.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
OUTCOMES = ("success", "fell", "reached", "near", "far")
ERRORS = ("dx", "dy", "dyaw", "dpitch")


def signed_components(err: dict) -> torch.Tensor:
    """dx, dy, dyaw, dpitch as ``[N, 4]`` (the order of the success bounds), in the target frame:
    x along the approach, y to its left, yaw counter-clockwise, pitch nose down."""
    return torch.stack([err["dp"][:, 0], err["dp"][:, 1], err["dyaw"], err["dpitch"]], -1)


def error_components(err: dict) -> torch.Tensor:
    """|dx|, |dy|, |dyaw|, |dpitch| as ``[N, 4]`` (the order of the success bounds)."""
    return signed_components(err).abs()


def classify(success, fell, reached, final_err, failure_bounds) -> torch.Tensor:
    """Outcome index (into ``OUTCOMES``) per world from the end of its first episode."""
    fb = torch.as_tensor(failure_bounds, dtype=final_err.dtype, device=final_err.device)
    out = torch.where((final_err >= fb).any(-1), 4, 3)
    out = torch.where(reached, 2, out)
    out = torch.where(fell, 1, out)
    return torch.where(success, 0, out)


@torch.no_grad()
def trial_outcomes(env, policy, objects_per_world: torch.Tensor, deterministic: bool = True) -> dict:
    """Run one trial per world and record, per world: outcome, final errors, steps in view and
    the closest e_pos of its first episode (host syncs once per step: an analysis, not training)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    base = env.base_env
    base.fixed_objects = objects_per_world.to(base.device)
    state, in_step = {}, [False]
    orig_state, orig_after = base._state, base._after_physics_eager

    def spy_state(*args):
        s = orig_state(*args)
        if in_step[0]:
            state.update(s)
        return s

    def spy_after(*args):
        in_step[0] = True
        try:
            return orig_after(*args)
        finally:
            in_step[0] = False

    # the spies see the eager step and reset only
    base._state, base._after_physics = spy_state, spy_after
    base._reset_observe, base._reset_task = base._reset_observe_eager, base._reset_task_eager
    base._reset_view, base._reset_pose = base._view_eager, base._object_in_camera
    n, dev = objects_per_world.shape[0], base.device
    finished = torch.zeros(n, dtype=torch.bool, device=dev)
    rec = {"outcome": torch.zeros(n, dtype=torch.long, device=dev),
           "final_err": torch.zeros(n, 4, device=dev), "final_signed": torch.zeros(n, 4, device=dev),
           "in_view": torch.zeros(n, device=dev),
           "steps": torch.zeros(n, device=dev), "min_e_pos": torch.full((n,), float("inf"), device=dev),
           "start_dist": torch.zeros(n, device=dev), "first_in": torch.zeros(n, device=dev)}
    reached = torch.zeros(n, dtype=torch.bool, device=dev)
    geom = base.cfg.geometry
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    td = env.reset()
    try:
        for t in range(base.max_steps + 1):
            with set_exploration_type(mode):
                td = policy(td)
            step, td = env.step_and_maybe_reset(td)
            live = ~finished
            if t == 0:
                rec["start_dist"] = state["err"]["dp"][:, :2].norm(dim=-1)
            rec["steps"] += live.float()
            # the step (1-based) of the first entry into the success bounds; 0: none
            rec["first_in"] = torch.where(live & state["success"] & (rec["first_in"] == 0), rec["steps"],
                                          rec["first_in"])
            rec["in_view"] += (live & state["visible"]).float()
            rec["min_e_pos"] = torch.where(live, torch.minimum(rec["min_e_pos"], state["e_pos"]), rec["min_e_pos"])
            reached |= live & state["success"]
            done = step["next", "done"].reshape(n) & live
            outcome = classify(step["next", "success"].reshape(n), step["next", "terminated"].reshape(n),
                               reached, error_components(state["err"]), geom.failure_bounds)
            rec["outcome"] = torch.where(done, outcome, rec["outcome"])
            signed = signed_components(state["err"])
            rec["final_err"] = torch.where(done[:, None], signed.abs(), rec["final_err"])
            rec["final_signed"] = torch.where(done[:, None], signed, rec["final_signed"])
            finished |= done
            if bool(finished.all()):
                break
    finally:
        base._state, base._after_physics_eager = orig_state, orig_after
    rec["finished"] = finished
    rec["last_entry"] = base.max_steps - base.hold_steps + 1  # a later first entry cannot hold in time
    return rec


def summarize_outcomes(rec: dict, objects_per_world: torch.Tensor, names, success_bounds) -> dict:
    """Per object: % of trials per outcome, % of the timed-out ones per error beyond its success
    bound and the 10th / 50th / 90th percentiles of their signed final errors, mean share of
    steps in view, median closest e_pos."""
    sb = torch.as_tensor(success_bounds, dtype=rec["final_err"].dtype)
    out = {}
    for i, name in enumerate(names):
        m = (objects_per_world == i).cpu()
        o = rec["outcome"].cpu()[m]
        timed = o >= 2
        beyond = rec["final_err"].cpu()[m][timed] >= sb
        out[name] = {
            "trials": int(m.sum()),
            "timed_out": int(timed.sum()),
            **{k: 100.0 * float((o == j).float().mean()) for j, k in enumerate(OUTCOMES)},
            "timed_out_beyond": {e: (100.0 * float(beyond[:, j].float().mean()) if len(beyond) else 0.0)
                                 for j, e in enumerate(ERRORS)},
            "timed_out_signed": _percentiles(rec["final_signed"].cpu()[m][timed]),
            "in_view": 100.0 * float((rec["in_view"].cpu()[m] / rec["steps"].cpu()[m].clamp_min(1)).mean()),
            "median_min_e_pos": float(rec["min_e_pos"].cpu()[m].median()),
        }
    return out


#: start-distance bins (m) of the timing table: [0, 1), [1, 1.5), ..., [2.5, inf)
DIST_EDGES = (1.0, 1.5, 2.0, 2.5)


def timing_by_distance(rec: dict, edges=DIST_EDGES) -> list[dict]:
    """All trials by their start distance (bins between ``edges``): trials, % success, %
    "reached", % of all trials that first entered the bounds after ``last_entry`` without
    success ("late"), median step of the first entry over the trials that entered."""
    d, o, first = rec["start_dist"].cpu().double(), rec["outcome"].cpu(), rec["first_in"].cpu()
    bins = torch.bucketize(d, torch.tensor(edges, dtype=torch.float64), right=True)
    lows = (0.0, *edges)
    rows = []
    for i, lo in enumerate(lows):
        m = bins == i
        k = int(m.sum())
        entered = first[m][first[m] > 0]
        late = (o[m] != 0) & (first[m] > rec["last_entry"])
        rows.append({"from_m": lo, "to_m": edges[i] if i < len(edges) else float("inf"), "trials": k,
                     "success": 100.0 * float((o[m] == 0).double().mean()) if k else 0.0,
                     "reached": 100.0 * float((o[m] == 2).double().mean()) if k else 0.0,
                     "late": 100.0 * float(late.double().mean()) if k else 0.0,
                     "median_first_entry": float(entered.double().quantile(0.5)) if len(entered) else None})
    return rows


def format_timing(rows: list[dict], last_entry: int) -> str:
    lines = [f"| start distance (m) | trials | success | reached | late (first entry after step {last_entry}) "
             "| median first entry (step) |", "|---|---|---|---|---|---|"]
    for r in rows:
        span = f"{r['from_m']:.1f}-{r['to_m']:.1f}" if r["to_m"] != float("inf") else f">= {r['from_m']:.1f}"
        first = "-" if r["median_first_entry"] is None else f"{r['median_first_entry']:.0f}"
        lines.append(f"| {span} | {r['trials']} | {r['success']:.0f} | {r['reached']:.0f} | {r['late']:.0f} | {first} |")
    return "\n".join(lines)


def _percentiles(x: torch.Tensor) -> dict:
    """10th, 50th and 90th percentile of each signed error over the trials ``x`` [n, 4] (empty
    lists for no trial)."""
    if len(x) == 0:
        return {e: [] for e in ERRORS}
    q = torch.quantile(x.double(), torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64), dim=0)  # [3, 4]
    return {e: [float(v) for v in q[:, j]] for j, e in enumerate(ERRORS)}


def format_signed(summary: dict) -> str:
    """The signed final errors of the timed-out trials: 10th / 50th / 90th percentile per error."""
    lines = ["| object | timed out | " + " | ".join(f"{e} (p10 / p50 / p90)" for e in ERRORS) + " |",
             "|" + "---|" * (len(ERRORS) + 2)]
    for name, r in summary.items():
        sig = r["timed_out_signed"]
        cells = [" / ".join(f"{v:+.3f}" for v in sig[e]) if sig[e] else "-" for e in ERRORS]
        lines.append(f"| {name} | {r['timed_out']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_outcomes(summary: dict) -> str:
    head = ("| object | " + " | ".join(OUTCOMES) + " | timed out with " + ", ".join(ERRORS)
            + " beyond bound | in view | median closest e_pos (m) |")
    lines = [head, "|" + "---|" * (len(OUTCOMES) + 4)]
    for name, r in summary.items():
        beyond = " / ".join(f"{r['timed_out_beyond'][e]:.0f}" for e in ERRORS)
        lines.append(f"| {name} | " + " | ".join(f"{r[k]:.0f}" for k in OUTCOMES)
                     + f" | {beyond} | {r['in_view']:.0f} % | {r['median_min_e_pos']:.3f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="default", help="a checkpoint (default: the shipped policy)")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--json", default=None)
    ap.add_argument("overrides", nargs="*", help="evaluate.py config overrides")
    args = ap.parse_args(argv)
    from hydra import compose, initialize_config_dir

    from siglona.config import from_dict
    from siglona.eval.table1 import (
        EvalConfig,
        resolve_checkpoint,
        trial_env,
        trial_layout,
    )
    from siglona.runtime import apply_matmul_precision, resolve_device

    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("evaluate", [f"eval.trials={args.trials}", "eval.runs=1", *args.overrides])
    ecfg = from_dict(EvalConfig, cfg.eval, "eval")
    ckpt = resolve_checkpoint(args.checkpoint)
    device = resolve_device(str(cfg.device))
    apply_matmul_precision(cfg, device)
    names = list(ecfg.objects)
    per_world = trial_layout(len(names), ecfg.trials)
    env, policy, _, _ = trial_env(ckpt, cfg, ecfg, device, per_world.shape[0])
    env.set_seed(ecfg.seed)
    geom = env.base_env.cfg.geometry
    rec = trial_outcomes(env, policy, per_world, ecfg.deterministic)
    summary = summarize_outcomes(rec, per_world, names, geom.success_bounds)
    print(f"\noutcomes of {ecfg.trials} trials per object (% of trials), {ckpt}, perception="
          f"{cfg.perception.mode}, device {device}\n")
    print(format_outcomes(summary))
    print("\nsigned final errors of the timed-out trials (m, rad; target frame: x along the approach, "
          "y left, yaw counter-clockwise, pitch nose down)\n")
    print(format_signed(summary))
    timing = timing_by_distance(rec)
    print(f"\nall trials by the end effector's planar start distance to its target (% of the bin's trials; "
          f"{env.base_env.max_steps} steps, a {env.base_env.hold_steps}-step hold)\n")
    print(format_timing(timing, rec["last_entry"]))
    if args.json:
        Path(args.json).write_text(json.dumps({"checkpoint": str(ckpt), "perception": cfg.perception.mode,
                                               "trials": ecfg.trials, "objects": summary,
                                               "by_start_distance": timing}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

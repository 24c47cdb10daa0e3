"""Learning curves: metrics.jsonl parsing, the grouping of seeds, and the PNGs."""

import json

import numpy as np
import pytest

from siglona.eval.curves import (PANELS, find_runs, group_curve, group_runs, load_run, main, plot_run, read_metrics)


def _write_run(path, frames, values: dict, times=None, config=None):
    """A run directory with one metrics.jsonl line per entry of ``frames``."""
    path.mkdir(parents=True, exist_ok=True)
    times = np.arange(1, len(frames) + 1) * 2.0 if times is None else times
    with open(path / "metrics.jsonl", "w") as f:
        for i, fr in enumerate(frames):
            rec = {"iteration": i + 1, "frames": int(fr), "time_s": float(times[i])}
            rec.update({k: float(v[i]) for k, v in values.items() if np.isfinite(v[i])})
            f.write(json.dumps(rec) + "\n")
    if config is not None:
        (path / "config.json").write_text(json.dumps(config))
    return path


def _siglona_values(n, rate):
    i = np.arange(1, n + 1, dtype=float)
    return {"env/success_rate": rate * i / n, "env/success_rate/short": np.minimum(1.0, 1.2 * rate * i / n),
            "env/success_rate/release": np.where(i % 2 == 0, 0.5 * rate * i / n, np.nan),  # only where episodes ended
            "env/uniform/success_rate": 0.8 * rate * i / n, "env/reward/r_hint": 0.4 * i, "env/reward/r_opt": 2.0 * i,
            "env/asc/p_near": 0.8 - 0.7 * i / n, "env/asc/p_fail": 0.2 + 0.3 * i / n, "env/asc/rho": i / n,
            "loss": 1.0 / i}


def test_plot_run_draws_a_png_into_the_run_dir(tmp_path):
    run = _write_run(tmp_path / "run", np.arange(1, 41) * 4096, _siglona_values(40, 0.9), config={"run_name": "siglona"})
    out = plot_run(run)
    assert out == run / "curves.png" and out.stat().st_size > 30_000
    import matplotlib.image as mpimg

    img = mpimg.imread(out)
    assert img.shape[:2] == (850, 1600) and img[..., :3].std() > 0.05  # drawn, not blank


def test_panels_pick_the_env_keys():
    success, reward, asc = PANELS
    assert [success.match(k) for k in ("env/success_rate", "env/success_rate/long", "env/uniform/success_rate",
                                       "env/uniform/success_rate/short", "env/short/success_rate",
                                       "env/asc/running_success", "env/failure_rate/long")] == \
        ["all", "long", "uniform all", "uniform short", "short", None, None]
    assert reward.match("env/reward/r_hint") == "r_hint" and reward.match("reward_step_mean") is None
    assert asc.match("env/asc/p_near") == "p_near" and asc.match("env/success_rate") is None


def test_resumed_run_keeps_the_later_lines_and_adds_up_wall_clock(tmp_path):
    # frames 1..5 at 1..5 s, then a process resumed from the checkpoint at frames 3 logs 4, 5, 6
    # at 1, 2, 3 s of its own clock
    path = tmp_path / "r"
    path.mkdir()
    lines = [(f, t, 10.0 * f) for f, t in zip((1, 2, 3, 4, 5), (1, 2, 3, 4, 5))] + \
            [(f, t, 100.0 * f) for f, t in zip((4, 5, 6), (1, 2, 3))]
    (path / "metrics.jsonl").write_text("".join(json.dumps({"frames": f, "time_s": t, "x": x}) + "\n" for f, t, x in lines))
    run = load_run(path)
    np.testing.assert_array_equal(run.frames, [1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(run.metrics["x"], [10, 20, 30, 400, 500, 600])
    np.testing.assert_array_equal(run.wall_s, [1, 2, 3, 6, 7, 8])


def test_bad_lines(tmp_path):
    path = tmp_path / "r"
    path.mkdir()
    (path / "metrics.jsonl").write_text('{"frames": 1}\n{"frames": 2, "x": \n{"frames": 3}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl:2: not a JSON object"):
        read_metrics(path)
    (path / "metrics.jsonl").write_text('{"frames": 1}\n{"frames": 2}\n{"frames": 3, "x"')  # still being written
    assert [r["frames"] for r in read_metrics(path)] == [1, 2]
    with pytest.raises(FileNotFoundError, match="nowhere"):
        read_metrics(tmp_path / "nowhere")


def test_groups_of_seeds_average_per_env_step(tmp_path):
    # Two seeds of "siglona" on the same frames, one of "no_asc" on a coarser grid: the group's
    # mean, min and max are the seeds' per point; a run on another grid is interpolated onto the
    # union of the grids inside the range all cover.
    frames = np.arange(1, 11) * 100
    rng = np.random.default_rng(1)
    a, b = rng.random(10), rng.random(10)
    runs = [load_run(_write_run(tmp_path / "s0", frames, {"env/success_rate": a}, config={"run_name": "siglona", "seed": 0})),
            load_run(_write_run(tmp_path / "s1", frames, {"env/success_rate": b}, config={"run_name": "siglona", "seed": 1})),
            load_run(_write_run(tmp_path / "n0", frames[::3], {"env/success_rate": frames[::3] / 1000.0},
                                config={"run_name": "no_asc", "seed": 0}))]
    groups = group_runs(runs)
    assert {k: len(v) for k, v in groups.items()} == {"siglona": 2, "no_asc": 1}
    grid, mean, low, high = group_curve(groups["siglona"], "env/success_rate")
    np.testing.assert_array_equal(grid, frames)
    np.testing.assert_allclose(mean, (a + b) / 2, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(low, np.minimum(a, b))
    np.testing.assert_array_equal(high, np.maximum(a, b))
    # siglona seed 0 with no_asc as one group (grouped by seed): union grid within [100, 1000]
    by_seed = group_runs(runs, "seed")
    grid, mean, _, _ = group_curve(by_seed["0"], "env/success_rate")
    np.testing.assert_array_equal(grid, frames)
    np.testing.assert_allclose(mean, (a + frames / 1000.0) / 2, atol=1e-12)  # n0 is linear: interpolated exactly
    assert group_curve(groups["siglona"], "env/reward/r_opt") is None
    with pytest.raises(KeyError, match=r"--label-by algo.lr: .*s0/config.json has no key algo.lr"):
        group_runs(runs, "algo.lr")


def test_cli_draws_a_sweep_on_one_figure(tmp_path, capsys):
    sweep = tmp_path / "multirun"
    for k, (name, rate) in enumerate((("siglona", 0.9), ("siglona", 0.8), ("no_asc", 0.5))):
        _write_run(sweep / f"{k}_{name}", np.arange(1, 21) * 4096, _siglona_values(20, rate),
                   config={"run_name": name, "seed": k})
    assert len(find_runs([sweep])) == 3
    out = tmp_path / "fig.png"
    assert main([str(sweep), "--out", str(out)]) == 0
    assert out.stat().st_size > 30_000 and str(out) in capsys.readouterr().out
    with pytest.raises(FileNotFoundError, match="no metrics.jsonl"):
        find_runs([tmp_path / "empty"])

"""Table-1 bookkeeping on a scripted env with known success, and the table printer."""

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from siglona.eval.table1 import (PAPER_TABLE1, TABLE1_OBJECTS, average_checkpoints, format_table, run_trials,
                                summarize, trial_layout)


class Scripted(EnvBase):
    """World w with object o ends its first episode after 3 + o steps, successful iff o is even
    or (for object 1) iff the world index is a multiple of 4; every later episode succeeds (and
    must not count)."""

    batch_locked = True

    def __init__(self, n):
        super().__init__(device="cpu", batch_size=torch.Size([n]))
        self.n = n
        self.fixed_objects = None
        self.observation_spec = Composite(obs=Unbounded((n, 1)), success=Categorical(2, (n, 1), dtype=torch.bool), shape=(n,))
        self.action_spec = Unbounded((n, 1))
        self.reward_spec = Unbounded((n, 1))
        self.done_spec = Composite(done=Categorical(2, (n, 1), dtype=torch.bool),
                                   terminated=Categorical(2, (n, 1), dtype=torch.bool), shape=(n,))
        self.t = torch.zeros(n, dtype=torch.long)
        self.episode = torch.zeros(n, dtype=torch.long)

    def _set_seed(self, seed):
        pass

    def _reset(self, td):
        if td is not None and "_reset" in td.keys():  # a partial reset starts a later episode
            mask = td["_reset"].view(-1)
            self.episode += mask.long()
        else:  # a full reset starts the trials afresh
            mask = torch.ones(self.n, dtype=torch.bool)
            self.episode.zero_()
        self.t[mask] = 0
        f = torch.zeros(self.n, 1, dtype=torch.bool)
        return TensorDict({"obs": torch.zeros(self.n, 1), "success": f, "done": f.clone(),
                           "terminated": f.clone()}, batch_size=[self.n])

    def _step(self, td):
        self.t += 1
        o = self.fixed_objects
        end = self.t >= 3 + o
        first = (o % 2 == 0) | ((o == 1) & (torch.arange(self.n) % 4 == 0))
        succ = end & torch.where(self.episode == 0, first, torch.ones_like(first))
        d = end.unsqueeze(-1)
        return TensorDict({"obs": self.t.float().unsqueeze(-1), "reward": torch.zeros(self.n, 1),
                           "success": succ.unsqueeze(-1), "done": d, "terminated": d.clone()}, batch_size=[self.n])


def test_bookkeeping_runs_by_trials():
    objects, runs, trials = 4, 3, 100
    env = Scripted(objects * trials)
    per_world = torch.arange(objects).repeat_interleave(trials)
    policy = lambda td: td.set("action", torch.zeros(td.batch_size[0], 1))  # noqa: E731
    succ = {}
    for r in range(runs):
        s = run_trials(env, policy, per_world, max_steps=20, check_every=5).view(objects, trials)
        for i in range(objects):
            succ.setdefault(f"o{i}", []).append(s[i].numpy())
    res = summarize({k: np.stack(v) for k, v in succ.items()})
    assert res["o0"]["mean"] == 100.0 and res["o2"]["mean"] == 100.0 and res["o3"]["mean"] == 0.0
    # object 1: worlds 100..199, those with index % 4 == 0 succeed -> 25 %, in every run
    assert res["o1"]["runs"] == [25.0, 25.0, 25.0] and res["o1"]["std"] == 0.0


def test_bookkeeping_runs_side_by_side():
    # eval.parallel_runs: the 3 runs as 3 x 4 x 100 worlds of one rollout, split run-major
    objects, runs, trials = 4, 3, 100
    per_world = trial_layout(objects, trials, runs)
    assert per_world.shape == (runs * objects * trials,)
    assert per_world[:trials].eq(0).all() and per_world[trials * objects: trials * (objects + 1)].eq(0).all()
    assert per_world[trials * (objects - 1): trials * objects].eq(objects - 1).all()
    env = Scripted(runs * objects * trials)
    policy = lambda td: td.set("action", torch.zeros(td.batch_size[0], 1))  # noqa: E731
    s = run_trials(env, policy, per_world, max_steps=20, check_every=5).view(runs, objects, trials)
    res = summarize({f"o{i}": s[:, i].numpy() for i in range(objects)})
    assert res["o0"]["mean"] == 100.0 and res["o2"]["mean"] == 100.0 and res["o3"]["mean"] == 0.0
    assert res["o1"]["runs"] == [25.0, 25.0, 25.0]


def test_summary_mean_and_std():
    s = {"a": np.array([[1, 1, 0, 0], [1, 0, 0, 0], [1, 1, 1, 0]], dtype=bool)}
    r = summarize(s)["a"]
    assert r["runs"] == [50.0, 25.0, 75.0]
    assert r["mean"] == pytest.approx(50.0) and r["std"] == pytest.approx(np.std([50, 25, 75]))


def test_average_of_checkpoints_of_one_run():
    # Three checkpoints of one run (3 runs x 4 trials each) and a lone one of another: the first
    # group gets a row whose mean is the mean of the checkpoints' means and whose std is the spread
    # across them; a run with one checkpoint gets none.
    rng = np.random.default_rng(3)
    draws = {f"r{k}": {"a": rng.random((3, 4)) < p, "b": rng.random((3, 4)) < 0.5}
             for k, p in enumerate((0.2, 0.5, 0.9, 0.4))}
    rows = {n: summarize(d) for n, d in draws.items()}
    avg = average_checkpoints(rows, {"run A": ["r0", "r1", "r2"], "run B": ["r3"]})
    assert set(avg) == {"run A"}
    for o in ("a", "b"):
        per_ckpt = np.array([100.0 * draws[n][o].astype(np.float64).mean() for n in ("r0", "r1", "r2")])
        assert avg["run A"][o]["mean"] == pytest.approx(per_ckpt.mean(), abs=1e-12)
        assert avg["run A"][o]["std"] == pytest.approx(per_ckpt.std(), abs=1e-12)
        assert avg["run A"][o]["checkpoints"] == 3 and len(avg["run A"][o]["runs"]) == 9


def test_average_across_seeds_of_one_method(tmp_path):
    # Method A: seed 0 at two checkpoints, seeds 1 and 2 at one each; method B: one seed. A gets a
    # row whose value per object is the mean over the seeds of each seed's checkpoint mean, ± the
    # population std across the seeds (float64 NumPy from the raw trials); B gets none. The
    # written table has that row, named for the seeds, and says what it is.
    from siglona.eval.table1 import EvalConfig, average_seeds, write_results

    rng = np.random.default_rng(5)
    ps = {"a0": 0.2, "a0b": 0.6, "a1": 0.9, "a2": 0.4, "b0": 0.5}
    draws = {n: {"a": rng.random((3, 4)) < p, "b": rng.random((3, 4)) < 1 - p} for n, p in ps.items()}
    rows = {n: summarize(d) for n, d in draws.items()}
    groups = {"A (seed 0)": ["a0", "a0b"], "A (seed 1)": ["a1"], "A (seed 2)": ["a2"], "B (seed 0)": ["b0"]}
    methods = {"A (seed 0)": "A", "A (seed 1)": "A", "A (seed 2)": "A", "B (seed 0)": "B"}
    avg = average_seeds(rows, groups, methods)
    assert set(avg) == {"A"}
    for o in ("a", "b"):
        rate = {n: 100.0 * draws[n][o].astype(np.float64).mean() for n in draws}
        per_seed = np.array([(rate["a0"] + rate["a0b"]) / 2, rate["a1"], rate["a2"]])
        assert avg["A"][o]["mean"] == pytest.approx(per_seed.mean(), abs=1e-12)
        assert avg["A"][o]["std"] == pytest.approx(per_seed.std(), abs=1e-12)
        assert avg["A"][o]["seeds"] == 3 and len(avg["A"][o]["runs"]) == 12
    table, out = write_results(tmp_path, rows, groups, ["a", "b"], EvalConfig(checkpoints=list(rows)), "sim50",
                               "cpu", list(rows), complete=True, methods=methods)
    assert "A, mean of 3 seeds" in out and "A (seed 0), mean of 2 checkpoints" in out and "B, mean of 1 seeds" not in out
    assert out["A, mean of 3 seeds"]["a"]["mean"] == pytest.approx(avg["A"]["a"]["mean"])
    assert "| A, mean of 3 seeds |" in table and "± the std across the seeds" in table
    _, out = write_results(tmp_path, rows, groups, ["a", "b"], EvalConfig(checkpoints=list(rows), average_seeds=False),
                           "sim50", "cpu", list(rows), complete=True, methods=methods)
    assert not any("seeds" in n for n in out)


def test_method_labels_keep_checkpoints_that_trained_differently_apart():
    # Two seeds and a resumed process of one experiment (seed, resume, deadline, commit and logging
    # differ) are one method; a variant with speed=eager and a new minibatch size is named with
    # exactly those settings, and the others of its run name with theirs; another experiment
    # keeps its name. A config without a run name falls back to its folder's name.
    from siglona.eval.table1 import method_labels

    base = {"run_name": "siglona", "seed": 0, "speed": "auto", "commit": "a", "resume": None,
            "algo": {"lr": 3e-4, "minibatch_size": 8192, "deadline": 1}, "logger": {"project": "p"}}

    def cfg(**changes):
        c = json.loads(json.dumps(base))
        for key, value in changes.items():
            *head, last = key.split("__")
            d = c
            for h in head:
                d = d[h]
            d[last] = value
        return c

    same = [cfg(), cfg(seed=1, commit="b"), cfg(resume="x.pt", algo__deadline=2, logger__project="q")]
    assert method_labels(same, ["d0", "d1", "d2"]) == ["siglona"] * 3
    mixed = same + [cfg(speed="eager", algo__minibatch_size=32768), cfg(run_name="no_hint", seed=2)]
    got = method_labels(mixed, ["d0", "d1", "d2", "d3", "d4"])
    assert got[:3] == ["siglona [algo.minibatch_size=8192, speed=auto]"] * 3
    assert got[3] == "siglona [algo.minibatch_size=32768, speed=eager]" and got[4] == "no_hint"
    nameless = cfg()
    del nameless["run_name"]
    assert method_labels([nameless], ["run_dir"]) == ["run_dir"]


def test_table_printer_fixture():
    rows = {"siglona (seed 0)": {o: {"mean": 90.0 + i, "std": 1.5} for i, o in enumerate(TABLE1_OBJECTS)}}
    table = format_table(rows, TABLE1_OBJECTS, PAPER_TABLE1)
    lines = table.splitlines()
    assert lines[0] == "| method | Cuboid | Apple | Sugar | Sphere | Conditioner | Shampoo | Basket | Box | mean |"
    assert lines[2] == ("| siglona (seed 0) | 90.0 ± 1.5 | 91.0 ± 1.5 | 92.0 ± 1.5 | 93.0 ± 1.5 | 94.0 ± 1.5 | "
                        "95.0 ± 1.5 | 96.0 ± 1.5 | 97.0 ± 1.5 | 93.5 |")
    assert lines[3].startswith("| paper: SigLoMa | 96.3 | 97.0 |") and len(lines) == 3 + len(PAPER_TABLE1)


def test_checkpoint_names_resolve(tmp_path, monkeypatch):
    # eval.checkpoints=[default] is the shipped file; a missing one (shipped or given) is one
    # error that names the file and the option.
    import siglona.eval.table1 as ev

    if ev.shipped_policy_path().is_file():
        assert ev.resolve_checkpoint("default") == ev.shipped_policy_path()
    monkeypatch.setattr(ev, "shipped_policy_path", lambda: tmp_path / "nope.pt")
    with pytest.raises(FileNotFoundError, match=r"eval.checkpoints: the shipped SigLoMa checkpoint .*nope.pt"):
        ev.resolve_checkpoint("default")
    with pytest.raises(FileNotFoundError, match=r"eval.checkpoints: checkpoint .*other.pt"):
        ev.resolve_checkpoint(tmp_path / "other.pt")
    (tmp_path / "other.pt").write_bytes(b"x")
    assert ev.resolve_checkpoint(str(tmp_path / "other.pt")) == tmp_path / "other.pt"


def _shipped_state():
    import siglona.eval.table1 as ev

    path = ev.shipped_policy_path()
    if not path.is_file():
        pytest.skip(f"this copy ships no SigLoMa checkpoint ({path})")
    return torch.load(path, weights_only=True)


def _with_config(state, **task):
    """A copy of a checkpoint whose training config's task section has ``task`` set."""
    import copy
    import json

    state = copy.deepcopy(state)
    cfg = json.loads(state["meta"]["config"])
    cfg["task"].update(task)
    state["meta"]["config"] = json.dumps(cfg)
    return state


def test_check_checkpoint_names_the_file_and_what_was_expected(tmp_path):
    # The shipped policy passes; a locomotion run's checkpoint, a controller file, a dict without
    # an actor and a file torch cannot read each give one error naming the file and the format.
    import siglona.eval.table1 as ev
    from siglona.checkpoint import CheckpointError, save_checkpoint

    state = _shipped_state()
    assert ev.check_checkpoint(ev.shipped_policy_path())["task"]["name"] == "siglona"
    save_checkpoint(tmp_path / "loco.pt", _with_config(state, name="locomotion"))
    save_checkpoint(tmp_path / "noactor.pt", {"meta": state["meta"], "iteration": 3})
    (tmp_path / "noise.pt").write_bytes(np.random.default_rng(0).bytes(256))
    controller = ev.shipped_policy_path().with_name("go2_controller.pt")
    cases = {tmp_path / "loco.pt": r"\(task.name=locomotion\), this run has task.name=siglona",
             tmp_path / "noactor.pt": r"keys \['iteration', 'meta'\], expected a policy checkpoint",
             tmp_path / "noise.pt": r"is not a siglona checkpoint \(not a torch.save file"}
    if controller.is_file():
        cases[controller] = "is a low-level controller file .*expected a policy checkpoint"
    for path, why in cases.items():
        with pytest.raises(CheckpointError, match=rf"{path}.*{why}"):
            ev.check_checkpoint(path)
    save_checkpoint(tmp_path / "elsewhere.pt", _with_config(state, controller=str(tmp_path / "gone.pt")))
    with pytest.raises(FileNotFoundError, match="eval.controller"):
        ev.check_checkpoint(tmp_path / "elsewhere.pt")
    assert ev.check_checkpoint(tmp_path / "elsewhere.pt", controller="default")


def _eval_cfg(checkpoints, extra=()):
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    overrides = ["device=cpu", f"eval.checkpoints=[{','.join(map(str, checkpoints))}]", "eval.runs=1",
                 "eval.trials=1", "eval.objects=[sphere]", "eval.wandb_table=false", "logger.writers=[csv]",
                 *extra]
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        return compose("evaluate", overrides=overrides)


def test_every_checkpoint_is_checked_before_the_first_rollout(tmp_path, monkeypatch):
    # A good checkpoint, then a random file: the error names the file before any env is built.
    import siglona.envs.pipeline as pipeline
    from siglona.checkpoint import CheckpointError
    from siglona.eval.table1 import evaluate, shipped_policy_path

    _shipped_state()
    bad = tmp_path / "random.pt"
    bad.write_bytes(b"not a checkpoint")
    built = []
    monkeypatch.setattr(pipeline, "make_siglona_env", lambda *a, **k: built.append(a))
    with pytest.raises(CheckpointError, match=str(bad)):
        evaluate(_eval_cfg([shipped_policy_path(), bad]), tmp_path / "ev")
    assert built == [] and not (tmp_path / "ev" / "results.json").exists()


@pytest.mark.needs_go2
def test_rows_of_finished_checkpoints_stay_on_disk_when_a_later_one_crashes(tmp_path, capsys):
    # The shipped policy with 0.2 s episodes (11 steps a trial), then a checkpoint that passes the
    # check but whose actor does not fit its config (a resized weight): the evaluation raises at
    # the second, and the first one's row is already in results.json and table.md. Progress
    # lines (step / total, trials ended, seconds) went to stdout during the rollout.
    import json
    import re

    from siglona.checkpoint import save_checkpoint
    from siglona.eval.table1 import evaluate

    state = _with_config(_shipped_state(), episode_s=0.2)
    save_checkpoint(tmp_path / "good.pt", state)
    key = next(k for k, v in state["actor"].items() if v.ndim == 2)
    state["actor"][key] = torch.zeros(state["actor"][key].shape[0] + 1, state["actor"][key].shape[1])
    save_checkpoint(tmp_path / "bad.pt", state)
    out = tmp_path / "ev"
    with pytest.raises(RuntimeError, match="size mismatch"):
        evaluate(_eval_cfg([tmp_path / "good.pt", tmp_path / "bad.pt"], ["eval.progress_every=5"]), out)
    res = json.loads((out / "results.json").read_text())
    assert res["complete"] is False and res["evaluated"] == [str(tmp_path / "good.pt")]
    (name,) = res["rows"]
    assert name.startswith("siglona (seed 0) it") and res["rows"][name]["sphere"]["runs"][0] in (0.0, 100.0)
    table = (out / "table.md").read_text()
    assert name in table and "Partial: 1 of 2 checkpoints evaluated." in table
    printed = capsys.readouterr()
    steps = [int(m) for m in re.findall(r"\[eval 1/2 .*good.pt\] run 1/1: step (\d+)/11, [01]/1 trials ended, \d+ s",
                                         printed.out)]
    assert steps and steps == sorted(steps) and set(steps) <= {5, 10, 11}
    assert "bad.pt] failed; the rows of the 1 checkpoint(s) before it are in" in printed.err

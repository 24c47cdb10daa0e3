"""The trainer's reliability: a signal ends the run with a checkpoint, a resume continues it
exactly, a checkpoint of another experiment or a bad value is refused naming what is wrong."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from siglona.checkpoint import load_checkpoint, save_checkpoint
from siglona.config import ConfigError, from_dict
from siglona.rl.ppo import PPOConfig
from siglona.rl.trainer import check_resume, continue_metrics

ROOT = Path(__file__).resolve().parents[1]
RUN = [sys.executable, str(ROOT / "tests" / "_interrupted_run.py")]


def _rows(run_dir: Path) -> list[int]:
    path = run_dir / "metrics.jsonl"
    return [json.loads(line)["iteration"] for line in path.read_text().splitlines()] if path.is_file() else []


def test_sigterm_saves_the_last_finished_iteration_and_resume_continues_it(tmp_path):
    first = tmp_path / "first"
    proc = subprocess.Popen(RUN + [str(first), "100000"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while len(_rows(first)) < 3 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGTERM, err[-2000:]  # the process ends by the signal it got
    done = _rows(first)
    state = load_checkpoint(first / "checkpoint.pt")
    assert state["iteration"] == len(done) >= 3 and done == list(range(1, len(done) + 1))
    assert state["frames"] == state["iteration"] * 8 * 4

    # the resumed run starts with the first run's rows and adds each later iteration once
    second = tmp_path / "second"
    proc = subprocess.run(RUN + [str(second), str(len(done) + 2), str(first / "checkpoint.pt")], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert _rows(second) == list(range(1, len(done) + 3))
    assert load_checkpoint(second / "checkpoint.pt")["iteration"] == len(done) + 2


def _point_mass_trainer(run_dir, **algo):
    from test_training import PointMass

    from siglona.modules import build_policy
    from siglona.rl.trainer import Trainer

    torch.manual_seed(0)
    env = PointMass(n=4)
    policy = {"encoder": "flat", "distribution": "normal", "actor_hidden": [8], "critic_hidden": [8],
              "obs_keys": {"flat": ["policy_obs"], "critic": ["critic_obs"]}}
    parts = build_policy(policy, env.action_spec, observation_spec=env.observation_spec)
    return Trainer(env, parts, PPOConfig(steps_per_env=2, minibatch_size=8, epochs=1, save_every=1000, **algo),
                   run_dir=run_dir, progress=False)


def test_sigint_ends_the_iteration_in_flight_with_a_checkpoint(tmp_path):
    t = _point_mass_trainer(tmp_path, max_iterations=50)

    def at(trainer, logs):  # Ctrl-C while iteration 3 runs: the handler the trainer installed
        if trainer.iteration == 3:
            signal.getsignal(signal.SIGINT)(signal.SIGINT, None)

    t.train(on_iteration=at)
    assert t.stop_signal == signal.SIGINT and t.iteration == 3
    assert load_checkpoint(tmp_path / "checkpoint.pt")["iteration"] == 3
    assert _rows(tmp_path) == [1, 2, 3]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # given back after the loop


def test_resume_at_the_budget_trains_no_further_iteration(tmp_path):
    a = _point_mass_trainer(tmp_path / "a", max_iterations=2)
    a.train()
    b = _point_mass_trainer(tmp_path / "b", max_iterations=2)
    b.load_state_dict(load_checkpoint(tmp_path / "a" / "checkpoint.pt"))
    assert b.train() == {} and b.iteration == 2
    assert load_checkpoint(tmp_path / "b" / "checkpoint.pt")["iteration"] == 2
    assert not (tmp_path / "b" / "metrics.jsonl").exists()


def test_continue_metrics_keeps_each_iteration_once_and_skips_a_cut_line(tmp_path):
    src = tmp_path / "metrics.jsonl"
    src.write_text("".join(json.dumps({"iteration": i, "r": i / 10}) + "\n" for i in range(1, 8)) + '{"itera')
    continue_metrics(tmp_path, src, 5)  # the same run directory: rewritten in place
    assert [json.loads(x)["iteration"] for x in src.read_text().splitlines()] == [1, 2, 3, 4, 5]


def _stored(config: dict) -> dict:
    return {"actor": {}, "meta": {"config": json.dumps(config)}}


SIGLONA = {"run_name": "siglona", "task": {"name": "siglona", "episode_s": 6.0},
           "policy": {"encoder": "tcn", "actor_hidden": [512, 256, 128], "tcn": {"channels": [32], "impl": "auto"}},
           "algo": {"lr": 3e-4, "compile": None}, "seed": 0}


def test_resume_refuses_a_checkpoint_of_another_experiment_naming_both():
    enc_mlp = {**SIGLONA, "run_name": "enc_mlp", "policy": {**SIGLONA["policy"], "encoder": "mlp"}}
    with pytest.raises(ValueError, match=r"a.pt was trained as enc_mlp \(policy.encoder=mlp\), this run is "
                                         r"siglona \(policy.encoder=tcn\)"):
        check_resume(_stored(enc_mlp), SIGLONA, "a.pt")
    loco = {**SIGLONA, "run_name": "locomotion", "task": {"name": "locomotion"}}
    with pytest.raises(ValueError, match=r"trained as locomotion \(task.name=locomotion\)"):
        check_resume(_stored(loco), SIGLONA, "a.pt")
    wider = {**SIGLONA, "policy": {**SIGLONA["policy"], "actor_hidden": [256, 128]}}
    with pytest.raises(ConfigError, match=r"another architecture \(policy.actor_hidden: \[256, 128\] there"):
        check_resume(_stored(wider), SIGLONA, "a.pt")
    with pytest.raises(ValueError, match="a.pt"):
        check_resume({"weights": torch.zeros(2)}, SIGLONA, "a.pt")


def test_resume_lists_what_this_run_changes_and_ignores_speed_keys():
    # a config stored before the speed plan (algo.compile, tcn.impl) resumes into this one
    now = {**SIGLONA, "algo": {"lr": 1e-2}, "seed": 3, "resume": "a.pt", "commit": "abc"}
    now["policy"] = {**SIGLONA["policy"], "tcn": {"channels": [32]}}
    changes = check_resume(_stored(SIGLONA), now, "a.pt")
    assert changes == {"algo.lr": (3e-4, 1e-2), "seed": (0, 3)}


def test_train_checks_the_resumed_checkpoint_before_writing_the_run_directory(tmp_path):
    from hydra import compose, initialize_config_dir

    from siglona.rl.trainer import train

    other = tmp_path / "enc_mlp.pt"
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        mlp = compose("config", overrides=["+experiment=enc_mlp"])
        cfg = compose("config", overrides=["+experiment=siglona", f"resume={other}", "device=cpu"])
    from omegaconf import OmegaConf

    save_checkpoint(other, _stored(OmegaConf.to_container(mlp, resolve=True)))
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text('{"keep": true}')
    with pytest.raises(ValueError, match="trained as enc_mlp"):
        train(cfg, run_dir)
    assert (run_dir / "config.json").read_text() == '{"keep": true}'
    assert sorted(p.name for p in run_dir.iterdir()) == ["config.json"]


def test_the_checkpoint_learning_rate_gives_way_to_this_runs(tmp_path):
    a = _point_mass_trainer(tmp_path, max_iterations=1)
    a.train()
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["lr"] == pytest.approx(3e-4)
    b = _point_mass_trainer(tmp_path / "b", lr=1e-2)
    b.load_state_dict(state, lr=1e-2)
    assert b.algo.lr == pytest.approx(1e-2)
    assert all(g["lr"] == pytest.approx(1e-2) for g in b.algo.optim.param_groups)
    b.load_state_dict(state)  # no rate given: the checkpoint's
    assert b.algo.lr == pytest.approx(3e-4)


@pytest.mark.parametrize("key, value, message", [
    ("max_grad_norm", -1.0, "algo.max_grad_norm must be a positive number"),
    ("entropy_coeff", -0.01, "algo.entropy_coeff must be a number >= 0"),
    ("critic_coeff", 0.0, "algo.critic_coeff must be a positive number"),
    ("clip_value", -0.2, "algo.clip_value must be a positive number or null"),
    ("lr_min", 1e-2, r"algo.lr must lie in \[algo.lr_min, algo.lr_max\]"),
    ("lr_max", 1e-5, r"algo.lr must lie in \[algo.lr_min, algo.lr_max\]"),
    ("epochs", "5", "algo.epochs must be int"),
    ("max_minutes", 0, "algo.max_minutes must be a positive number or null"),
])
def test_bad_algo_values_fail_naming_their_key(key, value, message):
    with pytest.raises(ConfigError, match=message):
        from_dict(PPOConfig, {key: value}, "algo")


def test_train_checks_the_minibatch_size_before_building_the_env(tmp_path, monkeypatch):
    """10 worlds x 8 steps = 80 samples do not split into minibatches of 48: one ConfigError that
    names the key and the nearest size that does (40), before the env is built."""
    from hydra import compose, initialize_config_dir

    import siglona.rl.trainer as trainer_mod

    monkeypatch.setattr(trainer_mod, "make_env", lambda *a, **k: pytest.fail("the env was built"))
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=siglona", "device=cpu", "env.num_envs=10",
                                           "algo.minibatch_size=48"])
    with pytest.raises(ConfigError, match=r"algo\.minibatch_size=48 .* 10 x 8 = 80 .*algo\.minibatch_size=40"):
        trainer_mod.train(cfg, tmp_path / "run")


@pytest.mark.parametrize("override, message", [
    ("env.num_envs=abc", "env.num_envs must be a positive integer, got 'abc'"),
    ("+env.num_env=2", r"unknown key\(s\) env.num_env"),
    ("task.episode_s=-1", "task.episode_s must be > 0, got -1"),
    ("task.success_hold_s=0", "task.success_hold_s must be > 0, got 0"),
    ("+task.compile=true", "task.compile is not a config key"),
    ("speed=fast", "speed must be one of auto, eager, got 'fast'"),
    ("task.spawn.ahead=[3.0,1.0]", r"task.spawn.ahead must be a \(low, high\) pair with low <= high"),
    ("task.asc.s_thresh=2", r"task.asc.s_thresh must lie in \(0, 1\], got 2"),
    ("task.reward.sigma=0", "task.reward.sigma must be > 0, got 0"),
    ("task.randomization.friction=[-1,2]", r"task.randomization.friction must be >= 0 \(each value\)"),
    ("perception.noise.drop_prob=1.0", r"perception.noise.drop_prob must lie in \[0, 1\)"),
    ("env.sim.decimation=0", "task.sim.decimation must be >= 1"),
    ("task.episode_s=nan", "task.episode_s must be > 0, got nan"),
    ("device=gpu", "device='gpu' is not a torch device"),
])
def test_bad_run_values_fail_naming_their_key(override, message):
    from hydra import compose, initialize_config_dir

    from siglona.envs.pipeline import make_env
    from siglona.runtime import resolve_device
    from siglona.speed import plan_for

    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=siglona", "env.num_envs=2", override])
    with pytest.raises(ConfigError, match=message):
        device = resolve_device(cfg.device)
        make_env(cfg, device, speed=plan_for(cfg, device))

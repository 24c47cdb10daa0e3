"""PPO (siglona.rl.ppo), its trainer (siglona.rl.trainer) and the train.py entry point, end to end
on the CPU."""

import json
import warnings
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from siglona.checkpoint import load_checkpoint
from siglona.config import ConfigError, flatten
from siglona.modules import build_policy
from siglona.rl.ppo import PPO, PPOConfig
from siglona.rl.trainer import Trainer
from siglona.speed import EAGER

CONF = str(Path(__file__).resolve().parents[1] / "conf")


class PointMass(EnvBase):
    """Batched 2-D point mass: x' = x + 0.1 a, reward -|x'|^2, 20-step episodes."""

    batch_locked = True

    def __init__(self, n=64, seed=0):
        super().__init__(device="cpu", batch_size=torch.Size([n]))
        self.n = n
        self.observation_spec = Composite(policy_obs=Unbounded((n, 2)), critic_obs=Unbounded((n, 2)), shape=(n,))
        self.action_spec = Unbounded((n, 2))
        self.reward_spec = Unbounded((n, 1))
        self.done_spec = Composite(done=Categorical(2, (n, 1), dtype=torch.bool),
                                   terminated=Categorical(2, (n, 1), dtype=torch.bool),
                                   truncated=Categorical(2, (n, 1), dtype=torch.bool), shape=(n,))
        self.x = torch.zeros(n, 2)
        self.t = torch.zeros(n, dtype=torch.long)
        self.set_seed(seed)

    def _set_seed(self, seed):
        self.g = torch.Generator().manual_seed(seed)

    def _obs(self, **kw):
        return TensorDict({"policy_obs": self.x.clone(), "critic_obs": self.x.clone(), **kw}, batch_size=[self.n])

    def _reset(self, td):
        mask = td["_reset"].view(-1) if td is not None and "_reset" in td.keys() else torch.ones(self.n, dtype=torch.bool)
        self.x[mask] = 2 * torch.rand(int(mask.sum()), 2, generator=self.g) - 1
        self.t[mask] = 0
        f = torch.zeros(self.n, 1, dtype=torch.bool)
        return self._obs(done=f, terminated=f.clone(), truncated=f.clone())

    def _step(self, td):
        self.x = self.x + 0.1 * td["action"].clamp(-3, 3)
        self.t += 1
        trunc = (self.t >= 20).unsqueeze(-1)
        return self._obs(reward=-(self.x**2).sum(-1, keepdim=True), done=trunc,
                         terminated=torch.zeros_like(trunc), truncated=trunc)


def test_trainer_improves_a_point_mass_policy_and_resumes_its_count(tmp_path):
    torch.manual_seed(0)
    env = PointMass()
    policy = {"encoder": "flat", "distribution": "normal", "init_std": 1.0, "actor_hidden": [64, 64],
              "critic_hidden": [64, 64], "obs_keys": {"flat": ["policy_obs"], "critic": ["critic_obs"]}}
    parts = build_policy(policy, env.action_spec, observation_spec=env.observation_spec)
    cfg = PPOConfig(steps_per_env=20, minibatch_size=320, epochs=5, lr=3e-3, entropy_coeff=0.0,
                    max_iterations=25, save_every=1000, keep_every=10)
    rewards = []
    trainer = Trainer(env, parts, cfg, run_dir=tmp_path, progress=False)
    trainer.train(on_iteration=lambda t, logs: rewards.append(logs["reward_step_mean"]))
    # a random policy scores about -0.8 per step here; a good one drives x to 0 within a few steps
    assert sum(rewards[:3]) / 3 < -0.5
    assert sum(rewards[-3:]) / 3 > 0.5 * sum(rewards[:3]) / 3
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert state["iteration"] == 25 and state["frames"] == 25 * 64 * 20
    kept = sorted(p.name for p in tmp_path.glob("checkpoint_it*.pt"))
    assert kept == ["checkpoint_it000010.pt", "checkpoint_it000020.pt"]
    assert load_checkpoint(tmp_path / kept[0])["frames"] == 10 * 64 * 20
    # resuming continues the count
    trainer2 = Trainer(PointMass(), build_policy(policy, env.action_spec, observation_spec=env.observation_spec),
                       PPOConfig(**{**cfg.__dict__, "max_iterations": 27}), run_dir=tmp_path / "b", progress=False)
    trainer2.load_state_dict(state)
    trainer2.train()
    assert load_checkpoint(tmp_path / "b" / "checkpoint.pt")["iteration"] == 27
    # a stripped checkpoint (no optimiser, as siglona.deploy.ship writes) resumes with a warning
    stripped = {k: v for k, v in state.items() if k != "optimizer"}
    trainer3 = Trainer(PointMass(), build_policy(policy, env.action_spec, observation_spec=env.observation_spec),
                       PPOConfig(**{**cfg.__dict__, "max_iterations": 26}), run_dir=tmp_path / "c", progress=False)
    with pytest.warns(UserWarning, match="no optimiser state"):
        trainer3.load_state_dict(stripped)
    assert trainer3.iteration == 25
    torch.testing.assert_close(trainer3.algo.actor.state_dict(), state["actor"])


def test_bf16_update_learns_the_point_mass_as_float32_does(tmp_path):
    """The plan's bf16 (the loss's forward under autocast) trains the point mass of the test above
    as float32 does: from the random policy's -0.7 a step to within 0.01 of float32's final reward
    (about -0.02 a step for both on a CPU)."""
    policy = {"encoder": "flat", "distribution": "normal", "init_std": 1.0, "actor_hidden": [64, 64],
              "critic_hidden": [64, 64], "obs_keys": {"flat": ["policy_obs"], "critic": ["critic_obs"]}}
    final = {}
    for bf16 in (False, True):
        torch.manual_seed(0)
        env = PointMass()
        parts = build_policy(policy, env.action_spec, observation_spec=env.observation_spec)
        cfg = PPOConfig(steps_per_env=20, minibatch_size=320, epochs=5, lr=3e-3, entropy_coeff=0.0,
                        max_iterations=25, save_every=1000)
        rewards = []
        trainer = Trainer(env, parts, cfg, speed=EAGER.replace(bf16=bf16), run_dir=tmp_path / str(bf16),
                          progress=False)
        assert trainer.algo._amp is bf16
        trainer.train(on_iteration=lambda t, logs: rewards.append(logs["reward_step_mean"]))
        assert sum(rewards[:3]) / 3 < -0.5
        final[bf16] = sum(rewards[-3:]) / 3
    assert final[True] > -0.1
    assert abs(final[True] - final[False]) < 0.01, final


def _cfg(overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=overrides)


def test_config_errors_name_the_key():
    with pytest.raises(Exception, match="experiment/nope"):
        _cfg(["+experiment=nope"])
    from siglona.config import from_dict
    from siglona.envs.locomotion import LocomotionConfig

    with pytest.raises(ConfigError, match=r"task\.commands\.vx"):
        from_dict(LocomotionConfig, {"commands": {"vx": [0, 1]}}, "task")
    with pytest.raises(ConfigError, match="steps_per_env"):
        from_dict(PPOConfig, {"steps_per_env": -8}, "algo")
    for exp in ("siglona", "no_hint", "no_asc", "no_tcn", "enc_mlp", "enc_gru", "no_bs_noise"):
        cfg = _cfg([f"+experiment={exp}"])
        assert cfg.run_name == exp


@pytest.fixture(scope="module")
def controller_run(tmp_path_factory):
    from siglona.rl.trainer import train

    import os

    out = tmp_path_factory.mktemp("loco")
    cfg = _cfg(["task=locomotion", "device=cpu", "env.num_envs=8", "algo.steps_per_env=4",
                "algo.max_iterations=2", "logger.writers=[csv]"])
    cwd = os.getcwd()
    os.chdir(out)  # the working directory of the run, which it leaves alone
    try:
        train(cfg, out / "run")
    finally:
        os.chdir(cwd)
    assert sorted(p.name for p in out.iterdir()) == ["run"]  # no outputs/controllers/ beside the run
    return out / "run"


@pytest.mark.needs_go2
def test_locomotion_run_writes_checkpoint_and_controller_to_its_run_directory(controller_run):
    state = torch.load(controller_run / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == 2 and state["frames"] == 2 * 8 * 4
    from siglona.envs.controller import load_controller

    ctrl = load_controller(controller_run / "controller.pt")
    assert ctrl.obs_size == 5 * 46 and ctrl(torch.zeros(3, ctrl.obs_size)).shape == (3, 12)
    assert json.loads((controller_run / "config.json").read_text())["task"]["name"] == "locomotion"
    lines = (controller_run / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2 and "loss_objective" in json.loads(lines[-1])


@pytest.mark.needs_go2
@pytest.mark.parametrize("experiment", ["siglona", "enc_gru"])
def test_siglona_pipeline_trains_end_to_end(controller_run, tmp_path, experiment):
    from siglona.rl.trainer import train

    cfg = _cfg([f"+experiment={experiment}", "device=cpu", "env.num_envs=8", "algo.steps_per_env=4",
                "algo.max_iterations=1", "logger.writers=[csv]", f"task.controller={controller_run / 'controller.pt'}",
                "task.objects.variants=2"])
    logs = train(cfg, tmp_path)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == 1 and "asc" in state["extra"]
    assert "env/asc/p_near" in logs


@pytest.mark.needs_go2
@pytest.mark.skipif(torch.cuda.is_available(), reason="device=auto trains on the GPU here")
def test_train_py_runs_with_the_default_device_and_speed_on_a_cpu(tmp_path):
    """``python train.py +experiment=siglona`` with device=auto and speed=auto (the defaults) on a
    machine without a GPU: the CPU and the eager plan, each said once, and two iterations trained
    into the run directory of Hydra's default layout under the working directory."""
    import subprocess
    import sys

    cmd = [sys.executable, str(Path(CONF).parent / "train.py"), "+experiment=siglona", "env.num_envs=16",
           "algo.max_iterations=2"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("siglona: device=auto -> cpu") == 1, proc.stdout[-2000:]
    assert "siglona: device cpu, speed=auto: everything eager" in proc.stdout, proc.stdout[-2000:]
    assert proc.stderr.count("speed=auto on cpu") == 1, proc.stderr[-2000:]
    # start-up said as it goes: the env's build, then the first iteration's line (nothing compiles here)
    assert "siglona: env of 16 worlds built in" in proc.stdout and "compiles and captures" not in proc.stdout
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("[it ")]
    assert [ln.split("|")[0] for ln in lines] == ["[it 1/2 ", "[it 2/2 "], proc.stdout[-2000:]
    (run,) = (tmp_path / "outputs").glob("*/*_siglona")
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == 2 and state["frames"] == 2 * 16 * 8
    config = json.loads((run / "config.json").read_text())
    assert (config["device"], config["speed"], config["env"]["num_envs"]) == ("auto", "auto", 16)
    assert [json.loads(line)["iteration"] for line in (run / "metrics.jsonl").read_text().splitlines()] == [1, 2]
    png = (run / "curves.png").read_bytes()  # the run's learning curves beside its metrics
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


@pytest.mark.parametrize("experiment,expected", [
    ("no_hint", {"task.reward.use_hint": False}),
    ("no_asc", {"task.asc.enabled": False}),
    ("no_tcn", {"policy.encoder": "none"}),
    ("enc_mlp", {"policy.encoder": "mlp"}),
    ("enc_gru", {"policy.encoder": "gru"}),
    ("no_bs_noise", {"perception.blind_spot.enabled": False}),
])
def test_each_experiment_differs_from_siglona_only_where_intended(experiment, expected):
    from omegaconf import OmegaConf

    base = flatten(OmegaConf.to_container(_cfg(["+experiment=siglona"]), resolve=False))
    other = flatten(OmegaConf.to_container(_cfg([f"+experiment={experiment}"]), resolve=False))
    diff = {k: other.get(k) for k in set(base) | set(other) if base.get(k) != other.get(k)}
    diff.pop("run_name")
    assert diff == expected


def test_resume_restores_weights_and_counters_exactly(tmp_path):
    env = PointMass(n=16)
    policy = {"encoder": "flat", "distribution": "normal", "actor_hidden": [16], "critic_hidden": [16],
              "obs_keys": {"flat": ["policy_obs"], "critic": ["critic_obs"]}}
    cfg = PPOConfig(steps_per_env=4, max_iterations=3, save_every=1000)
    trainer = Trainer(env, build_policy(policy, env.action_spec, observation_spec=env.observation_spec), cfg,
                      run_dir=tmp_path, progress=False)
    trainer.train()
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    fresh = Trainer(PointMass(n=16), build_policy(policy, env.action_spec, observation_spec=env.observation_spec),
                    cfg, run_dir=tmp_path / "r", progress=False)
    fresh.load_state_dict(state)
    assert (fresh.iteration, fresh.frames) == (3, 3 * 16 * 4)
    a, b = trainer.algo, fresh.algo
    for (k, x), (_, y) in zip(a.actor.state_dict().items(), b.actor.state_dict().items()):
        assert torch.equal(x, y), k
    for (k, x), (_, y) in zip(a.critic.state_dict().items(), b.critic.state_dict().items()):
        assert torch.equal(x, y), k
    assert b.optim.state_dict()["state"].keys() == a.optim.state_dict()["state"].keys()
    assert b.lr == a.lr


def test_wandb_and_csv_loggers_offline(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    from siglona.rl.loggers import LoggerConfig, MultiLogger

    lg = MultiLogger(LoggerConfig(writers=["csv", "wandb"]), "t", tmp_path, config={"a": 1})
    lg.log_scalar("loss", 1.5, step=3)
    lg.close()
    assert len(lg.loggers) == 2
    assert list((tmp_path / "csv").rglob("loss.csv"))
    assert list(tmp_path.rglob("*.wandb"))


def test_slurm_launcher_config_composes():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["hydra/launcher=slurm", "+experiment=siglona"], return_hydra_config=True)
    assert cfg.hydra.launcher.gpus_per_node == 1
    assert cfg.hydra.launcher._target_.endswith("SlurmLauncher")


@pytest.mark.needs_go2
def test_evaluate_a_checkpoint_from_another_machine(controller_run, tmp_path):
    # A checkpoint trained with a controller file that this machine lacks: evaluate.py says so
    # and names eval.controller; with it, table 1's bookkeeping runs end to end.
    import shutil

    from siglona.eval.table1 import evaluate
    from siglona.rl.trainer import train

    moved = tmp_path / "ctrl" / "controller.pt"
    moved.parent.mkdir()
    shutil.copy(controller_run / "controller.pt", moved)
    gone = tmp_path / "elsewhere.pt"
    shutil.copy(moved, gone)
    cfg = _cfg(["+experiment=siglona", "device=cpu", "env.num_envs=8", "algo.steps_per_env=4",
                "algo.max_iterations=1", "logger.writers=[csv]", f"task.controller={gone}",
                "task.objects.variants=1"])
    train(cfg, tmp_path / "run")
    gone.unlink()
    overrides = ["device=cpu", f"eval.checkpoints=[{tmp_path / 'run' / 'checkpoint.pt'}]", "eval.runs=1",
                 "eval.trials=2", "eval.objects=[cuboid,sphere]", "eval.wandb_table=false", "logger.writers=[csv]"]
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        ecfg = compose("evaluate", overrides=overrides)
        ecfg_ctrl = compose("evaluate", overrides=overrides + [f"eval.controller={moved}"])
    with pytest.raises(FileNotFoundError, match="eval.controller"):
        evaluate(ecfg, tmp_path / "ev")
    rows = evaluate(ecfg_ctrl, tmp_path / "ev")
    (row,) = rows.values()
    assert set(row) == {"cuboid", "sphere"}
    for res in row.values():
        assert len(res["runs"]) == 1 and res["runs"][0] in (0.0, 50.0, 100.0)
    assert (tmp_path / "ev" / "table.md").is_file()
    # the same checkpoint twice: two rows of one run (named by its iteration), equal for the one
    # seed, and the row of their mean, equal to them with no spread between checkpoints
    ckpt = tmp_path / "run" / "checkpoint.pt"
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        twice = compose("evaluate", overrides=overrides + [f"eval.controller={moved}", f"eval.checkpoints=[{ckpt},{ckpt}]"])
    rows2 = evaluate(twice, tmp_path / "ev2")
    first, second, mean = rows2
    assert first.endswith(" it1") and second == f"{first} [{ckpt}]" and mean.endswith("mean of 2 checkpoints")
    for o in ("cuboid", "sphere"):
        assert rows2[first][o]["runs"] == rows2[second][o]["runs"] == row[o]["runs"]
        assert rows2[mean][o]["mean"] == row[o]["mean"] and rows2[mean][o]["std"] == 0.0
    assert "mean of those checkpoints' means" in (tmp_path / "ev2" / "table.md").read_text()


@pytest.mark.needs_go2
def test_shipped_policy_evaluates_out_of_the_box(tmp_path, monkeypatch):
    # `python evaluate.py` with no checkpoint: the shipped GPU-trained SigLoMa policy (with the
    # shipped controller it names) loads with weights_only and runs table 1's trials on this CPU.
    from siglona.eval.table1 import evaluate, shipped_policy_path

    state = torch.load(shipped_policy_path(), weights_only=True)
    assert "optimizer" not in state and state["frames"] > 1e7 and state["meta"]["note"]
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        ecfg = compose("evaluate", overrides=["device=cpu", "eval.runs=1", "eval.trials=2", "eval.objects=[sphere]",
                                              "eval.wandb_table=false", "logger.writers=[csv]"])
    import siglona.envs.pipeline as pipeline

    built = []
    make = pipeline.make_siglona_env
    monkeypatch.setattr(pipeline, "make_siglona_env",
                        lambda tcfg, dev, speed=None, **kw: built.append(speed) or make(tcfg, dev, speed=speed, **kw))
    rows = evaluate(ecfg, tmp_path / "ev")
    (row,) = rows.values()
    assert set(row) == {"sphere"} and row["sphere"]["runs"][0] in (0.0, 50.0, 100.0)
    assert built == [EAGER]  # speed=auto on this CPU: the evaluation env runs eagerly


def test_commit_override(monkeypatch):
    from siglona.runtime import git_commit

    monkeypatch.delenv("SIGLONA_COMMIT", raising=False)
    here = git_commit()
    assert here != "abc1234"
    monkeypatch.setenv("SIGLONA_COMMIT", "abc1234")
    assert git_commit() == "abc1234"


FLAT_POLICY = {"encoder": "flat", "distribution": "normal", "actor_hidden": [32], "critic_hidden": [32],
               "obs_keys": {"flat": ["policy_obs"], "critic": ["critic_obs"]}}


def _eager_and_compiled_ppo():
    """Two PPOs with identical weights on one point-mass batch: the eager plan's, and one of the
    plan's compile_loss. No entropy bonus: compiled, torchrl estimates the entropy by sampling
    (drawing from the global RNG, which would change the minibatch order)."""
    torch.manual_seed(0)
    env = PointMass(n=32)
    spec = dict(observation_spec=env.observation_spec)
    parts_a = build_policy(FLAT_POLICY, env.action_spec, **spec)
    parts_b = build_policy(FLAT_POLICY, env.action_spec, **spec)
    parts_b.actor.load_state_dict(parts_a.actor.state_dict())
    parts_b.critic.load_state_dict(parts_a.critic.state_dict())
    with torch.no_grad():
        batch = env.rollout(8, parts_a.actor, break_when_any_done=False, auto_reset=True)
    base = PPOConfig(steps_per_env=8, minibatch_size=128, epochs=2, lr=1e-2, normalize_advantage=True, entropy_coeff=0.0)
    eager = PPO(parts_a, base, 32, "cpu", speed=EAGER)
    comp = PPO(parts_b, base, 32, "cpu", speed=EAGER.replace(compile_loss=True))
    return eager, comp, batch


def _same_update(eager, comp, batch, **tol):
    torch.manual_seed(1)
    logs_a = eager.update(batch.clone())
    torch.manual_seed(1)
    logs_b = comp.update(batch.clone())
    for k in ("loss_objective", "loss_critic"):
        torch.testing.assert_close(logs_b[k], logs_a[k], **tol)
    for (name, a), b in zip(eager.actor.state_dict().items(), comp.actor.state_dict().values()):
        torch.testing.assert_close(b, a, msg=name, **tol)


def test_compiled_loss_gives_the_eager_update():
    # the plan's compile_loss: the same PPO update as eager (same batch, same minibatch order), to
    # float32 round-off, and the update moved the weights.
    eager, comp, batch = _eager_and_compiled_ppo()
    assert eager._loss_fn is eager.loss and comp._loss_fn is not comp.loss
    before = {k: v.clone() for k, v in eager.actor.state_dict().items()}
    _same_update(eager, comp, batch, rtol=1e-4, atol=1e-5)
    assert any(not torch.equal(before[k], v) for k, v in eager.actor.state_dict().items())
    assert comp._loss_fn is not comp.loss  # no fallback to the eager loss


def test_a_compiled_loss_that_fails_falls_back_to_the_eager_loss():
    # A compiler that fails on the first minibatch: one warning naming the error, then the same
    # update as an eager PPO (the fallback must not skip or double a minibatch).
    eager, comp, batch = _eager_and_compiled_ppo()

    def broken(mb):
        raise RuntimeError("no backend here")

    comp._loss_fn = broken
    with pytest.warns(UserWarning, match="compiled PPO loss failed.*RuntimeError: no backend here"):
        _same_update(eager, comp, batch)
    assert comp._loss_fn is comp.loss


def test_value_clip_as_float_gives_torchrls_loss():
    # PPO turns ClipPPOLoss's clip_value buffer into a float (no host sync or graph break per
    # branch); the loss must equal torchrl's own, buffer-holding ClipPPOLoss on the same data.
    from torchrl.objectives import ClipPPOLoss

    torch.manual_seed(0)
    env = PointMass(n=16)
    parts = build_policy(FLAT_POLICY, env.action_spec, observation_spec=env.observation_spec)
    ppo = PPO(parts, PPOConfig(steps_per_env=4, clip_value=0.05, entropy_coeff=0.0), 16, "cpu")
    assert isinstance(ppo.loss.clip_value, float) and ppo.loss.clip_value == 0.05
    ref = ClipPPOLoss(parts.actor, parts.critic, clip_epsilon=0.2, entropy_bonus=False, critic_coeff=1.0,
                      loss_critic_type="l2", normalize_advantage=True, clip_value=0.05)
    assert isinstance(ref.clip_value, torch.Tensor)
    with torch.no_grad():
        batch = env.rollout(4, parts.actor, break_when_any_done=False, auto_reset=True).reshape(-1)
        ppo.gae(batch)
        batch["state_value"] = batch["state_value"] + 0.3 * torch.randn_like(batch["state_value"])  # some clipped
        ours, theirs = ppo.loss(batch.clone()), ref(batch.clone())
    assert 0.0 < float(theirs["value_clip_fraction"]) < 1.0
    for k in ("loss_objective", "loss_critic", "value_clip_fraction"):
        torch.testing.assert_close(ours[k], theirs[k])


def test_compiled_collection_policy_stores_the_eager_log_probs(tmp_path):
    # the plan's compile_policy: the collector's policy call goes through torch.compile; what it
    # stores (actions and their log-probabilities) must be what the eager actor gives for those actions.
    torch.manual_seed(0)
    env = PointMass(n=16)
    parts = build_policy(FLAT_POLICY, env.action_spec, observation_spec=env.observation_spec)
    trainer = Trainer(env, parts, PPOConfig(steps_per_env=4), speed=EAGER.replace(compile_policy=True),
                      run_dir=tmp_path, progress=False)
    collector = trainer.make_collector()
    assert collector.compiled_policy
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == (16, 4)
    with torch.no_grad():
        dist = parts.actor.get_dist(batch.clone())
        expect = dist.log_prob(batch["action"])
    logp = batch.get(parts.actor.log_prob_keys[0])
    torch.testing.assert_close(logp.reshape(expect.shape), expect, rtol=1e-4, atol=1e-4)
    assert batch["action"].std() > 0.1  # sampled, not the mean
    assert not Trainer(env, parts, PPOConfig(steps_per_env=4), run_dir=tmp_path).make_collector().compiled_policy


def test_speed_auto_on_the_cpu_updates_with_the_eager_loss():
    # speed=auto resolves to the eager plan on a CPU: the eager loss, no update graph, the learning
    # rate a float, float32 products; the plan's compile_loss on the CPU compiles the loss
    from siglona.config import CompiledOrEager
    from siglona.speed import plan_for

    env = PointMass(n=8)
    parts = build_policy(FLAT_POLICY, env.action_spec, observation_spec=env.observation_spec)
    plan = plan_for(_cfg(["+experiment=siglona"]), "cpu", quiet=True)
    ppo = PPO(parts, PPOConfig(steps_per_env=2), 8, "cpu", speed=plan)
    assert ppo._loss_fn is ppo.loss and ppo.update_graph is None and ppo._lr_t is None and not ppo._amp
    assert not isinstance(ppo._critic_value, CompiledOrEager)
    comp = PPO(parts, PPOConfig(steps_per_env=2), 8, "cpu", speed=EAGER.replace(compile_loss=True))
    assert comp._loss_fn is not comp.loss and isinstance(comp._critic_value, CompiledOrEager)


def test_bf16_update_matches_float32():
    """The plan's bf16: the same minibatch gives nearly the same losses and gradients as float32
    (bfloat16 products, so not bit-identical: the autocast is really on), with float32 policy
    outputs and log-probabilities."""
    torch.manual_seed(0)
    env = PointMass()
    policy = {"encoder": "flat", "distribution": "normal", "init_std": 1.0, "actor_hidden": [64, 64],
              "critic_hidden": [64, 64], "obs_keys": {"flat": ["policy_obs"], "critic": ["critic_obs"]}}
    ppos = []
    for bf16 in (False, True):
        parts = build_policy(policy, env.action_spec, observation_spec=env.observation_spec)
        ppos.append(PPO(parts, PPOConfig(steps_per_env=20), 64, "cpu", speed=EAGER.replace(bf16=bf16)))
    ppos[1].loss.load_state_dict(ppos[0].loss.state_dict())
    with torch.no_grad():
        batch = env.rollout(20, ppos[0].actor, break_when_any_done=False)
        ppos[0].gae(batch)
    mb = batch.reshape(-1)
    with torch.no_grad():
        v32 = ppos[1].critic(mb.clone())["state_value"]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            td = ppos[1].actor(mb[:8].clone())
            v16 = ppos[1].critic(mb.clone())["state_value"]
    assert td["loc"].dtype == td["scale"].dtype == td["action_log_prob"].dtype == v16.dtype == torch.float32
    rel = ((v16 - v32).abs().max() / v32.abs().max()).item()
    assert 1e-4 < rel < 5e-2, rel  # bfloat16 products (8 bits of mantissa), not float32 ones
    losses, grads = [], []
    for ppo in ppos:
        ppo.loss.train()
        out = ppo._backward(ppo.loss, mb.clone())
        losses.append(torch.stack([out[k].detach() for k in ("loss_objective", "loss_critic")]))
        grads.append(torch.cat([p.grad.flatten() for p in ppo.loss.parameters() if p.grad is not None]))
    assert not torch.equal(losses[1], losses[0])  # the autocast is on in the second
    torch.testing.assert_close(losses[1], losses[0], rtol=0.03, atol=1e-3)
    cos = torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0)
    assert cos > 0.99, cos


def _small_rollout(encoder: str, n: int, steps: int):
    """A small policy of ``encoder`` (seed 0) and its rollout of ``steps`` steps in ``n`` toy worlds."""
    from test_modules import _env_for, _policy

    torch.manual_seed(0)
    parts = _policy(encoder, n=n, **({"gru": {"hidden_size": 16}} if encoder == "gru" else {}))
    with torch.no_grad():
        batch = _env_for(parts, n).rollout(steps, parts.rollout_policy, break_when_any_done=False)
    return parts, batch


def test_gae_recursion_matches_a_float64_reference():
    """gae_recursion against the textbook backward recursion in float64 NumPy, with episode ends
    (terminated: no bootstrap) and time-outs (done, not terminated: bootstrap) inside the rows."""
    import numpy as np

    from siglona.rl.ppo import gae_recursion

    rng = np.random.default_rng(0)
    n, t, gamma, lmbda = 6, 9, 0.97, 0.9
    v, v1, r = (rng.normal(size=(n, t, 1)) for _ in range(3))
    done = rng.random((n, t, 1)) < 0.25
    term = done & (rng.random((n, t, 1)) < 0.5)
    assert (done & ~term).any() and term.any()
    expect = np.zeros((n, t, 1))
    for i in range(n):
        acc = 0.0
        for k in reversed(range(t)):
            delta = r[i, k, 0] + gamma * (not term[i, k, 0]) * v1[i, k, 0] - v[i, k, 0]
            acc = delta + gamma * lmbda * (not done[i, k, 0]) * acc
            expect[i, k, 0] = acc
    got = gae_recursion(gamma, lmbda, *(torch.from_numpy(x).float() for x in (v, v1, r)),
                        torch.from_numpy(done), torch.from_numpy(term))
    np.testing.assert_allclose(got.numpy(), expect, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("encoder", ["tcn", "mlp", "gru"])
def test_advantages_equal_torchrls_gae_module(encoder):
    """PPO._advantages (a feed-forward critic in two calls, TorchRL's vectorised GAE recursion)
    gives what TorchRL's GAE module gives on a rollout with episode ends inside the rows: the
    values of the steps and next steps, the advantages and the value targets; the recurrent
    critic goes through the module itself."""
    from torchrl.objectives.value import GAE

    from siglona.hostsync import HostReads

    parts, batch = _small_rollout(encoder, 8, 12)
    assert batch["next", "done"].any() and not batch["next", "done"].all()
    term = batch["next", "terminated"].clone()
    term[:, ::3] = False  # some episode ends become time-outs (done, not terminated): bootstrapped
    batch["next", "terminated"] = term
    assert (batch["next", "done"] & ~term).any() and term.any()
    ppo = PPO(parts, PPOConfig(steps_per_env=12, gamma=0.97, lmbda=0.9), 8, "cpu")
    ref = GAE(gamma=0.97, lmbda=0.9, value_network=parts.critic, average_gae=False, deactivate_vmap=ppo.recurrent)
    ppo._train_mode(False)
    ours, theirs = batch.clone(), batch.clone()
    with torch.no_grad(), ppo._recurrent_mode():
        with HostReads() as reads:
            ppo._advantages(ours)
        ref(theirs)
    if encoder != "gru":  # TorchRL's module checks the next observations for NaN on the host
        assert reads.found == [], reads.report()
    for key in ("state_value", ("next", "state_value"), "advantage", "value_target"):
        torch.testing.assert_close(ours[key], theirs[key], rtol=1e-5, atol=1e-6, msg=str(key))
    assert ours["advantage"].abs().max() > 1e-3
    assert set(ours.keys(True, True)) == set(theirs.keys(True, True))  # no critic intermediates left behind


@pytest.mark.parametrize("encoder", ["tcn", "gru"])
def test_replay_buffer_keeps_only_what_the_loss_reads(encoder):
    """The update stores only the loss's inputs in the replay buffer (no next-step observations,
    no policy outputs), and that changes nothing: the same losses and weights, bit for bit, as an
    update that stores the whole batch (same seed: same minibatches, same dropout masks)."""
    from test_modules import _env_for, _policy

    torch.manual_seed(0)
    extra = {"gru": {"hidden_size": 16}} if encoder == "gru" else {}
    parts_a, parts_b = _policy(encoder, n=8, **extra), _policy(encoder, n=8, **extra)
    parts_b.actor.load_state_dict(parts_a.actor.state_dict())
    parts_b.critic.load_state_dict(parts_a.critic.state_dict())
    env = _env_for(parts_a, 8)
    with torch.no_grad():
        batch = env.rollout(8, parts_a.rollout_policy, break_when_any_done=False)
    base = dict(steps_per_env=8, minibatch_size=32, epochs=2, lr=1e-2, entropy_coeff=0.0)
    lean = PPO(parts_a, PPOConfig(**base), 8, "cpu")
    full = PPO(parts_b, PPOConfig(**base), 8, "cpu")
    everything = list(batch.keys(True, True)) + ["advantage", "value_target", "state_value"]
    full._minibatch_keys = lambda: everything
    torch.manual_seed(1)
    logs_a = lean.update(batch.clone())
    stored = set(lean.buffer[:1].keys(True, True))
    torch.manual_seed(1)
    logs_b = full.update(batch.clone())
    assert ("next", "reward") in set(full.buffer[:1].keys(True, True))
    assert not any(isinstance(k, tuple) and k[0] == "next" for k in stored)
    assert {"action", "action_log_prob", "advantage", "value_target", "state_value"} <= stored
    assert len(stored) < len(everything) // 2, sorted(map(str, stored))
    for k in ("loss_objective", "loss_critic"):
        torch.testing.assert_close(logs_a[k], logs_b[k], rtol=0, atol=0)
    for (name, a), b in zip(lean.actor.state_dict().items(), full.actor.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)


@pytest.mark.parametrize("encoder", ["flat", "gru"])
def test_minibatch_size_sets_the_gradient_steps_of_an_update(encoder):
    """algo.minibatch_size counts samples per gradient step: a batch of 16 worlds x 8 steps = 128
    samples takes 128 / 32 = 4 steps an epoch of 32 samples each (a recurrent policy: 4 minibatches
    of 32 / 8 = 4 whole sequences), a batch below the size is one minibatch, and a size that does
    not split the batch is one error that names the key and the nearest size that does."""
    parts, batch = _small_rollout(encoder, 16, 8)
    for size, steps, shape in ((32, 4, [4, 8] if encoder == "gru" else [32]),
                               (8192, 1, [16, 8] if encoder == "gru" else [128])):
        ppo = PPO(parts, PPOConfig(steps_per_env=8, minibatch_size=size, epochs=2), 16, "cpu")
        seen, step = [], ppo._sgd_step
        ppo._sgd_step = lambda mb, sums: (seen.append(list(mb.shape)), step(mb, sums))
        ppo.update(batch.clone())
        assert seen == [shape] * (2 * steps), (size, seen)
    with pytest.raises(ValueError, match=r"algo\.minibatch_size=48 .*algo\.minibatch_size=32"):
        PPO(parts, PPOConfig(steps_per_env=8, minibatch_size=48), 16, "cpu")
    if encoder == "gru":
        with pytest.raises(ValueError, match=r"algo\.minibatch_size=12 .*multiple of algo\.steps_per_env"):
            PPO(parts, PPOConfig(steps_per_env=8, minibatch_size=12), 16, "cpu")


def test_dropout_only_in_the_update(tmp_path):
    """The TCN's dropout (table 6: 0.1) is off while collecting and in GAE, on in the minibatch
    updates: PPO switches the networks themselves (torchrl's loss module does not own them as
    children, so its own train()/eval() would leave them in train mode)."""
    from test_modules import _env_for, _policy

    torch.manual_seed(0)
    parts = _policy("tcn", n=8)
    calls = []
    for net in (parts.actor, parts.critic):
        drop = [m for m in net.modules() if isinstance(m, torch.nn.Dropout)]
        assert drop and drop[0].p > 0
        drop[0].register_forward_hook(lambda m, i, o: calls.append((torch.is_grad_enabled(), m.training)))
    env = _env_for(parts, 8)
    Trainer(env, parts, PPOConfig(steps_per_env=4, minibatch_size=16, epochs=1, max_iterations=1),
            run_dir=tmp_path, progress=False).train()
    no_grad = [training for grad, training in calls if not grad]
    with_grad = [training for grad, training in calls if grad]
    assert no_grad and with_grad  # collection / GAE, and the update, both ran
    assert not any(no_grad)  # eval mode without gradients: collection and GAE
    assert all(with_grad)  # train mode in the update
    assert not parts.actor.training and not parts.critic.training  # left in eval mode for the next collection


def test_compiled_gae_critic_equals_eager():
    """With the plan's compile_loss, GAE's critic calls go through torch.compile (inductor's default
    mode): the same values, advantages and targets as the eager critic, and no fallback to eager."""
    from test_modules import _env_for, _policy

    torch.manual_seed(0)
    parts = _policy("tcn", n=8)
    env = _env_for(parts, 8)
    with torch.no_grad():
        batch = env.rollout(8, parts.rollout_policy, break_when_any_done=False)
    out = {}
    for compiled in (False, True):
        ppo = PPO(parts, PPOConfig(steps_per_env=8), 8, "cpu", speed=EAGER.replace(compile_loss=compiled))
        ppo._train_mode(False)
        out[compiled] = batch.clone()
        with torch.no_grad():
            ppo._advantages(out[compiled])
    assert ppo._critic_value.compiled is not None  # ran compiled
    for key in ("state_value", ("next", "state_value"), "advantage", "value_target"):
        torch.testing.assert_close(out[True][key], out[False][key], rtol=1e-5, atol=1e-6, msg=str(key))
    assert out[True]["advantage"].abs().max() > 1e-3
    assert set(out[True].keys(True, True)) == set(out[False].keys(True, True))

"""The update graph (siglona.rl.update_graph, the speed plan's cudagraph_update): the update's steps
with the minibatch order drawn on the device and the learning rate as a tensor. On the CPU they
run without a graph and must give the replay buffer's update for the same minibatches; the replay
itself is checked on CUDA."""

import types

import pytest
import torch

from siglona.checkpoint import load_checkpoint, save_checkpoint
from siglona.config import ConfigError
from siglona.modules import build_policy
from siglona.rl.ppo import PPO, PPOConfig
from siglona.rl.update_graph import UpdateGraph, permutations
from siglona.speed import EAGER

from _dummy_env import requires_cuda
from test_training import FLAT_POLICY, PointMass

BASE = dict(steps_per_env=8, epochs=3, lr=1e-2, entropy_coeff=0.0, desired_kl=1e-3,
            lr_min=2e-3, lr_max=2e-2)

# the update parts of the plan: the loss compiled (the graph needs it) and the update one graph
GRAPHED = EAGER.replace(compile_loss=True, cudagraph_update=True)


def _allow_on_the_cpu(monkeypatch):
    """PPO takes the plan's cudagraph_update on the CPU (its check that the device is CUDA
    skipped): the update graph's steps run there without a graph."""
    monkeypatch.setattr(PPO, "_check_speed", lambda self, speed, cuda: None)


def _eager_loss(ppo):
    """``ppo`` with the eager loss and critic in place of the plan's compiled ones, which give the
    same values (tests/test_training.py) after minutes of compiling on a CPU."""
    ppo._loss_fn, ppo._critic_value = ppo.loss, ppo._critic_value_eager
    return ppo


def _twins(monkeypatch, env, bf16=False, **extra):
    """A PPO of the replay buffer and one of the plan's cudagraph_update with the same weights, on
    the CPU: the second runs the update graph's steps without a graph."""
    torch.manual_seed(0)
    spec = dict(observation_spec=env.observation_spec)
    parts_a = build_policy(FLAT_POLICY, env.action_spec, **spec)
    parts_b = build_policy(FLAT_POLICY, env.action_spec, **spec)
    parts_b.actor.load_state_dict(parts_a.actor.state_dict())
    parts_b.critic.load_state_dict(parts_a.critic.state_dict())
    n = int(env.batch_size[0])
    a = PPO(parts_a, PPOConfig(**BASE, minibatch_size=4 * n, **extra), n, "cpu", speed=EAGER.replace(bf16=bf16))
    _allow_on_the_cpu(monkeypatch)
    b = PPO(parts_b, PPOConfig(**BASE, minibatch_size=4 * n, **extra), n, "cpu", speed=GRAPHED.replace(bf16=bf16))
    return a, _eager_loss(b)


def _batch(env, actor, steps=8):
    with torch.no_grad():
        return env.rollout(steps, actor, break_when_any_done=False, auto_reset=True)


def test_permutations_are_uniform_permutations_of_every_row():
    torch.manual_seed(0)
    perms = permutations(400, 6, "cpu")
    assert perms.shape == (400, 6) and perms.dtype == torch.int64
    assert torch.equal(perms.sort(dim=1).values, torch.arange(6).expand(400, 6))
    # each index lands in each place about equally often (400 / 6 each; 6 sigma is 44)
    counts = torch.stack([(perms == i).sum(0) for i in range(6)])
    assert (counts - 400 / 6).abs().max() < 44, counts


@pytest.mark.parametrize("kl_adaptive,bf16", [(True, False), (False, False), (False, True)],
                         ids=["kl-rule", "float32", "bf16"])
def test_steps_with_the_buffers_minibatches_give_the_buffers_update(monkeypatch, kl_adaptive, bf16):
    """The graph's steps (minibatches sliced from device-drawn permutations, Adam's learning rate a
    tensor, the KL rule on the device), given the minibatches that TorchRL's replay buffer drew,
    give the replay buffer's update: the same losses, weights and learning rate, to the float32
    round-off of the rate tensor (also under bf16 autocast). With the KL rule, one update only:
    from the second on, the first minibatch's KL is 0 in one run and a round-off above 0 in the
    other, and the rule (rate x 1.5 for a KL in (0, desired_kl / 2)) parts them."""
    env = PointMass(n=32)
    a, b = _twins(monkeypatch, env, bf16=bf16, kl_adaptive=kl_adaptive)
    assert b.update_graph is not None and not b.update_graph.graph_enabled  # no graph on the CPU
    assert b.optim.param_groups[0]["lr"] is b._lr_t
    drawn = []
    sample = a.buffer.sample

    def recording():
        mb, info = sample(return_info=True)
        drawn.append(info["index"])
        return mb

    monkeypatch.setattr(a.buffer, "sample", recording)
    for it in range(1 if kl_adaptive else 3):
        batch = _batch(env, a.actor)
        drawn.clear()
        logs_a = a.update(batch.clone())
        perms = torch.cat(drawn).reshape(BASE["epochs"], -1)  # 2 minibatches of 128 = the batch, per epoch
        assert torch.equal(perms.sort(dim=1).values, torch.arange(256).expand_as(perms))
        monkeypatch.setattr("siglona.rl.update_graph.permutations", lambda e, n, d, p=perms: p)
        logs_b = b.update(batch.clone())
        assert torch.equal(b.update_graph.last_permutations, perms)
        for k in ("loss_objective", "loss_critic", "kl_approx", "grad_norm"):
            torch.testing.assert_close(logs_b[k], logs_a[k], rtol=1e-4, atol=1e-6, msg=f"iteration {it}: {k}")
        for (name, x), y in zip(a.loss.state_dict().items(), b.loss.state_dict().values()):
            torch.testing.assert_close(y, x, rtol=1e-4, atol=1e-6, msg=f"iteration {it}: {name}")
        assert b.lr == pytest.approx(a.lr, rel=1e-6)
    assert (a.lr != BASE["lr"]) == kl_adaptive  # the KL rule did change the rate


def test_steps_read_nothing_on_the_host(monkeypatch):
    """The graph's update (GAE, sampling, loss, backward, clip, Adam, the KL rule, the sums) reads
    no device value on the host, found at the dispatcher on the CPU (siglona.hostsync): the only
    reads are inside Adam's step, whose CPU form keeps its step counters (and reads a tensor rate)
    on the host; fused Adam keeps both on the GPU. The eager update reads the KL once per
    minibatch."""
    import inspect

    from siglona.hostsync import HostReads

    env = PointMass(n=32)
    a, b = _twins(monkeypatch, env, kl_adaptive=True)
    batch = _batch(env, b.actor)
    for ppo in (a, b):
        ppo.update(batch.clone())  # Adam's state exists from here on
    src, first = inspect.getsourcelines(PPO._sgd_step)
    step_line = f"ppo.py:{first + next(i for i, line in enumerate(src) if 'self.optim.step()' in line)} (_sgd_step)"
    with HostReads() as reads:
        b.update_graph.steps(batch.clone())
    graph = [r.where.split(" <- ")[0] for r in reads.found]
    assert graph and all(w.endswith(step_line) for w in graph), graph
    data = batch.clone()
    with torch.no_grad():
        a._advantages(data)
    data = data.reshape(-1).select(*a._minibatch_keys(), strict=False)
    with HostReads() as reads:
        UpdateGraph.sgd_steps(types.SimpleNamespace(ppo=a, minibatches=b.update_graph.minibatches), data,
                              permutations(3, 256, "cpu"))
    kl_reads = [r.where.split(" <- ")[0] for r in reads.found if not r.where.split(" <- ")[0].endswith(step_line)]
    assert len(kl_reads) == 6 and all("(_adapt_lr)" in w for w in kl_reads), kl_reads  # 3 epochs x 2 minibatches


def test_the_graphs_inputs_are_what_the_update_reads(monkeypatch):
    """The static input of the graph holds the critic's inputs at the steps and next steps, the
    rewards and episode ends and the minibatch keys, not GAE's outputs; a batch without one of
    them is refused by name."""
    env = PointMass(n=8)
    _, b = _twins(monkeypatch, env)
    keys = b.update_graph.input_keys()
    assert {"critic_obs", ("next", "critic_obs"), ("next", "reward"), ("next", "done"), ("next", "terminated"),
            "policy_obs", "action", "action_log_prob"} <= set(keys)
    assert not {"advantage", "value_target", "state_value"} & set(keys)
    batch = _batch(env, b.actor).exclude(("next", "reward"))
    with pytest.raises(KeyError, match="reward"):
        b.update_graph._inputs(batch)


def test_kl_rule_on_the_device_is_the_host_rule(monkeypatch):
    """The KL-adaptive learning rate computed with torch.where on the rate tensor takes the host
    rule's decisions (a float64 reference here) through all three branches and both clamps."""
    env = PointMass(n=8)
    a, b = _twins(monkeypatch, env, kl_adaptive=True)
    cfg, ref, seen = b.cfg, BASE["lr"], []
    kls = [0.0, 1e-4, 1e-4, 1e-4, 5e-3, 5e-3, 5e-3, 5e-3, 5e-3, 5e-3, 5e-3, 1e-3, 4e-4, 6e-4, 2.1e-3, -1e-4, 5e-4]
    for kl in kls:
        if kl > 2.0 * cfg.desired_kl:
            ref = max(cfg.lr_min, ref / 1.5)
        elif 0.0 < kl < 0.5 * cfg.desired_kl:
            ref = min(cfg.lr_max, ref * 1.5)
        seen.append(ref)
        for ppo in (a, b):
            ppo._adapt_lr(torch.full((5, 1), kl))
            assert ppo.lr == pytest.approx(ref, rel=1e-6), (kl, ppo is b)
        assert b.optim.param_groups[0]["lr"] is b._lr_t
    assert min(seen) == cfg.lr_min and max(seen) == cfg.lr_max  # both clamps were reached
    assert len(set(seen)) > 4


def test_checkpoint_keeps_the_rate_tensor_in_adam(monkeypatch, tmp_path):
    """A checkpoint of a graphed-update run loads (weights_only) into a new one: the rate and Adam's
    moments come back, and Adam reads the run's own rate tensor again (a graph reads that one)."""
    env = PointMass(n=16)
    _, b = _twins(monkeypatch, env)
    b.update(_batch(env, b.actor))
    b._set_lr(4e-3)
    save_checkpoint(tmp_path / "c.pt", b.state_dict())
    _, c = _twins(monkeypatch, env)
    c.load_state_dict(load_checkpoint(tmp_path / "c.pt"))
    assert c.lr == pytest.approx(4e-3)
    assert all(g["lr"] is c._lr_t for g in c.optim.param_groups)
    for (k, x), y in zip(b.optim.state_dict()["state"].items(), c.optim.state_dict()["state"].values()):
        torch.testing.assert_close(y["exp_avg"], x["exp_avg"], msg=str(k))


def test_the_plan_and_ppo_refuse_an_update_graph_that_cannot_run():
    """The update graph needs the compiled loss (the plan refuses it without), a CUDA device and a
    feed-forward policy (PPO refuses them by name), and two warm-up updates."""
    from test_modules import _policy

    with pytest.raises(ConfigError, match="cudagraph_update needs compile_loss"):
        EAGER.replace(cudagraph_update=True)
    env = PointMass(n=8)
    parts = build_policy(FLAT_POLICY, env.action_spec, observation_spec=env.observation_spec)
    with pytest.raises(ValueError, match="cudagraph_update needs a CUDA device, training is on cpu"):
        PPO(parts, PPOConfig(), 8, "cpu", speed=GRAPHED)
    gru = _policy("gru", n=8, gru={"hidden_size": 16})
    for plan in (GRAPHED, EAGER.replace(compile_loss=True), EAGER.replace(bf16=True)):
        with pytest.raises(ValueError, match="are for feed-forward policies"):
            PPO(gru, PPOConfig(), 8, "cpu", speed=plan)
    with pytest.raises(ValueError, match="warmup must be >= 2"):
        UpdateGraph(types.SimpleNamespace(device="cpu"), warmup=1)


def test_a_capture_that_fails_falls_back_with_one_warning(monkeypatch):
    """A capture of the update that fails (a stand-in that raises, as a capture does on an op it
    cannot record) gives one warning that names the error, and from then on the graph's steps run
    eagerly: the same weights as a twin whose graph was never on, for the same minibatch order,
    with no further warning."""
    import warnings

    env = PointMass(n=32)
    _, fails = _twins(monkeypatch, env)
    _, never = _twins(monkeypatch, env)
    graph = fails.update_graph
    graph.graph_enabled, graph.updates = True, graph.warmup  # the warm-up done, as on a GPU

    def capture(batch):
        raise RuntimeError("operation not permitted when stream is capturing")

    monkeypatch.setattr(graph, "_capture", capture)
    perms = permutations(BASE["epochs"], 256, "cpu")
    monkeypatch.setattr("siglona.rl.update_graph.permutations", lambda e, n, d: perms)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            batch = _batch(env, never.actor)
            fails.update(batch.clone())
            never.update(batch.clone())
    said = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(said) == 1, said
    assert "RuntimeError: operation not permitted when stream is capturing" in said[0]
    assert said[0].endswith("updating eagerly")
    assert not graph.graph_enabled and not graph.captured and graph.updates == graph.warmup + 3
    for (name, x), y in zip(never.loss.state_dict().items(), fails.loss.state_dict().values()):
        torch.testing.assert_close(y, x, rtol=0, atol=0, msg=name)


@requires_cuda
@pytest.mark.parametrize("bf16", [False, True], ids=["float32", "bf16"])
def test_update_replays_equal_the_eager_steps(bf16):  # pragma: no cover - CUDA only
    """On CUDA: after two eager updates the third is captured and replayed, and every update equals
    the same steps run eagerly (by a twin with the graph off) on the minibatch order the graph drew;
    in float32 and under bf16 autocast (which then keeps no cache of cast weights)."""
    cpu_env = PointMass(n=64)
    torch.manual_seed(0)
    spec = dict(observation_spec=cpu_env.observation_spec)
    rollout = build_policy(FLAT_POLICY, cpu_env.action_spec, **spec)  # the data's policy, on the CPU
    ppos = []
    for _ in range(2):
        parts = build_policy(FLAT_POLICY, cpu_env.action_spec, **spec)
        parts.actor.load_state_dict(rollout.actor.state_dict())
        parts.critic.load_state_dict(rollout.critic.state_dict())
        parts.actor.to("cuda"), parts.critic.to("cuda")
        cfg = PPOConfig(**BASE, minibatch_size=256, kl_adaptive=True)
        ppos.append(PPO(parts, cfg, 64, "cuda", speed=GRAPHED.replace(bf16=bf16)))
    eager, graphed = ppos
    eager.update_graph.graph_enabled = False
    for it in range(5):
        batch = _batch(cpu_env, rollout.actor).to("cuda")
        logs_g = graphed.update(batch.clone())
        perms = graphed.update_graph.last_permutations.clone()
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr("siglona.rl.update_graph.permutations", lambda e, n, d, p=perms: p)
            logs_e = eager.update(batch.clone())
        for k in ("loss_objective", "loss_critic", "grad_norm"):
            torch.testing.assert_close(logs_g[k], logs_e[k], rtol=1e-4, atol=1e-5, msg=f"update {it}: {k}")
        for (name, x), y in zip(eager.loss.state_dict().items(), graphed.loss.state_dict().values()):
            torch.testing.assert_close(y, x, rtol=1e-4, atol=1e-5, msg=f"update {it}: {name}")
        assert graphed.lr == pytest.approx(eager.lr, rel=1e-5)
        assert graphed.update_graph.captured == (it >= 2), it
    assert not eager.update_graph.captured


def test_trainer_runs_the_graphs_steps_and_logs_the_device_rate(monkeypatch, tmp_path):
    """Trainer.train under the plan's cudagraph_update (its eager form on the CPU): three iterations
    update the weights through the update graph, and the logged learning rate is the rate tensor's
    value."""
    from siglona.rl.trainer import Trainer

    env = PointMass(n=16)
    torch.manual_seed(0)
    parts = build_policy(FLAT_POLICY, env.action_spec, observation_spec=env.observation_spec)
    _allow_on_the_cpu(monkeypatch)
    trainer = Trainer(env, parts, PPOConfig(**BASE, minibatch_size=64, kl_adaptive=True, max_iterations=3), speed=GRAPHED,
                      run_dir=tmp_path, progress=False)
    b = _eager_loss(trainer.algo)
    ran = []
    run = b.update_graph.run
    monkeypatch.setattr(b.update_graph, "run", lambda data: ran.append(data.shape) or run(data))
    before = [p.detach().clone() for p in b.loss.parameters()]
    logs = trainer.train()
    assert len(ran) == 3 and b.update_graph.updates == 3 and trainer.iteration == 3
    assert any(not torch.equal(x, y.detach()) for x, y in zip(before, b.loss.parameters()))
    assert logs["lr"] == pytest.approx(float(b._lr_t)) and logs["lr"] != BASE["lr"]

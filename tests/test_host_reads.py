"""Host reads of the step path, found on the CPU (siglona.hostsync.HostReads), and the partial
reset that needs none (the speed plan's sync_free_reset): the same rollouts as TorchRL's own
partial reset."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from siglona.hostsync import HostReads

from _plans import EAGER, SYNC_FREE

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def _cfg(extra=(), siglona=True):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=["device=cpu", "env.num_envs=16", "logger.writers=[csv]",
                                            *(["task.objects.variants=1"] if siglona else []), *extra])


def test_host_reads_finds_each_kind_of_read_and_nothing_else():
    x = torch.arange(6.0)
    mask = x > 2
    tolist, numpy = torch.Tensor.tolist, torch.Tensor.numpy
    with HostReads() as reads:
        torch.where(mask, x, 0.0).sum()
        x.index_copy(0, torch.tensor([1]), torch.tensor([5.0]))
        x.masked_fill(mask, 1.0)
        x[torch.tensor([0, 2])]
    assert reads.found == []
    with HostReads() as reads:
        bool(mask.any())
        x.sum().item()
        x[mask]
        torch.nonzero(mask)
        x.masked_select(mask)
        x.unique()
        x.tolist()
    ops = [r.op for r in reads.found]
    assert ops[:2] == ["aten._local_scalar_dense"] * 2
    assert "boolean mask" in ops[2]
    assert ops[3:] == ["aten.nonzero", "aten.masked_select", "aten._unique2", "Tensor.tolist"]
    assert all("test_host_reads.py" in r.where for r in reads.found)  # names the caller's line
    with pytest.raises(RuntimeError, match="host read"):
        with HostReads(raise_on_read=True):
            int(x[0])
    assert torch.Tensor.tolist is tolist and torch.Tensor.numpy is numpy  # restored on exit


def test_host_reads_names_library_frames_of_an_env_inside_a_folder_named_torch():
    """A read in tensordict installed under /opt/torch/.venv (the GPU image's path) is named
    there; only torch's own package is left out of the frames."""
    import os

    lib, plumbing = {}, {}
    exec(compile("def read(x):\n    return int(x.sum())\n",
                 "/opt/torch/.venv/lib/python3.12/site-packages/tensordict/base.py", "exec"), lib)
    exec(compile("def dispatch(f, x):\n    return f(x)\n",
                 os.path.join(os.path.dirname(torch.__file__), "_tensor.py"), "exec"), plumbing)
    with HostReads() as reads:
        plumbing["dispatch"](lib["read"], torch.arange(3))
    assert [r.op for r in reads.found] == ["aten._local_scalar_dense"]
    frames = reads.found[0].where.split(" <- ")
    assert frames[0] == "tensordict/base.py:2 (read)", frames
    assert "test_host_reads.py" in frames[1] and not any("(dispatch)" in f for f in frames), frames


def _rollout(env, steps, seed=3):
    """``steps`` steps of step_and_maybe_reset under actions of a fixed generator."""
    gen = torch.Generator().manual_seed(seed)
    env.set_seed(7)
    td = env.reset()
    out = []
    lo, hi = env.action_spec.space.low, env.action_spec.space.high
    for _ in range(steps):
        td.set("action", lo + (hi - lo) * torch.rand(lo.shape, generator=gen))
        data, td = env.step_and_maybe_reset(td)
        out.append(data.clone())
    return torch.stack(out, 1)


@pytest.mark.parametrize("mode", ["sim50", "kf5hz"])
def test_sync_free_reset_gives_torchrl_rollouts_without_host_reads(mode):
    from siglona.envs.pipeline import make_siglona_env

    # 0.1 s episodes under staggered starts: some world is done at every step, so TorchRL's own
    # path resets at every step too and both draw the same random numbers
    cfg = _cfg(["task.base=ideal", f"perception={mode}", "task.episode_s=0.1", "task.stagger_start=true"])
    plain, free = (make_siglona_env(cfg, "cpu", speed=plan) for plan in (EAGER, SYNC_FREE))
    assert not plain.sync_free_reset and free.sync_free_reset
    ref = _rollout(plain, 12)
    assert ref["next", "done"].any(0).all(), "precondition: a world done at every step"
    got = _rollout(free, 12)
    assert set(got.keys(True, True)) == set(ref.keys(True, True))
    for key in ref.keys(True, True):
        assert torch.equal(got[key], ref[key]), key
    # the merge compiled (ResetMerge; the plan's compile_reset sets it) on either path: the same rollouts
    for plan in (EAGER, SYNC_FREE):
        env = make_siglona_env(cfg, "cpu", speed=plan)
        env.compile_reset_merge = True
        got = _rollout(env, 12)
        assert env._reset_merge.fn.compiled is not None
        for key in ref.keys(True, True):
            assert torch.equal(got[key], ref[key]), (plan.summary(), key)
        if plan.sync_free_reset:
            reads = _reads_of_steps(env, 6)
            assert reads.found == [], reads.report()
    # the reads: TorchRL's partial reset reads the device; the sync-free one reads nothing
    reads = _reads_of_steps(free, 6)
    assert reads.found == [], reads.report()
    assert any("torchrl" in r.where for r in _reads_of_steps(plain, 1).found)


def _reads_of_steps(env, steps):
    """The host reads of ``steps`` calls of step_and_maybe_reset after a reset (zero actions)."""
    td = env.reset()
    td.set("action", env.action_spec.zero())
    with HostReads() as reads:
        for _ in range(steps):
            _, td = env.step_and_maybe_reset(td)
    return reads


def test_sync_free_reset_without_a_done_world_changes_nothing():
    from siglona.envs.pipeline import make_siglona_env

    env = make_siglona_env(_cfg(["task.base=ideal", "task.stagger_start=false"]), "cpu", speed=SYNC_FREE)
    td = env.reset()
    td.set("action", env.action_spec.zero())
    data, nxt = env.step_and_maybe_reset(td)
    assert not data["next", "done"].any()
    for key in nxt.keys(True, True):
        if key != "action":
            assert torch.equal(nxt[key], data["next", key]), key


@pytest.mark.parametrize("experiment", ["siglona", "enc_gru"])
def test_collector_batch_of_the_sync_free_env_reads_nothing(experiment):
    """A collector batch with resets inside reads nothing, for the recurrent Enc-GRU policy too
    (its step zeroes the hidden state at is_init without torchrl's ``is_init.any()``). Enc-GRU's
    PPO update: TorchRL's default ``pad`` backend reads at every sequence; ``scan`` never."""
    from siglona.config import from_dict, to_container
    from siglona.envs.pipeline import make_siglona_env
    from siglona.modules import build_policy
    from siglona.rl.ppo import PPOConfig
    from siglona.rl.trainer import Trainer

    cfg = _cfg([f"+experiment={experiment}", "task.base=ideal", "task.episode_s=0.1",
                "algo.steps_per_env=4", "algo.epochs=1", "algo.minibatch_size=32"])
    env = make_siglona_env(cfg, "cpu", speed=SYNC_FREE)
    parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
    for t in parts.primers:
        env.append_transform(t)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(env, parts, from_dict(PPOConfig, cfg.algo, "algo"), speed=SYNC_FREE, run_dir=tmp,
                          progress=False)
        ppo = trainer.algo
        batches = iter(trainer.make_collector())
        next(batches)
        with HostReads() as reads:
            batch = next(batches)
        assert batch["next", "done"].any()  # resets happened inside the batch
        assert reads.found == [], reads.report()
        if experiment != "enc_gru":
            return
        in_gru = {}
        for backend in ("pad", "scan"):
            for enc in [m for m in parts.actor.modules()] + [m for m in parts.critic.modules()]:
                if hasattr(enc, "recurrent_backend"):
                    enc.recurrent_backend = backend
            with HostReads() as reads:
                ppo.update(batch.clone())
            # the recurrent path: the GRU module and the sequence splitting it calls
            in_gru[backend] = [r for r in reads.found if "rnn.py" in r.where or "value/utils.py" in r.where]
    assert len(in_gru["pad"]) > 0  # the reads this backend makes, found
    assert in_gru["scan"] == [], "\n".join(map(str, in_gru["scan"]))


@pytest.mark.needs_go2
def test_go2_and_locomotion_step_paths_read_nothing():
    from siglona.envs.pipeline import make_env

    for task in ("siglona", "locomotion"):
        env = make_env(_cfg([f"task={task}", "env.num_envs=4"], task == "siglona"), "cpu", speed=SYNC_FREE)
        td = env.reset()
        td.set("action", env.action_spec.zero())
        _, td = env.step_and_maybe_reset(td)
        td.set("_reset", torch.tensor([True, False, True, False]).view(4, 1))
        with HostReads() as reads:
            for _ in range(3):
                _, td = env.step_and_maybe_reset(td)
            env.reset(td.set("_reset", torch.tensor([True, False, True, False]).view(4, 1)))
        assert reads.found == [], f"{task}: {reads.report()}"
